"""The OpenIGTLink output against pyigtl's own client (the side 3D Slicer plays), over real
sockets on 127.0.0.1: what arrives is what was sent; late clients get the current state; a
slow client is skipped and a killed one dropped while the others get everything."""

from __future__ import annotations

import socket
import struct
import subprocess
import sys
import textwrap

import numpy as np
import pyigtl
import pytest

from inference.outputs.address import parse_address
from inference.outputs.errors import OutputAddressError, OutputUsageError
from inference.outputs.igtl import IgtlOutput
from inference.outputs.igtl_messages import (
    LabelledPolyDataMessage,
    mesh_message,
    register_polydata,
)
from tests.outputs.support import (
    T0_NS,
    chunk,
    frame_and_prediction,
    free_port,
    mesh,
    pose,
    tool_sample,
)

WAIT_S = 60  # a guard against a hang, not a bound: every wait ends on a message


@pytest.fixture(autouse=True)
def _decode_polydata():
    register_polydata()


@pytest.fixture
def output():
    out = IgtlOutput(("127.0.0.1", 0), image_hz=None, linger_s=0.2).start()
    yield out
    out.close()


@pytest.fixture
def client(output):
    client = pyigtl.OpenIGTLinkClient("127.0.0.1", output.address[1])
    yield client
    client.stop()


def receive(client: pyigtl.OpenIGTLinkClient, device: str, t_ns: int | None = None):
    """The next message of `device` (the one stamped `t_ns`, when given)."""
    while True:
        message = client.wait_for_message(device, timeout=WAIT_S)
        if message is None:  # say what did arrive: a lost connection, or a stream out of step
            with client.lock_incoming_messages:
                arrived = sorted(client.incoming_messages)
            pytest.fail(f"no {device} message in {WAIT_S} s; the client is "
                        f"{'' if client.is_connected() else 'not '}connected and holds "
                        f"{arrived or 'nothing'} not yet read")  # fmt: skip
        if t_ns is None or stamped(message, t_ns):
            return message


def stamped(message: pyigtl.MessageBase, t_ns: int) -> bool:
    """Whether `message` carries host time `t_ns`: to the ns (pyigtl truncates the 64-bit
    fraction of a second to whole ns, and the float seconds on the way back)."""
    return abs(message.timestamp * 1e9 - t_ns) <= 1.0


def test_poses_images_and_labels_arrive_as_sent_with_the_frames_host_time(output, client):
    frame, prediction = frame_and_prediction(3)
    output.on_frame(frame, prediction, frame.T_world_cam)
    output.on_sample(tool_sample(0x0A, 7))
    output.on_sample(tool_sample(0x0B, 8, valid=False))  # missing: nothing to send

    camera = receive(client, "CameraToTracker")
    # TRANSFORM is float32 on the wire: the pose arrives as its float32 rounding, exactly
    np.testing.assert_array_equal(camera.matrix, frame.T_world_cam.astype(np.float32))
    assert np.abs(camera.matrix - frame.T_world_cam).max() <= 2**-24 * 120  # half a float32 ulp
    assert stamped(camera, frame.t_ns)
    tool = receive(client, "Tool0A")
    np.testing.assert_array_equal(tool.matrix, pose(7).astype(np.float32))
    assert stamped(tool, T0_NS + 7 * 25_000_000)
    for device, sent in (("LeftRectified", frame.left), ("Depth", prediction.depth_mm),
                         ("Labels", prediction.labels)):  # fmt: skip
        image = receive(client, device)
        assert image.image.dtype == sent.dtype and image.image.shape[0] == 1
        np.testing.assert_array_equal(image.image[0], sent)
        assert stamped(image, frame.t_ns)
    figures = output.close()
    assert figures["samples_without_pose"] == 1
    assert figures["clients"] == 1 and figures["dropped"] == 0
    assert figures["messages_sent"] == 5


