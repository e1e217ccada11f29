"""The outputs on a live run end to end (the simulated rig through the real drivers, as in
tests/live), and their options at the command line's edge."""

from __future__ import annotations

import socket

import pyigtl
import pytest

from inference.live.pipeline import LiveConfig
from inference.live.run import live_outputs, run_live
from inference.outputs.igtl_messages import register_polydata
from tests.live.conftest import SIM
from tests.live.test_live import accounting_holds
from tests.outputs.support import free_port, read_recording
from tests.outputs.test_igtl import WAIT_S


@pytest.mark.slow
def test_a_live_run_streams_to_slicers_client_and_records_a_view(live_cache, tmp_path):
    register_polydata()
    port, rrd = free_port(), tmp_path / "view" / "run.rrd"
    client = pyigtl.OpenIGTLinkClient("127.0.0.1", port)  # connects once the server is up
    try:
        with live_outputs(str(port), str(rrd), announce=None) as outputs:
            slow = socket.create_connection(("127.0.0.1", port))  # and never reads
            figures = run_live(tmp_path / "run", LiveConfig(pose="gt", depth="gt"), sim=SIM,
                               seconds=2.0, cache_root=live_cache, status=None, progress=None,
                               outputs=outputs)  # fmt: skip
        slow.close()
        chunks = figures["chunks"]
        meshes = {c["index"]: client.wait_for_message(f"MapChunk{c['index']}", timeout=WAIT_S)
                  for c in chunks}  # fmt: skip
        latest = {m.device_name: m for m in client.get_latest_messages()}
    finally:
        client.stop()
    # the pipeline, unchanged by its outputs: every frame accounted for, none lost before
    # the skip point (the same bar as tests/live without outputs)
    assert figures["state"] == "complete", figures["error"]
    accounting_holds(figures)
    assert figures["frames"]["frames_received"] + figures["dropped"].get("camera", 0) == 50
    assert figures["dropped"].get("camera_queue", 0) == 0
    # what the client got: every chunk's map, whole, and the stream of poses and images
    assert chunks and all(len(meshes[c["index"]].points) == c["vertices"] for c in chunks)
    assert {"CameraToTracker", "LeftRectified", "Depth", "Labels"} <= set(latest)
    assert latest["LeftRectified"].image.shape == (1, 256, 256, 3)
    igtl = figures["outputs"]["igtl"]
    assert igtl["clients"] == 2 and igtl["error"] is None
    slowest = max(igtl["per_client"], key=lambda c: c["skipped"] + c["lost"])
    assert slowest["skipped"] + slowest["lost"] > 0
    # the recording: each frame that reached fusion, logged or skipped (counted)
    view = figures["outputs"]["viewer"]
    assert view["frames"] + view["frames_skipped"] == figures["frames"]["frames_inferred"]
    rows = read_recording(rrd)
    assert len(rows["/world/camera/image/rgb"]) == view["images"] > 0
    assert {f"/world/map/chunk_{c['index']:03d}" for c in chunks} <= set(rows)


@pytest.mark.parametrize(
    ("option", "message"),
    [
        (["--igtl", "slicer"], "--igtl 'slicer': the port must be an integer"),
        (["--igtl", "[::1"], "--igtl '[::1': expected [HOST:]PORT"),
        (["--viewer", "run.txt"], "--viewer 'run.txt': expected FILE.rrd, serve or serve:"),
    ],
)
def test_bad_output_options_are_one_line_before_any_device(option, message, tmp_path, capsys):
    from arthromap.cli import main

    out = tmp_path / "out"
    # the outputs are checked before the rig file is read
    assert main(["live", "--config", str(tmp_path / "rig.toml"), *option, "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not out.exists()


def test_a_port_in_use_is_refused_before_any_device(tmp_path, capsys):
    from arthromap.cli import main

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        argv = ["live", "--config", str(tmp_path / "rig.toml"), "--igtl", str(port), "--out",
                str(tmp_path / "out")]  # fmt: skip
        assert main(argv) == 1
    assert f"--igtl 127.0.0.1:{port}: cannot listen" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
