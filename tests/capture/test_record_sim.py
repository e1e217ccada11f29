"""`arthromap record --sim` end to end on a short session: the simulated rig (the Aurora in its
own process) through the real driver and the synchroniser into a session that passes `dataset
check` and reads back with every recorded ``T_world_cam`` equal to the rig's truth at the
frame's true exposure time, within the sync figures (tracker noise off).

The renderer is a cheap stand-in that is slower than real time (it sleeps, releasing the
interpreter lock), so the recording runs in the ``--pace render`` regime of the real ray caster
— frames lag the clock, the tracker runs ahead — without taking the test's time in ray casts.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from capture.calib_files import write_rig_truth
from capture.check import check_session
from capture.dataset import Session
from capture.rig_record import record_simulated, sim_rig_config
from capture.session import RecorderConfig
from hw.ndi.sim_process import AuroraProcess
from hw.sim.motion import SweepMotion
from hw.sim.render import RenderedStereo, RenderedView
from hw.sim.rig import SimulatedRig
from tests.capture.support import image

SECONDS = 3.0
RENDER_S = 0.05  # slower than the 40 ms frame period: frames lag the clock, as ray casts do
POSE_RMS_MM, POSE_MAX_MM = 0.05, 0.15  # tracker noise off: only timing and interpolation
WARM_UP_FRAMES = 10
POSE_MAX_DEG = 0.1  # timing error × angular speed


class SlowTexturedRenderer:
    """384×384 textured frames (the recorder's real size), `RENDER_S` a pair."""

    def __init__(self) -> None:
        self.count = 0

    def render(self, T_world_cam: np.ndarray) -> RenderedStereo:
        time.sleep(RENDER_S)
        self.count += 1
        left = image(self.count)
        depth = np.full(left.shape[:2], 40.0, np.float32)
        labels = np.ones(left.shape[:2], np.uint8)
        return RenderedStereo(
            RenderedView(left, depth, labels, T_world_cam),
            RenderedView(np.roll(left, 3, axis=1), depth, labels, T_world_cam),
            T_world_cam,
        )


def angle_deg(T_a: np.ndarray, T_b: np.ndarray) -> float:
    return float(np.degrees(Rotation.from_matrix(T_a[:3, :3].T @ T_b[:3, :3]).magnitude()))


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("record-sim")
    calibration = write_rig_truth(root / "calib", SimulatedRig().truth)
    config = sim_rig_config(SECONDS, position_noise_mm=0.0, rotation_noise_deg=0.0,
                            drop_probability=0.0, motion="sweep")  # fmt: skip
    rigs: list[SimulatedRig] = []

    def make_rig(rig_config):
        rigs.append(SimulatedRig(rig_config, trajectory=SweepMotion(),
                                 renderer=SlowTexturedRenderer()))  # fmt: skip
        return rigs[0]

    manifest = record_simulated(root / "session", calibration, rig_config=config,
                                recorder_config=RecorderConfig(durable=False),
                                make_rig=make_rig, status=None)  # fmt: skip
    return root / "session", manifest, rigs[0]


def test_the_cli_records_with_the_aurora_in_its_own_process():
    assert sim_rig_config(SECONDS).tracker_process
    assert sim_rig_config(SECONDS).n_frames == 75


def test_a_short_session_records_every_frame_and_passes_the_check(recorded):
    path, manifest, rig = recorded
    assert isinstance(rig.tracker, AuroraProcess) and not rig.tracker.running
    assert manifest.state == "complete"
    assert manifest.counts.frames == 75 and manifest.counts.dropped_frames == 0
    refused = manifest.refused_poses or {}
    # honest counts: every frame has a pose or a counted refusal
    assert manifest.counts.poses + sum(refused.values()) == manifest.counts.frames
    # the camera starts once the tracker delivers: no frame precedes the first sample
    assert "NO_SAMPLE_BEFORE" not in refused
    assert manifest.counts.poses >= 0.8 * manifest.counts.frames, refused  # 100 % when idle
    report = check_session(path)
    assert report.ok, report.problems


def test_the_reader_gives_back_the_true_camera_poses(recorded):
    path, _, rig = recorded
    session = Session(path)
    assert session.has_pose[0]  # the first frame is bracketed too
    errors_mm, errors_deg = [], []
    for row in np.flatnonzero(session.has_pose):
        truth = rig.camera_frame(session.frames[row].sequence)
        T_true = rig.T_world_cam(truth.t_exposure_ns)
        errors_mm.append(np.linalg.norm(session.T_world_cam[row][:3, 3] - T_true[:3, 3]))
        errors_deg.append(angle_deg(session.T_world_cam[row], T_true))
    errors_mm = np.array(errors_mm)
    # The clock fits need a few tracker samples before their timestamps reach the sync figures:
    # the first frames may be a few tenths of a millimetre off, never more.
    settled = slice(WARM_UP_FRAMES, None)
    assert np.sqrt(np.mean(errors_mm[settled] ** 2)) <= POSE_RMS_MM
    assert errors_mm.max() <= 0.5 and errors_mm[settled].max() <= POSE_MAX_MM
    assert max(errors_deg[settled]) <= POSE_MAX_DEG


def test_the_tum_file_holds_the_same_poses_at_the_frame_times(recorded):
    path, _, _ = recorded
    session = Session(path)
    rows = np.loadtxt(path / "poses.tum", comments="#", ndmin=2)
    assert len(rows) == session.has_pose.sum()
    posed = np.flatnonzero(session.has_pose)
    np.testing.assert_allclose(rows[:, 0], session.t_ns[posed] / 1e9, atol=1e-9)
    np.testing.assert_allclose(rows[:, 1:4], session.T_world_cam[posed][:, :3, 3], atol=1e-5)
    quat = Rotation.from_quat(rows[:, 4:8]).as_matrix()
    np.testing.assert_allclose(quat, session.T_world_cam[posed][:, :3, :3], atol=1e-6)
