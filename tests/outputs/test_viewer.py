"""The live view through the real rerun SDK: a recording read back (rerun.chunk.RrdReader)
holds the run's entities at the frames' host times; frames beyond the queue are counted; a
served view listens on 127.0.0.1 only; without the SDK, the option says how to get it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from inference.outputs.errors import OutputAddressError, OutputUsageError
from inference.outputs.viewer import ViewerOutput, ViewerTarget
from tests.outputs.support import (
    T0_NS,
    chunk,
    frame_and_prediction,
    free_port,
    mesh,
    read_recording,
)

rr = pytest.importorskip("rerun", reason="the viewer extra: pip install -e '.[viewer]'")
ROOT = Path(__file__).resolve().parents[2]


def test_the_recording_holds_the_run_at_the_frames_host_times(tmp_path):
    path = tmp_path / "new" / "run.rrd"  # its folder is made with the first data
    frames = 12
    target = ViewerTarget.parse(str(path))
    with ViewerOutput(target, image_hz=None, queue_frames=frames) as view:
        for k in range(frames):
            frame, prediction = frame_and_prediction(k)
            view.on_frame(frame, prediction, None if k == 4 else frame.T_world_cam)
            if k == 3:
                view.on_partial(0, mesh(7, vertices=30))
        view.on_chunk(chunk(0, range(0, 6)))
        view.on_partial(1, mesh(8, vertices=20))
    figures = view.close()
    assert figures["frames"] == frames and figures["frames_skipped"] == 0
    assert figures["view_ms"]["n"] == frames and figures["chunks"] == 1

    rows = read_recording(path)
    times = [T0_NS + k * 40_000_000 for k in range(frames)]
    expected = {"/", "/world/camera", "/world/camera/image", "/world/camera/image/rgb",
                "/world/camera/image/depth", "/world/camera/image/labels",
                "/world/trajectory/000", "/world/map/chunk_000",
                "/world/map/chunk_001"}  # fmt: skip
    assert expected <= set(rows)
    for entity in ("rgb", "depth", "labels"):
        logged = rows[f"/world/camera/image/{entity}"]
        assert [row["host_time"] for row in logged] == times
        assert [row["frame"] for row in logged] == list(range(frames))
    first, prediction = frame_and_prediction(0)
    assert bytes(rows["/world/camera/image/rgb"][0]["Image:buffer"][0]) == first.left.tobytes()
    labels = rows["/world/camera/image/labels"][0]["SegmentationImage:buffer"][0]
    assert bytes(labels) == prediction.labels.tobytes()
    posed = rows["/world/camera"]  # frame 4 had no pose
    assert [row["host_time"] for row in posed] == times[:4] + times[5:]
    translation = posed[-1]["Transform3D:translation"][0]
    np.testing.assert_allclose(translation, frame_and_prediction(11)[0].T_world_cam[:3, 3],
                               rtol=1e-7)  # fmt: skip
    (strip,) = rows["/world/trajectory/000"][-1]["LineStrips3D:strips"]
    assert len(strip) == frames - 1  # the camera centres of the posed frames
    closed = rows["/world/map/chunk_000"][-1]  # the closed map, at its last frame's time
    assert closed["host_time"] == times[5] and closed["frame"] == 5
    assert len(closed["Mesh3D:vertex_positions"]) == len(chunk(0, range(6)).mesh)
    # each partial map logged or replaced, while waiting, by its chunk's newer map
    assert figures["partials"] + figures["partials_replaced"] == 2
    logged = len(rows["/world/map/chunk_000"]) + len(rows["/world/map/chunk_001"])
    assert logged == figures["partials"] + figures["chunks"]
    assert rows["/world/camera/image"][0].get("host_time") is None  # the Pinhole: static
    classes = rows["/"][0]["AnnotationContext:context"][0]
    names = [c["class_description"]["info"]["label"] for c in classes]
    assert names == ["background", "cartilage", "meniscus", "ACL", "other"]


def test_images_are_logged_at_most_image_hz_and_poses_with_every_frame(tmp_path):
    path = tmp_path / "run.rrd"
    with ViewerOutput(ViewerTarget.parse(str(path)), image_hz=10.0, queue_frames=10) as view:
        for k in range(10):  # 40 ms apart: images with frames 0, 3, 6 and 9
            frame, prediction = frame_and_prediction(k)
            view.on_frame(frame, prediction, frame.T_world_cam)
    figures = view.close()
    assert figures["frames"] == 10 and figures["images"] == 4
    rows = read_recording(path)
    for entity in ("rgb", "depth", "labels"):
        assert [row["frame"] for row in rows[f"/world/camera/image/{entity}"]] == [0, 3, 6, 9]
    assert len(rows["/world/camera"]) == 10


def test_frames_beyond_the_queue_are_skipped_and_counted(tmp_path):
    path = tmp_path / "run.rrd"
    with ViewerOutput(ViewerTarget.parse(str(path)), image_hz=None, queue_frames=1) as view:
        for k in range(30):
            view.on_frame(*frame_and_prediction(k), None)
    figures = view.close()
    assert figures["frames"] + figures["frames_skipped"] == 30
    assert len(read_recording(path)["/world/camera/image/rgb"]) == figures["frames"]


def test_a_recording_that_exists_is_refused_without_force(tmp_path):
    path = tmp_path / "run.rrd"
    path.write_bytes(b"mine")
    with pytest.raises(OutputUsageError, match=r"exists \(use --force to replace it\)"):
        ViewerTarget.parse(str(path))
    assert ViewerTarget.parse(str(path), force=True).path == path
    (tmp_path / "dir.rrd").mkdir()
    with pytest.raises(OutputUsageError, match="is not a file"):
        ViewerTarget.parse(str(tmp_path / "dir.rrd"), force=True)
    with pytest.raises(OutputUsageError, match=r"expected FILE\.rrd, serve or serve:"):
        ViewerTarget.parse(str(tmp_path / "run.txt"))
    with pytest.raises(OutputUsageError, match="the port must be 1"):
        ViewerTarget.parse("serve:0")
    assert path.read_bytes() == b"mine"


def listening(port: int) -> set[str]:
    """The local addresses (hex, as /proc/net/tcp writes them) listening on `port`."""
    found = set()
    for line in Path("/proc/net/tcp").read_text(encoding="ascii").splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        address, hex_port = local.split(":")
        if state == "0A" and int(hex_port, 16) == port:
            found.add(address)
    return found


def test_a_served_view_listens_on_loopback_only_and_a_busy_port_is_refused():
    port = free_port()
    view = ViewerOutput(ViewerTarget.parse(f"serve:{port}")).start()
    try:
        assert listening(port) == {"0100007F"}  # 127.0.0.1, not 0.0.0.0
        with pytest.raises(OutputAddressError, match=f"serve:127.0.0.1:{port}: cannot serve"):
            ViewerOutput(ViewerTarget.parse(f"serve:127.0.0.1:{port}")).start()
    finally:
        view.close()


def test_without_the_sdk_the_option_says_how_to_get_it(tmp_path):
    out, rrd = tmp_path / "out", tmp_path / "run.rrd"
    # the outputs are checked before the rig file is read
    argv = ["live", "--config", str(tmp_path / "rig.toml"), "--viewer", str(rrd), "--out", str(out)]
    code = ("import sys; sys.modules['rerun'] = None; from arthromap.cli import main; "
            f"sys.exit(main({argv!r}))")  # fmt: skip
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)  # fmt: skip
    assert done.returncode == 1
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "pip install -e '.[viewer]'" in lines[0], done.stderr
    assert not out.exists() and not rrd.exists()
