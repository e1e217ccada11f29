"""The simulated Aurora in its own process: the same measurements an in-process simulator
serves, the truth computed in the parent, a clean stop, and no orphans when the parent dies.
Also the rig's late camera start (`open(camera=False)`, `start_camera`)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hw.ndi.sim_model import FIRST_HANDLE, ModelConfig, SimTool
from hw.ndi.sim_process import AuroraProcess
from hw.ndi.tracker import Tracker
from hw.sim.motion import SweepMotion
from hw.sim.rig import RigConfig, SimulatedRig
from tests.sim.test_rig import EXACT_MM, TinyRenderer, rotation_deg, translation_mm

TRACK_S = 1.5


def _gone(pid: int) -> bool:
    """The process has exited (a zombie no reaper collected counts as exited)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return True
    return state in ("Z", "X")


def _wait_gone(pid: int, deadline_s: float = 30.0) -> bool:
    end = time.monotonic() + deadline_s  # a liveness bound, not a timing assertion
    while not _gone(pid):
        if time.monotonic() > end:
            return False
        time.sleep(0.05)
    return True


def _track(rig: SimulatedRig) -> list:
    with Tracker(rig.tracker_path) as tracker:
        return [s for s in tracker.samples(TRACK_S) if s.valid]


def test_out_of_process_tracker_serves_the_truth_the_parent_computes():
    config = RigConfig(tracker_process=True, position_noise_mm=0.0, rotation_noise_deg=0.0,
                       extra_tools=1, n_frames=0)  # fmt: skip
    rig = SimulatedRig(config, trajectory=SweepMotion(), renderer=TinyRenderer())
    with rig:
        assert isinstance(rig.tracker, AuroraProcess) and rig.tracker.running
        assert rig.tracker.pid != os.getpid()
        samples = _track(rig)
        assert rig.tracker.boot == 0
    assert len(samples) >= 20  # ~120 at full rate (two tools)
    assert {s.handle for s in samples} == {rig.sensor_handle, *rig.extra_handles}
    latency = rig.truth.tracker_latency_ns
    for sample in samples:
        truth = rig.tracker_frame(sample.frame, sample.handle)
        assert truth.t_measured_ns == rig.t0_ns + sample.frame * rig.truth.tracker_period_ns
        assert translation_mm(sample.T_world_sensor, truth.T_world_sensor) <= EXACT_MM
        assert rotation_deg(sample.T_world_sensor, truth.T_world_sensor) <= 1e-4
        if sample.handle == rig.sensor_handle:  # the camera trajectory through T_sensor_cam
            expected = rig.T_world_cam(truth.t_measured_ns - latency) @ rig.truth.T_cam_sensor
            assert translation_mm(sample.T_world_sensor, expected) <= EXACT_MM
    assert not rig.tracker.running


def test_with_noise_the_child_sends_exactly_the_records_the_parent_recomputes():
    config = RigConfig(tracker_process=True, n_frames=0)  # Aurora-like noise on
    with SimulatedRig(config, trajectory=SweepMotion(), renderer=TinyRenderer()) as rig:
        samples = _track(rig)
    assert len(samples) >= 10
    for sample in samples:
        record = rig.tracker_frame(sample.frame).record
        assert sample.translation_mm == record.translation_mm  # the same float32 values
        w, x, y, z = record.rotation_wxyz
        np.testing.assert_allclose(sample.rotation_xyzw, (x, y, z, w), atol=1e-7)


def test_the_process_stops_idempotently_ignores_ctrl_c_and_forwards_device_events():
    tool = SimTool(motion=SweepMotion())
    aurora = AuroraProcess(ModelConfig(tools=(tool,)))
    aurora.stop()  # before start: nothing to do
    with pytest.raises(RuntimeError, match="not started"):
        aurora.model  # noqa: B018
    with pytest.raises(RuntimeError, match="not started"):
        aurora.path  # noqa: B018
    with aurora:
        path, pid = Path(aurora.path), aurora.pid
        assert path.is_symlink() and pid is not None
        os.kill(pid, signal.SIGINT)  # a terminal's Ctrl-C is the parent's to handle
        aurora.reset()
        assert aurora.boot == 1 and aurora.stats["resets"] == 1
        assert aurora.truth(FIRST_HANDLE, 0).t_ns == aurora.model.boots[1]
        with pytest.raises(ValueError, match="unknown fault"):
            aurora.inject("nonsense")
    assert _gone(pid) and not path.parent.exists()
    aurora.stop()


CHILD_OF_A_DYING_PARENT = """
import os, signal, sys, time
from hw.ndi.sim_model import ModelConfig
from hw.ndi.sim_process import AuroraProcess
aurora = AuroraProcess(ModelConfig()).start()
print(aurora.pid, aurora.path, flush=True)
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_the_child_exits_when_its_parent_is_killed():
    parent = subprocess.run([sys.executable, "-c", CHILD_OF_A_DYING_PARENT], capture_output=True,
                            text=True, timeout=120, cwd=Path(__file__).parents[2])  # fmt: skip
    assert parent.returncode == -signal.SIGKILL, parent.stderr
    pid, path = parent.stdout.split()
    assert _wait_gone(int(pid)), f"simulator process {pid} outlived its parent"
    assert not Path(path).parent.exists()  # and removed its device on the way out


def test_tracker_process_needs_the_shared_monotonic_clock():
    rig = SimulatedRig(RigConfig(tracker_process=True), trajectory=SweepMotion(),
                       renderer=TinyRenderer(), clock=lambda: time.monotonic_ns() + 1)  # fmt: skip
    with pytest.raises(ValueError, match="tracker_process needs the default clock"):
        rig.open()


def test_a_camera_started_later_shows_the_trajectory_since_the_rig_origin():
    config = RigConfig(
        realtime=False, n_frames=6, drop_probability=0.0, camera_queue_size=8, truth_history=8
    )
    rig = SimulatedRig(config, trajectory=SweepMotion(), renderer=TinyRenderer())
    rig.open(camera=False)
    with rig:
        assert rig.camera is None
        with pytest.raises(RuntimeError, match="no camera yet"):
            rig.camera_clock_log()
        camera = rig.start_camera()
        with pytest.raises(RuntimeError, match="camera already started"):
            rig.start_camera()
        frames = list(camera)
    assert camera.t0_ns > rig.t0_ns and len(frames) == 6
    for frame in frames:
        truth = rig.camera_frame(frame.sequence)
        assert truth.t_exposure_ns == camera.t0_ns + frame.sequence * rig.truth.camera_period_ns
        np.testing.assert_allclose(camera.truth(frame.sequence).T_world_cam,
                                   rig.T_world_cam(truth.t_exposure_ns), atol=1e-9)  # fmt: skip
