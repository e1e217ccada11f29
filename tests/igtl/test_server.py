"""The lab's OpenIGTLink endpoint (`hw.igtl`) on its own, against pyigtl's client (the side 3D
Slicer plays) over real sockets on 127.0.0.1: a late client gets the newest of each device,
a client that never reads costs the producer nothing and every message it was due is counted
once, errors are its own tree; and it stands below the layers that use it."""

from __future__ import annotations

import ast
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyigtl
import pytest

from hw.igtl.address import format_address, parse_address
from hw.igtl.errors import IgtlAddressError, IgtlError, IgtlUsageError
from hw.igtl.messages import image_message, tool_device
from hw.igtl.server import IgtlServer

ROOT = Path(__file__).resolve().parents[2]
WAIT_S = 60  # a guard against a hang, not a bound: every wait ends on a message
ABOVE = ("sync", "capture", "inference")
T0_NS = 1_234_567_890_123


def _under(name: str, prefixes: tuple[str, ...]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def pose(k: int) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [10.5 + k, -20.25 * k, -250.0 + k / 3]
    return T


def receive(client: pyigtl.OpenIGTLinkClient, device: str) -> pyigtl.MessageBase:
    message = client.wait_for_message(device, timeout=WAIT_S)
    assert message is not None, f"no {device} message"
    return message


def test_hw_igtl_loads_nothing_of_the_layers_above_and_its_errors_no_pyigtl() -> None:
    code = ("import json, sys\nimport hw.igtl, hw.igtl.address\n"
            "cheap = sorted(m for m in sys.modules if m.startswith(('pyigtl', 'socket')))\n"
            "import hw.igtl.server, hw.igtl.messages\n"
            "print(json.dumps({'cheap': cheap, 'modules': sorted(sys.modules)}))")  # fmt: skip
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                          check=True, timeout=120)  # fmt: skip
    loaded = json.loads(done.stdout)
    assert [m for m in loaded["modules"] if _under(m, (*ABOVE, "hw.ndi"))] == []
    assert loaded["cheap"] == []  # `arthromap tracker --help` and the argument checks stay fast
    for path in sorted((ROOT / "hw" / "igtl").glob("*.py")):  # not even lazily
        nodes = list(ast.walk(ast.parse(path.read_text(encoding="utf-8"))))
        imported = [n.module or "" for n in nodes if isinstance(n, ast.ImportFrom)]
        imported += [a.name for n in nodes if isinstance(n, ast.Import) for a in n.names]
        assert not [m for m in imported if _under(m, ABOVE)], path.name


def test_a_late_client_gets_the_newest_of_each_device_and_the_highest_numbered_retained():
    with IgtlServer(("127.0.0.1", 0), linger_s=0.5, retain={"Chunk": 2}) as server:
        server.post_transform(tool_device(0x0A), pose(0), T0_NS)
        server.post_transform(tool_device(0x0B), pose(1), T0_NS + 1)
        server.post_transform(tool_device(0x0A), pose(2), T0_NS + 2)  # replaces the first
        for k in (3, 0, 2, 1):  # numbered devices: the two highest stay in the state
            server.post_transform(f"Chunk{k}", pose(10 + k), T0_NS + 10 + k)
        client = pyigtl.OpenIGTLinkClient("127.0.0.1", server.address[1])
        try:
            tool = receive(client, "Tool0A")
            np.testing.assert_array_equal(tool.matrix, pose(2).astype(np.float32))
            assert abs(tool.timestamp * 1e9 - (T0_NS + 2)) <= 1
            receive(client, "Tool0B")
            np.testing.assert_array_equal(receive(client, "Chunk3").matrix,
                                          pose(13).astype(np.float32))  # fmt: skip
            receive(client, "Chunk2")
        finally:
            figures = server.close()
            client.stop()
    (one,) = figures["per_client"]
    assert figures["clients"] == 1 and one["sent"] == 4  # Chunk0 and Chunk1 were let go
    assert figures["error"] is None and figures["skipped"] == one["skipped"] == 0


def test_a_client_that_never_reads_costs_the_producer_nothing_and_each_message_is_counted():
    posts = 60
    # stall_s: never dropped as stalled, however loaded the machine: it is due every message
    with IgtlServer(("127.0.0.1", 0), linger_s=0.2, backlog_mb=1.0, stall_s=WAIT_S) as server:
        stuck = socket.socket()
        stuck.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        stuck.connect(server.address)  # and never reads
        client = pyigtl.OpenIGTLinkClient("127.0.0.1", server.address[1])
        try:
            deadline = time.monotonic() + WAIT_S
            while server.figures()["clients"] < 2:  # both accepted: they are due every post
                assert time.monotonic() < deadline, "the clients were not accepted"
                time.sleep(0.01)
            for k in range(posts):  # 192 KiB each, many times what the stuck one can take
                frame = np.full((256, 256, 3), k, np.uint8)
                server.post({"Left": lambda f=frame, k=k: image_message("Left", f, T0_NS + k)})
                # paced by the healthy client: it gets every one, whatever the stuck one does
                got = receive(client, "Left")
                assert abs(got.timestamp * 1e9 - (T0_NS + k)) <= 1 and (got.image[0] == k).all()
        finally:
            figures = server.close()
            client.stop()
            stuck.close()
    assert figures["superseded"] == 0  # each was packed, and due to both clients
    healthy, stuck_one = sorted(figures["per_client"], key=lambda c: -c["sent"])
    assert healthy["sent"] == posts and healthy["skipped"] == healthy["lost"] == 0
    assert stuck_one["sent"] + stuck_one["skipped"] + stuck_one["lost"] == posts, stuck_one
    assert stuck_one["sent"] < posts and stuck_one["skipped"] > 0
    assert figures["dropped"] == stuck_one["skipped"] + stuck_one["lost"]


def test_its_errors_are_its_own_tree_and_name_the_option_and_value():
    assert parse_address("18944", "--igtl") == ("127.0.0.1", 18944)
    assert parse_address("0.0.0.0:18944", "--igtl") == ("0.0.0.0", 18944)
    assert parse_address("[::1]:0", "--igtl") == ("::1", 0)
    assert format_address("::1", 5) == "[::1]:5"
    for text in ("slicer", "host:", ":5", "::1:5", "70000"):
        with pytest.raises(IgtlUsageError, match=f"--igtl '{text}'") as caught:
            parse_address(text, "--igtl")
        assert isinstance(caught.value, ValueError)
    with pytest.raises(IgtlUsageError, match="backlog_mb must be > 0"):
        IgtlServer(("127.0.0.1", 0), backlog_mb=0)
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        server = IgtlServer(("127.0.0.1", port), name="--igtl")
        with pytest.raises(IgtlAddressError, match=f"--igtl 127.0.0.1:{port}: cannot listen"):
            server.start()
        assert issubclass(IgtlAddressError, OSError) and issubclass(IgtlAddressError, IgtlError)
    # never started: closing is safe, twice, and posting is a no-op
    server.post_transform("Tool0A", pose(0), T0_NS)
    assert server.close() == server.close()
    assert server.figures()["clients"] == 0 and server.figures()["superseded"] == 0
