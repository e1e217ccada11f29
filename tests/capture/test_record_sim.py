"""`arthromap record --sim` end to end on a short session: the simulated rig (the Aurora in its
own process) through the real driver and the synchroniser into a session that passes `dataset
check` and reads back with every recorded ``T_world_cam`` equal to the rig's truth at the
frame's true exposure time, within the sync figures (tracker noise off).

The renderer is a cheap stand-in that is slower than real time (it sleeps, releasing the
interpreter lock), so the recording runs in the ``--pace render`` regime of the real ray caster
— frames lag the clock, the tracker runs ahead — without taking the test's time in ray casts.

Ground truth: every frame's true pose (gt/poses.tum) is the rig's at its true exposure, stamped
as poses.tum stamps it; the training reader gives it back, and the true relative motion. A
second, shorter recording goes through ``arthromap record --sim`` with the motion options (a
fast sweep of the knee, a noisier tracker): the tracked poses then differ from the truth by
about the noise asked for. The options' bad values are refused before anything is made.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from arthromap.cli import build_parser
from capture import layout
from capture.calib_files import write_rig_truth
from capture.check import check_session
from capture.dataset import Session, StereoPairDataset, relative_motion
from capture.record_cli import run_record
from capture.session import RecorderConfig
from capture.sim_record import SIM_AMPLITUDE_MAX_MM, record_simulated, sim_rig_config
from hw.ndi.sim_process import AuroraProcess
from hw.sim.motion import SweepMotion
from hw.sim.phantom import KNEE_VIEWPOINTS
from hw.sim.render import RenderedStereo, RenderedView
from hw.sim.rig import RigConfig, SimulatedRig, rms_speed_mm_s
from tests.capture.support import image

pytestmark = pytest.mark.slow  # each test records through the simulated rig

SECONDS = 3.0
RENDER_S = 0.05  # slower than the 40 ms frame period: frames lag the clock, as ray casts do
# Tracker noise off: the pose errors are the timing errors × the sweep's speed (18 mm/s RMS).
# An idle machine times frames to ~1 ms (0.02–0.05 mm RMS); a loaded CI host's scheduling delays
# reach a few ms. The bounds allow 8 ms RMS: a frame paired with its neighbour's pose (40 ms,
# 0.7 mm) or half a frame off still fails.
POSE_RMS_MM, POSE_MAX_MM = 0.15, 0.3
WARM_UP_FRAMES = 10
POSE_MAX_DEG = 0.2  # timing error × angular speed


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


def test_the_driver_polls_every_frame_of_the_aurora(recorded):
    """The driver runs in its own process: its reader is never starved by the recorder's
    threads (the renderer, the image encoding), so it reads nearly every 40 Hz frame of the
    sensor's. In the recorder's process it lost 1-6 frames of ~270 on an idle machine, 10-14 of
    ~440 (3 %) beside three busy processes; from its own, 0-2 of ~700 at load 7-8, 0 idle. The
    bound is a loaded machine's, above both: it catches a reader starved for good."""
    path, _, rig = recorded
    log = layout.read_tracker_csv(path)
    frames = np.sort(log.frame[log.handle == rig.sensor_handle])
    lost = int(frames[-1] - frames[0] + 1 - len(frames))
    assert len(frames) >= 100 and lost <= 0.04 * len(frames), (lost, len(frames))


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


# ------------------------------------------------------------------------------ ground truth


def exposure_truth(rig: SimulatedRig, session: Session) -> np.ndarray:
    """The rig's true T_world_cam at each indexed frame's true exposure: (n, 4, 4)."""
    times = [rig.camera_frame(f.sequence).t_exposure_ns for f in session.frames]
    return rig.T_world_cam(np.array(times, np.int64)).reshape(-1, 4, 4)


def test_gt_poses_hold_the_true_pose_of_every_committed_frame(recorded):
    path, manifest, rig = recorded
    rows = layout.read_tum(path / layout.GT_POSES_TUM)
    session = Session(path)
    assert len(rows) == len(session) == manifest.counts.frames  # one row per committed frame
    truth = exposure_truth(rig, session)
    T = np.array([row.T for row in rows])
    np.testing.assert_allclose(T[:, :3, 3], truth[:, :3, 3], rtol=0, atol=1e-6)  # mm
    np.testing.assert_allclose(T[:, :3, :3], truth[:, :3, :3], rtol=0, atol=1e-8)
    assert manifest.gt["poses"] is True and manifest.gt["pose_frames"] == len(rows)
    assert layout.GT_POSES_TUM in manifest.files