def test_a_chunk_map_keeps_its_vertices_triangles_and_labels(output, client):
    closed = chunk(4, range(10, 20))
    output.on_partial(5, mesh(50, vertices=40))
    output.on_chunk(closed)
    received = receive(client, "MapChunk4")
    assert isinstance(received, LabelledPolyDataMessage)
    assert len(received.points) == len(closed.mesh) == 500
    np.testing.assert_array_equal(received.points, closed.mesh.vertices)
    np.testing.assert_array_equal(received.labels, closed.mesh.labels)
    np.testing.assert_array_equal(received.triangles, closed.mesh.triangles)
    assert stamped(received, int(closed.t_ns[-1]))
    partial = receive(client, "MapChunk5")
    np.testing.assert_array_equal(partial.labels, mesh(50, vertices=40).labels)


def test_polydata_is_laid_out_as_the_openigtlink_library_reads_it():
    geometry = mesh(1, vertices=3)
    body = mesh_message("MapChunk0", geometry, T0_NS).pack()[pyigtl.MessageBase.IGTL_HEADER_SIZE :]
    header = struct.unpack_from(">10I", body)
    # points, no vertices/lines, 6 triangles as (3, i, j, k) cells, no strips, one attribute
    assert header == (3, 0, 0, 0, 0, 6, 6 * 16, 0, 0, 1)
    at = 40 + 3 * 12
    cells = np.frombuffer(body, ">u4", 6 * 4, at).reshape(6, 4)
    assert (cells[:, 0] == 3).all() and (cells[:, 1:] == geometry.triangles).all()
    at += 6 * 16
    # attribute header: type byte 0x00 (point scalars), 1 component, 3 values
    assert body[at : at + 6] == b"\x00\x01" + struct.pack(">I", 3)
    assert body[at + 6 : at + 14] == b"Labels\0\0"  # NUL-terminated, padded to even
    values = np.frombuffer(body, ">f4", 3, at + 14)
    np.testing.assert_array_equal(values, geometry.labels)
    assert len(body) == at + 14 + 12


def test_a_late_client_gets_the_current_state_and_the_newest_maps():
    with IgtlOutput(("127.0.0.1", 0), image_hz=None, retain_meshes=2, linger_s=0.2) as output:
        for k in range(3):
            output.on_frame(*frame_and_prediction(k), pose(k))
        output.on_sample(tool_sample(0x0A, 5))
        output.on_chunk(chunk(0, range(0, 1)))
        output.on_chunk(chunk(1, range(1, 2)))
        output.on_partial(2, mesh(2))
        output.on_sample(tool_sample(0x0A, 6))
        client = pyigtl.OpenIGTLinkClient("127.0.0.1", output.address[1])
        try:
            last, prediction = frame_and_prediction(2)
            np.testing.assert_array_equal(receive(client, "CameraToTracker").matrix,
                                          pose(2).astype(np.float32))  # fmt: skip
            np.testing.assert_array_equal(receive(client, "Labels").image[0], prediction.labels)
            np.testing.assert_array_equal(receive(client, "LeftRectified").image[0], last.left)
            receive(client, "Depth")
            assert stamped(receive(client, "Tool0A"), T0_NS + 6 * 25_000_000)
            assert len(receive(client, "MapChunk1").points) == 500
            np.testing.assert_array_equal(receive(client, "MapChunk2").labels, mesh(2).labels)
        finally:
            client.stop()
    # the state: camera, 3 images, the tool, the 2 newest maps (MapChunk0 was let go)
    assert [c["sent"] for c in output.figures()["per_client"]] == [7]


def test_images_go_at_most_image_hz_of_the_frames_host_time_and_poses_with_every_frame():
    with IgtlOutput(("127.0.0.1", 0), image_hz=10.0, linger_s=0.2) as output:
        client = pyigtl.OpenIGTLinkClient("127.0.0.1", output.address[1])
        try:
            for k in range(10):  # 40 ms apart: images with frames 0, 3, 6 and 9
                frame, prediction = frame_and_prediction(k)
                output.on_frame(frame, prediction, frame.T_world_cam)
                receive(client, "CameraToTracker", frame.t_ns)
                if k % 3 == 0:
                    labels = receive(client, "Labels", frame.t_ns)
                    np.testing.assert_array_equal(labels.image[0], prediction.labels)
        finally:
            client.stop()
    assert output.figures()["messages_sent"] == 10 + 4 * 3


KILLED_CLIENT = textwrap.dedent("""
    import socket, sys
    sock = socket.create_connection(("127.0.0.1", int(sys.argv[1])))
    got = b""
    while len(got) < 1000:  # part of the first message, then wait to be killed
        got += sock.recv(1000 - len(got))
    print(sock.getsockname()[1], flush=True)
    sys.stdin.read()
""")


