"""`arthromap live` end to end on real components: the simulated Aurora through the real driver
(in its own process), the simulated camera from its render cache or the real V4L2 source on a
fake kernel, the real synchroniser, onnxruntime with the shipped models, Open3D fusion; scored
against the simulator's truth."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from hw.endoscope.fake_v4l2 import FakeCamera, FakeFormat
from inference.fusion.ply import read_ply
from inference.live.errors import LiveOutputExistsError, LiveUsageError
from inference.live.pipeline import LiveConfig
from inference.live.run import load_models, run_live
from tests.live.conftest import SIM
from tests.live.support import (
    SlowNets,
    SlowObserver,
    accounting_holds,
    real_rig_run,
    sbs_frame,
)

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_true_depth_labels_and_poses_make_a_map_within_the_quality_bar(live_cache, tmp_path):
    out = tmp_path / "run"
    figures = run_live(out, LiveConfig(pose="gt", depth="gt"), sim=SIM, seconds=2.0,
                       cache_root=live_cache, status=None, progress=None)  # fmt: skip
    s = figures["summary"]
    assert figures["state"] == "complete", figures["error"]
    assert s["chamfer_mm"] <= 0.05 and s["label_acc"] >= 0.97, s
    accounting_holds(figures)
    received = figures["frames"]["frames_received"]
    # 2 s at 25 fps: every frame received or counted (the simulated camera's own random drops,
    # its source queue's on a busy machine)
    dropped = figures["dropped"]
    assert received + dropped.get("camera", 0) + dropped.get("camera_queue", 0) == 50
    for chunk in figures["chunks"]:
        mesh = read_ply(out / chunk["files"][0])
        assert len(mesh) == chunk["vertices"] > 1000
        assert (out / f"chunk_{chunk['index']:03d}.png").stat().st_size > 1000
    for name in ("report.md", "trajectory.png", "figures.json", "calibration/stereo.yaml"):
        assert (out / name).is_file(), name
    assert "| map Chamfer (mm) |" in (out / "report.md").read_text(encoding="utf-8")


@pytest.mark.slow
def test_a_pipeline_slower_than_the_camera_skips_at_one_point_and_counts_it(
    live_cache, tmp_path, monkeypatch
):
    slow = SlowNets(load_models(ROOT / "models", threads=1), delay_s=0.12)
    monkeypatch.setattr(
        "inference.live.run.load_models", lambda folder, threads, refine_pose, refine_depth: slow
    )
    figures = run_live(tmp_path / "run", LiveConfig(), sim=SIM, seconds=2.0,
                       cache_root=live_cache, status=None, progress=None)  # fmt: skip
    assert figures["state"] == "complete", figures["error"]
    accounting_holds(figures)
    frames = figures["frames"]
    # ≥ 120 ms a frame against 40 ms between frames: at most a third get through
    assert frames["frames_inferred"] <= 0.4 * frames["frames_synced"]
    assert figures["dropped"]["busy"] >= 0.6 * frames["frames_synced"]
    # what was skipped was the older frame: the frame the networks take is the latest offered
    # (one camera period old, 12-15 ms idle and at load 6), where keeping the older would make
    # it wait a whole stage (≥ 120 ms); the latency itself is a figure of the machine's load
    assert figures["timing_ms"]["slot_wait"]["p50"] < 60


@pytest.mark.slow
def test_ctrl_c_stops_cleanly_and_still_writes_the_report(live_cache, tmp_path):
    out = tmp_path / "run"
    command = [
        sys.executable,
        "-m",
        "arthromap",
        "live",
        "--sim",
        "--seconds",
        "3",
        "--pose",
        "gt",
        "--depth",
        "gt",
        "--cache",
        str(live_cache),
        "--out",
        str(out),
    ]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    process = subprocess.Popen(
        command,
        stderr=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=env,
        cwd=ROOT,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        assert process.stderr is not None
        for line in process.stderr:  # the first status line: the camera is running
            if line.startswith("live ") and " in " in line and "in  0.0" not in line:
                break
        process.send_signal(signal.SIGINT)
        stdout, stderr = process.communicate(timeout=60)
    finally:
        process.kill()
    assert process.returncode == 0, stderr
    figures = json.loads((out / "figures.json").read_text(encoding="utf-8"))
    assert figures["state"] == "stopped"
    assert 0 < figures["frames"]["frames_fused"] < 3 * 25
    accounting_holds(figures)
    assert figures["chunks"] and (out / figures["chunks"][0]["files"][0]).is_file()
    assert "report:" in stdout and "stopping" in stderr


@pytest.mark.slow
def test_a_tracker_slower_to_start_than_the_margin_fails_the_run_saying_so(tmp_path):
    """The simulated camera's first frame is due 40 ms after the Aurora's power-up: the driver
    cannot connect that fast, and the run says so instead of serving frames off their grid."""
    figures = run_live(tmp_path / "run", LiveConfig(pose="gt", depth="gt"), sim=SIM,
                       seconds=0.2, cache_root=tmp_path / "cache", status=None, progress=None,
                       start_margin_s=0.04)  # fmt: skip
    assert figures["state"] == "failed"
    assert "the tracker took more than 0.04 s to start" in figures["error"], figures["error"]
    assert figures["frames"]["frames_received"] == 0
    assert (tmp_path / "run" / "report.md").is_file()


@pytest.mark.slow
def test_a_stalled_camera_is_reported_and_the_run_ends(tmp_path):
    camera = FakeCamera(
        "/dev/video0",
        formats=(FakeFormat("MJPG", ((768, 384),), (25,)),),
        frame_source=sbs_frame,
        lost_frames=frozenset(range(50, 100_000)),
    )
    figures = real_rig_run(tmp_path, camera, config=LiveConfig(seconds=20.0, stall_s=1.0))
    assert figures["seconds"] < 10  # 50 frames and the 1 s stall bound, not the 20 s asked
    assert figures["state"] == "failed"
    assert figures["error"] == "the camera delivered no frame for 1.0 s (stalled or unplugged)"
    dropped = figures["dropped"]
    received = figures["frames"]["frames_received"]
    # the frames the camera sent before it stopped, each received or counted as dropped (those
    # lost after the last received one have no later frame to count them: at most 50 in all).
    # 2 s of frames: at load 11 a run's reader once started after all of 20 had been lost.
    counted = received + dropped.get("camera", 0) + dropped.get("camera_queue", 0)
    assert 0 < received <= counted <= 50
    accounting_holds(figures)
    assert (tmp_path / "run" / "report.md").is_file()


@pytest.mark.slow
def test_an_unplugged_camera_is_reported_with_the_drivers_error(tmp_path):
    camera = FakeCamera(
        "/dev/video0",
        formats=(FakeFormat("MJPG", ((768, 384),), (25,)),),
        frame_source=sbs_frame,
        disconnect_after=15,
    )
    slow = SlowObserver(0.2)  # fusion at 5 fps: frames are past inference when the camera goes
    figures = real_rig_run(tmp_path, camera, outputs=(slow,))
    assert figures["state"] == "failed"
    assert "/dev/video0" in figures["error"] and "Disconnect" in figures["error"]
    dropped = figures["dropped"]
    received = figures["frames"]["frames_received"]
    # the frames the camera sent before it stopped, each received or counted as dropped (those
    # lost after the last received one have no later frame to count them: at most 15 in all)
    counted = received + dropped.get("camera", 0) + dropped.get("camera_queue", 0)
    assert received <= counted <= 15  # (a loaded machine may read none before the unplug)
    accounting_holds(figures)  # a device's failure still fuses each frame past the skip point
    assert figures["outputs"]["slow"]["frames"] == figures["frames"]["frames_inferred"]


def test_the_output_folder_is_checked_before_any_device(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine", encoding="utf-8")
    (out / "chunk_000_mesh.ply").write_text("old", encoding="utf-8")
    sim = dataclasses.replace(SIM, look="printed")  # a cache would be rendered: it must not be
    with pytest.raises(LiveOutputExistsError, match="not empty"):
        run_live(out, LiveConfig(), sim=sim, cache_root=tmp_path / "cache", status=None)
    with pytest.raises(LiveUsageError, match=r"--calib .* is inside --out"):
        run_live(out, LiveConfig(), sim=sim, calibration_dir=out / "calibration", force=True,
                 cache_root=tmp_path / "cache", status=None)  # fmt: skip
    with pytest.raises(LiveUsageError, match=r"needs exactly one \*_depth.onnx, found none"):
        run_live(out, LiveConfig(), sim=sim, models=tmp_path, force=True,
                 cache_root=tmp_path / "cache", status=None)  # fmt: skip
    assert not (tmp_path / "cache").exists()
    # --force removed an earlier run's map, never the user's file
    assert (out / "notes.txt").read_text(encoding="utf-8") == "mine"
    assert not (out / "chunk_000_mesh.ply").exists()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--sim", "--seconds", "0"], "--seconds: '0': must be a number > 0"),
        (["--sim", "--seconds", "nan"], "--seconds: 'nan': must be a number > 0"),
        (["--sim", "--chunk", "0"], "--chunk: '0': must be an integer >= 1"),
        (["--sim", "--pose", "imu"], "--pose: invalid choice: 'imu'"),
    ],
)
def test_bad_values_are_refused_before_anything_runs(argv, message, tmp_path, capsys):
    from arthromap.cli import main

    with pytest.raises(SystemExit) as exit_:
        main(["live", *argv, "--out", str(tmp_path / "out")])
    assert exit_.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("option", [["--cache", "c"], ["--tracker-noise", "0,0"]])
def test_simulator_options_without_sim_are_refused_in_one_line(option, tmp_path, capsys):
    from arthromap.cli import main

    argv = ["live", "--config", "rig.toml", *option, "--out", str(tmp_path / "out")]
    assert main(argv) == 1
    assert f"{option[0]}" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_the_rig_files_sync_section_sets_the_live_synchroniser(tmp_path):
    """`live --config` reads the rig file's [sync] as `record --config` does: its time offset
    over the calibration folder's, and its wait; without [sync], the calibration's offset."""
    from capture.calib_files import write_rig_truth
    from hw.sim.rig import SimulatedRig
    from inference.live.devices import rig_devices

    truth = SimulatedRig().truth
    calibration = write_rig_truth(tmp_path / "calib", truth)
    rig = '[tracker]\nport = "/dev/ttyUSB0"\n\n[camera]\ndevices = ["/dev/video0"]\n'
    plain, synced = tmp_path / "plain.toml", tmp_path / "synced.toml"
    plain.write_text(rig, encoding="utf-8")
    synced.write_text(rig + "\n[sync]\ntime_offset_ms = 2.5\nmax_wait_ms = 80\n", encoding="utf-8")
    devices = rig_devices(synced, calibration)
    assert devices.calibration.time_offset_ns == 2_500_000
    assert devices.sync == {"max_wait_ns": 80_000_000}
    devices = rig_devices(plain, calibration)
    offset = truth.tracker_latency_ns - truth.camera_latency_ns
    assert offset != 0 and devices.calibration.time_offset_ns == offset