def test_gt_stamps_are_the_stamps_of_poses_tum_and_sync_csv(recorded):
    path, _, _ = recorded
    gt_stamps = [row.text.split()[0] for row in layout.read_tum(path / layout.GT_POSES_TUM)]
    sync = layout.read_sync_csv(path)
    assert [layout.tum_stamp_ns(t) for t in gt_stamps] == [r.t_ns for r in sync]
    tracked = [row.text.split()[0] for row in layout.read_tum(path / layout.POSES_TUM)]
    posed = [i for i, r in enumerate(sync) if r.T_world_cam is not None]
    assert tracked == [gt_stamps[i] for i in posed]  # the same text: evo pairs them exactly


def test_the_reader_and_the_samples_carry_the_truth(recorded):
    path, _, rig = recorded
    session = Session(path)
    assert session.has_pose_gt.all() and session.T_world_cam_gt.shape == (len(session), 4, 4)
    truth = exposure_truth(rig, session)
    np.testing.assert_allclose(session.T_world_cam_gt, truth, rtol=0, atol=1e-6)
    for frame in ("cam", "rect"):
        dataset = StereoPairDataset([session], with_gt=True, motion_frame=frame)
        R = dataset.rectifier(0).R1 if frame == "rect" else None
        for i in (WARM_UP_FRAMES, len(dataset) // 2, len(dataset) - 1):
            sample, (_, a, b) = dataset[i], dataset.pairs[i]
            expected = relative_motion(truth[a], truth[b], R)
            np.testing.assert_allclose(sample.T_t_t1_gt, expected, rtol=0, atol=1e-6)
            # the tracked motion is near the truth (noise off), but it is not the truth
            step = np.linalg.norm(sample.T_t_t1[:3, 3] - expected[:3, 3])
            assert 0 < step < 0.3
    assert StereoPairDataset([session])[0].T_t_t1_gt is None  # only asked for with_gt


# --------------------------------------------------------------- the CLI's motion and noise

NOISY_SECONDS = 2.0
NOISE_MM, NOISE_DEG = 1.0, 0.5  # twice the defaults: the option must be honoured
SPEED_MM_S = 30.0


@pytest.fixture(scope="module")
def noisy(tmp_path_factory):
    root = tmp_path_factory.mktemp("record-sim-noisy")
    calibration = write_rig_truth(root / "calib", SimulatedRig().truth)
    argv = ["record", "--sim", "--seconds", str(NOISY_SECONDS), "--motion", "sweep",
            "--speed", str(SPEED_MM_S), "--view", "1", "--amplitude", "4", "--start-s", "40",
            "--tracker-noise", f"{NOISE_MM},{NOISE_DEG}", "--calib", str(calibration),
            "--out", str(root / "session"), "--no-fsync"]  # fmt: skip
    rigs: list[SimulatedRig] = []

    def make_rig(rig_config: RigConfig) -> SimulatedRig:  # the knee's trajectory, cheap frames
        rigs.append(SimulatedRig(rig_config, renderer=SlowTexturedRenderer()))
        return rigs[0]

    rc = run_record(build_parser().parse_args(argv), make_rig=make_rig)
    return root / "session", rc, rigs[0]


def test_the_motion_options_reach_the_rig_and_the_manifest(noisy):
    path, rc, rig = noisy
    assert rc == 0
    saved = Session(path).manifest.devices["simulated_rig"]
    wanted = {"motion": "sweep", "speed_mm_s": SPEED_MM_S, "view": 1, "amplitude_mm": 4.0,
              "start_s": 40.0, "position_noise_mm": NOISE_MM,
              "rotation_noise_deg": NOISE_DEG}  # fmt: skip
    assert {k: saved[k] for k in wanted} == wanted
    assert RigConfig.from_dict(saved) == rig.config
    assert abs(rms_speed_mm_s(rig.trajectory) - SPEED_MM_S) < 1e-9
    assert check_session(path).ok


def test_tracked_poses_differ_from_the_truth_by_about_the_noise(noisy):
    path, _, rig = noisy
    session = Session(path)
    truth = exposure_truth(rig, session)
    np.testing.assert_allclose(session.T_world_cam_gt, truth, rtol=0, atol=1e-6)
    rows = np.flatnonzero(session.has_pose[WARM_UP_FRAMES:]) + WARM_UP_FRAMES
    assert len(rows) >= 12  # a loaded machine delays tracker samples: some frames are refused
    error_mm = np.linalg.norm(session.T_world_cam[rows, :3, 3] - truth[rows, :3, 3], axis=1)
    error_deg = [angle_deg(session.T_world_cam[r], truth[r]) for r in rows]
    # A pose interpolated between two noisy samples keeps ~0.8 of their RMS noise (measured
    # 0.74-0.95 mm, 0.40-0.42°); the rig's default noise (0.5 mm, 0.3°) would be below the bounds.
    rms_mm, rms_deg = np.sqrt(np.mean(error_mm**2)), np.sqrt(np.mean(np.square(error_deg)))
    assert 0.6 * NOISE_MM <= rms_mm <= 1.2 * NOISE_MM, rms_mm
    assert 0.6 * NOISE_DEG <= rms_deg <= 1.2 * NOISE_DEG, rms_deg


def test_the_amplitude_bounds_cover_every_view_of_the_knee():
    assert len(SIM_AMPLITUDE_MAX_MM) == len(KNEE_VIEWPOINTS)
    assert min(SIM_AMPLITUDE_MAX_MM) >= RigConfig().amplitude_mm  # the default fits every view


BAD_OPTIONS = [
    (["--motion", "walk"], "--motion", "walk"),
    (["--motion", "sweep", "--speed", "0"], "--speed", "0"),
    (["--motion", "sweep", "--speed", "-5"], "--speed", "-5"),
    (["--motion", "sweep", "--speed", "1000"], "--speed", "1000"),
    (["--motion", "sweep", "--speed", "fast"], "--speed", "fast"),
    (["--speed", "20"], "--speed", "20"),  # portal (the default) has no speed to set
    (["--view", "-1"], "--view", "-1"),
    (["--view", str(len(KNEE_VIEWPOINTS))], "--view", str(len(KNEE_VIEWPOINTS))),
    (["--view", "1.5"], "--view", "1.5"),
    (["--amplitude", "0"], "--amplitude", "0"),
    (["--amplitude", "-2"], "--amplitude", "-2"),
    (["--amplitude", "nan"], "--amplitude", "nan"),
    (["--amplitude", "50"], "--amplitude", "50"),
    (["--view", "3", "--amplitude", "5"], "--amplitude", "5"),  # fits view 0, not view 3
    (["--tracker-noise", "0.5"], "--tracker-noise", "0.5"),
    (["--tracker-noise", "0.5,0.3,1"], "--tracker-noise", "0.5,0.3,1"),
    (["--tracker-noise=-0.5,0.3"], "--tracker-noise", "-0.5,0.3"),  # argparse: not a number
    (["--tracker-noise", "0.5,-0.3"], "--tracker-noise", "0.5,-0.3"),
    (["--tracker-noise", "50,0.3"], "--tracker-noise", "50,0.3"),
    (["--tracker-noise", "inf,0"], "--tracker-noise", "inf,0"),
    (["--tracker-noise", "a,b"], "--tracker-noise", "a,b"),
    (["--start-s", "-1"], "--start-s", "-1"),
    (["--start-s", "500"], "--start-s", "500"),
    (["--start-s", "nan"], "--start-s", "nan"),
    (["--start-s", "soon"], "--start-s", "soon"),
    (["--seconds", "0"], "--seconds", "0"),
    (["--seconds", "-1"], "--seconds", "-1"),
]


@pytest.mark.parametrize(("options", "option", "value"), BAD_OPTIONS)
def test_bad_motion_options_are_one_line_and_touch_nothing(tmp_path, capsys, options, option,
                                                           value):  # fmt: skip
    out = tmp_path / "session"
    argv = ["record", "--sim", *options, "--calib", str(tmp_path / "calib"), "--out", str(out)]
    rc = run_record(build_parser().parse_args(argv))
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert rc == 2 and len(lines) == 1, captured.err
    assert lines[0].startswith(f"error: {option} ") and value in lines[0], lines[0]
    assert not out.exists() and not captured.out


def test_motion_options_are_refused_for_the_real_rig(tmp_path, capsys):
    out = tmp_path / "session"
    argv = ["record", "--config", str(tmp_path / "rig.toml"), "--motion", "sweep", "--calib",
            str(tmp_path / "calib"), "--out", str(out)]  # fmt: skip
    assert run_record(build_parser().parse_args(argv)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--motion" in err[0] and "--sim" in err[0]
    assert not out.exists()