def test_a_slow_client_and_a_killed_one_leave_the_others_stream_whole(output, client):
    port = output.address[1]
    slow = socket.socket()
    slow.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    slow.connect(("127.0.0.1", port))  # and never reads
    frames = 40
    stamps = []
    try:
        for k in range(frames):
            frame, prediction = frame_and_prediction(k, size=256)
            output.on_frame(frame, prediction, frame.T_world_cam)  # returns at once, always
            # paced by the healthy client: it must get every frame, whatever the others do
            stamps.append(receive(client, "Labels", frame.t_ns).timestamp)
            if k == 5:
                killed = subprocess.Popen([sys.executable, "-c", KILLED_CLIENT, str(port)],
                                          stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                          text=True)  # fmt: skip
                killed_port = int(killed.stdout.readline())
                killed.kill()
                killed.wait()
        last_left = receive(client, "LeftRectified", frame.t_ns).image[0]
        np.testing.assert_array_equal(last_left, frame.left)
        good_port = client.socket.getsockname()[1]
        figures = output.close()
    finally:
        slow.close()
    assert len(stamps) == frames  # each frame's labels, found by its host time
    by_port = {int(c["peer"].rsplit(":", 1)[1]): c for c in figures["per_client"]}
    good, dead = by_port[good_port], by_port[killed_port]
    (slowest,) = (c for p, c in by_port.items() if p not in (good_port, killed_port))
    assert figures["clients"] == 3
    assert good["skipped"] == 0 and good["sent"] == 4 * frames
    assert dead["state"] == "disconnected" and figures["clients_dropped"]["disconnected"] == 1
    # the slow one got a few frames' worth, then the newest of each device only
    assert slowest["skipped"] > 0 and slowest["sent"] < 4 * frames
    assert figures["dropped"] == sum(c["skipped"] + c["lost"] for c in figures["per_client"])


def test_the_tools_samples_of_a_live_run_go_out_as_their_poses():
    port = free_port()
    client = pyigtl.OpenIGTLinkClient("127.0.0.1", port)
    received = []
    try:
        with IgtlOutput(("127.0.0.1", port), linger_s=0.2) as output:
            output.on_sample(tool_sample(0x0A, 0))
            received.append(receive(client, "Tool0A"))
            output.on_sample(tool_sample(0x0A, 1, valid=False))
            output.on_sample(tool_sample(0x0C, 2))
            received.append(receive(client, "Tool0C"))
        figures = output.figures()
    finally:
        client.stop()
    np.testing.assert_array_equal(received[0].matrix, pose(0).astype(np.float32))
    np.testing.assert_array_equal(received[1].matrix, pose(2).astype(np.float32))
    assert figures["samples_without_pose"] == 1 and figures["messages_sent"] == 2


def test_an_address_in_use_or_malformed_is_one_clear_error():
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(OutputAddressError, match=f"--igtl 127.0.0.1:{port}: cannot listen"):
            IgtlOutput(("127.0.0.1", port)).start()
    assert parse_address("18944", "--igtl") == ("127.0.0.1", 18944)
    assert parse_address("0.0.0.0:18944", "--igtl") == ("0.0.0.0", 18944)
    assert parse_address("[::1]:18944", "--igtl") == ("::1", 18944)
    for text in ("slicer", "host:", ":5", "::1:5", "70000"):
        with pytest.raises(OutputUsageError, match=f"--igtl '{text}'"):
            parse_address(text, "--igtl")


def test_the_open_chunks_map_is_wanted_only_while_a_client_watches():
    port = free_port()
    with IgtlOutput(("127.0.0.1", port), linger_s=0.2) as output, \
            IgtlOutput(("127.0.0.1", 0), partial_maps=False) as without:  # fmt: skip
        assert not output.wants_partial  # nobody to send it to: the fusion thread is spared
        client = pyigtl.OpenIGTLinkClient("127.0.0.1", port)
        try:
            output.on_sample(tool_sample(0x0A, 0))
            receive(client, "Tool0A")  # connected
            assert output.wants_partial and not without.wants_partial
        finally:
            client.stop()
