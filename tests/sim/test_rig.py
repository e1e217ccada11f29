"""The simulated rig: both devices off one trajectory and one clock, read through the real
tracker driver and the endoscope source, and scored against the rig's own ground truth."""

from __future__ import annotations

import dataclasses
import threading
import time
from dataclasses import dataclass

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hw.ndi.tracker import Tracker
from hw.sim.motion import SweepMotion
from hw.sim.phantom import knee_phantom
from hw.sim.render import RenderedStereo, RenderedView
from hw.sim.rig import (
    RigConfig,
    SensorMotion,
    SimulatedRig,
    knee_trajectory,
    rms_speed_mm_s,
)

LATENCY_NS = 15_000_000  # a multiple of 5 ms: tracker pose times then coincide with exposures
OFFSET_NS, DRIFT_PPM, JITTER_NS = -2_345_678_901, 250.0, 1_000_000.0
DROPS = (7, 8, 31)
N_FRAMES = 56  # 2.24 s of camera frames
TRACK_S = 2.0
EXACT_MM = 1e-3  # zero noise: only the wire's float32 rounding is left


def rotation_deg(T_a: np.ndarray, T_b: np.ndarray) -> float:
    return float(np.degrees(Rotation.from_matrix(T_a[:3, :3].T @ T_b[:3, :3]).magnitude()))


def translation_mm(T_a: np.ndarray, T_b: np.ndarray) -> float:
    return float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]))


class TinyRenderer:
    """Instant 8×8 frames, for tests about time rather than pixels."""

    def render(self, T_world_cam):
        eye = RenderedView(np.zeros((8, 8, 3), np.uint8), np.zeros((8, 8), np.float32),
                           np.zeros((8, 8), np.uint8), T_world_cam)  # fmt: skip
        return RenderedStereo(eye, eye, T_world_cam)


@pytest.fixture(scope="module")
def phantom():
    return knee_phantom("printed", seed=0)


@dataclass
class Run:
    rig: SimulatedRig
    samples: list  # ToolSample, every tool
    frames: list  # (StereoFrame without images, truth T_world_cam of the frame)


@pytest.fixture(scope="module")
def run(phantom) -> Run:
    """Two seconds of the rig, as fast as possible on the camera side, zero tracker noise."""
    config = RigConfig(
        motion="sweep", speed_mm_s=20.0, realtime=False, n_frames=N_FRAMES,
        camera_offset_ns=OFFSET_NS, camera_drift_ppm=DRIFT_PPM, camera_jitter_ns=JITTER_NS,
        drop_probability=0.0, drop_sequences=DROPS, camera_queue_size=8, truth_history=8,
        tracker_latency_ns=LATENCY_NS, position_noise_mm=0.0, rotation_noise_deg=0.0,
        extra_tools=1, render_threads=2,
    )  # fmt: skip
    rig = SimulatedRig(config, phantom=phantom)
    frames = []

    def read_camera() -> None:
        for frame in rig.camera:
            pose = rig.camera.truth(frame.sequence).T_world_cam
            frames.append((frame, pose, float(frame.left.mean())))

    with rig:
        reader = threading.Thread(target=read_camera)
        reader.start()
        try:
            with Tracker(rig.tracker_path) as tracker:
                samples = list(tracker.samples(TRACK_S))
        finally:
            reader.join()
    return Run(rig, samples, frames)


def sensor_samples(run: Run) -> list:
    return [s for s in run.samples if s.handle == run.rig.sensor_handle and s.valid]


def test_config_writes_every_default_once_and_rejects_what_it_does_not_know():
    config = RigConfig()
    as_toml = {k: list(v) if isinstance(v, tuple) else v for k, v in config.as_dict().items()}
    assert RigConfig.from_dict(as_toml) == config
    with pytest.raises(ValueError, match="unknown keys \\['fsp'\\]"):
        RigConfig.from_dict({"fsp": 30})
    for bad in ({"look": "plastic"}, {"motion": "spin"}, {"speed_mm_s": 0.0},
                {"drop_probability": 1.0}, {"tracker_latency_ns": -1},
                {"tracker_faults": "smoke=0.1"}):  # fmt: skip
        with pytest.raises(ValueError, match=next(iter(bad)).split("_")[0]):
            RigConfig(**bad)


def test_constructor_does_no_io_and_close_is_idempotent():
    threads = threading.active_count()
    rig = SimulatedRig(RigConfig())
    assert threading.active_count() == threads
    for name in ("t0_ns", "tracker_path"):
        with pytest.raises(RuntimeError, match="not been opened"):
            getattr(rig, name)
    rig.close()
    rig.close()
    with pytest.raises(RuntimeError, match="closed"):
        rig.open()


def test_both_devices_start_at_one_explicit_time_origin(run: Run):
    rig = run.rig
    model = rig.tracker.model
    assert rig.tracker.boot == 0
    assert rig.t0_ns == model.epoch_ns == model.boots[0] == rig.camera.t0_ns
    assert rig.tracker_frame(0).t_measured_ns == rig.t0_ns
    assert rig.camera_frame(0).t_exposure_ns == rig.t0_ns
    # Motion time zero is t0 on both sides: camera frame 0 is the trajectory at 0 s, tracker
    # frame 1 (measured at t0 + 25 ms) is the trajectory at 25 ms − latency = 10 ms.
    np.testing.assert_allclose(rig.camera_frame(0).T_world_cam, rig.trajectory.pose_at(0.0))
    assert run.frames[0][0].sequence == 0
    np.testing.assert_allclose(run.frames[0][1], rig.trajectory.pose_at(0.0), atol=1e-9)
    sensor = rig.tracker_frame(1)
    assert sensor.t_pose_ns == rig.t0_ns + 10_000_000
    T_world_cam = sensor.T_world_sensor @ rig.truth.T_sensor_cam
    np.testing.assert_allclose(T_world_cam, rig.trajectory.pose_at(0.010), atol=1e-9)


def test_tracker_reports_the_camera_trajectory_delayed_by_the_latency_through_T_sensor_cam(
    run: Run,
):
    rig, samples = run.rig, sensor_samples(run)
    assert len(samples) >= 20  # ~75 at full rate; a loaded machine may miss some frames
    assert rig.truth.tracker_latency_ns == LATENCY_NS
    for sample in samples:
        t_measured = rig.tracker_frame(sample.frame).t_measured_ns
        expected = rig.T_world_cam(t_measured - LATENCY_NS) @ rig.truth.T_cam_sensor
        assert translation_mm(sample.T_world_sensor, expected) <= EXACT_MM
        assert rotation_deg(sample.T_world_sensor, expected) <= 1e-4
        truth = rig.tracker_frame(sample.frame)
        np.testing.assert_allclose(truth.T_world_sensor, expected, atol=1e-9)
        assert truth.t_pose_ns == t_measured - LATENCY_NS


def test_extra_tools_follow_their_own_motion_with_the_same_latency(run: Run):
    rig = run.rig
    (handle,) = rig.extra_handles
    extra = [s for s in run.samples if s.handle == handle and s.valid]
    assert len(extra) >= 20
    motion = rig.tracker.config.tools[1].motion
    assert isinstance(motion, SensorMotion) and isinstance(motion.carrier, SweepMotion)
    for sample in extra:
        truth = rig.tracker_frame(sample.frame, handle)
        expected = motion.carrier.pose_at((truth.t_pose_ns - rig.t0_ns) / 1e9)
        assert translation_mm(sample.T_world_sensor, expected) <= EXACT_MM


def test_camera_frames_are_rendered_at_the_trajectory_at_their_true_capture_time(run: Run):
    rig, frames = run.rig, run.frames
    period = rig.truth.camera_period_ns
    delivered = [frame.sequence for frame, _, _ in frames]
    assert delivered == [k for k in range(N_FRAMES) if k not in DROPS]
    previous = -1
    for frame, T_world_cam, brightness in frames:
        truth = rig.camera_frame(frame.sequence)
        assert truth.delivered
        assert truth.t_exposure_ns == rig.t0_ns + frame.sequence * period
        assert frame.t_device_ns == truth.t_device_ns
        # as fast as possible: receipt is exposure + latency on the shared clock, not wall time
        assert frame.t_ns == truth.t_exposure_ns + rig.truth.camera_latency_ns
        assert frame.dropped_before == frame.sequence - previous - 1
        previous = frame.sequence
        np.testing.assert_allclose(T_world_cam, truth.T_world_cam, atol=1e-9)
        np.testing.assert_allclose(T_world_cam, rig.T_world_cam(truth.t_exposure_ns), atol=1e-9)
        assert brightness > 5  # the camera looks into the knee, not at nothing
    for sequence in DROPS:
        truth = rig.camera_frame(sequence)
        assert not truth.delivered and truth.t_exposure_ns == rig.t0_ns + sequence * period


def test_camera_clock_is_the_shared_clock_through_the_configured_offset_drift_and_jitter(
    run: Run,
):
    rig = run.rig
    log = rig.camera_clock_log()
    assert list(log.sequence) == list(range(N_FRAMES))  # dropped frames are logged too
    t = log.t_exposure_ns
    ideal = OFFSET_NS + t + DRIFT_PPM * 1e-6 * (t - rig.t0_ns)
    jitter = log.t_device_ns - ideal
    assert abs(jitter.mean()) < 4 * JITTER_NS / np.sqrt(len(t))
    assert 0.65 * JITTER_NS < jitter.std() < 1.35 * JITTER_NS


def test_camera_clock_without_jitter_is_offset_and_drift_exactly():
    config = RigConfig(camera_offset_ns=OFFSET_NS, camera_drift_ppm=DRIFT_PPM, camera_jitter_ns=0,
                       realtime=False, n_frames=500, drop_probability=0.1)  # fmt: skip
    rig = SimulatedRig(config, trajectory=SweepMotion(), renderer=TinyRenderer())
    with rig:
        assert rig.camera.wait_finished(10)
        log = rig.camera_clock_log()
    t, t0 = log.t_exposure_ns, rig.t0_ns
    np.testing.assert_array_equal(
        log.t_device_ns, np.round(OFFSET_NS + t + DRIFT_PPM * 1e-6 * (t - t0))
    )
    slope, intercept = np.polyfit((t - t0) / 1e9, (log.t_device_ns - t0) / 1e9, 1)
    assert slope == pytest.approx(1 + DRIFT_PPM * 1e-6, abs=1e-9)
    assert intercept == pytest.approx(OFFSET_NS / 1e9, abs=1e-9)
    assert 20 < np.count_nonzero(~log.delivered) < 80  # drop_probability 0.1 of 500


def test_tracker_frame_counter_ticks_at_40_hz_on_the_shared_clock(run: Run):
    rig, samples = run.rig, sensor_samples(run)
    period = rig.truth.tracker_period_ns
    receipt_delay = []
    for sample in samples:
        t_measured = rig.tracker_frame(sample.frame).t_measured_ns
        assert t_measured == rig.t0_ns + sample.frame * period
        receipt_delay.append(sample.t_ns - t_measured)
    assert min(receipt_delay) >= 0  # received after measurement, on the same clock
    assert np.median(receipt_delay) < 2 * period


def test_a_tracker_frame_and_a_camera_frame_of_the_same_instant_agree_through_T_sensor_cam(
    run: Run,
):
    rig = run.rig
    camera = {rig.camera_frame(f.sequence).t_exposure_ns: pose for f, pose, _ in run.frames}
    pairs = [
        (sample, camera[rig.tracker_frame(sample.frame).t_pose_ns])
        for sample in sensor_samples(run)
        if rig.tracker_frame(sample.frame).t_pose_ns in camera
    ]
    assert len(pairs) >= 3  # one every 200 ms in the overlap of the two streams
    for sample, T_world_cam in pairs:
        tracked = sample.T_world_sensor @ rig.truth.T_sensor_cam
        assert translation_mm(tracked, T_world_cam) <= EXACT_MM
        assert rotation_deg(tracked, T_world_cam) <= 1e-4
    # and the latency is real: paired by measurement time instead, they disagree by the motion
    by_measurement = [
        (sample, camera[t])
        for sample in sensor_samples(run)
        if (t := rig.tracker_frame(sample.frame).t_measured_ns) in camera
    ]
    assert by_measurement
    errors = [
        translation_mm(s.T_world_sensor @ rig.truth.T_sensor_cam, pose)
        for s, pose in by_measurement
    ]
    assert np.mean(errors) > 0.05


def test_tracker_noise_is_aurora_like_by_default(phantom):
    config = RigConfig(n_frames=0, tracker_latency_ns=0)
    with SimulatedRig(config, phantom=phantom, renderer=TinyRenderer()) as rig:
        with Tracker(rig.tracker_path) as tracker:
            samples = [s for s in tracker.samples(1.5) if s.valid]
        errors_mm, errors_deg = [], []
        for sample in samples:
            truth = rig.tracker_frame(sample.frame)
            errors_mm.append(translation_mm(sample.T_world_sensor, truth.T_world_sensor))
            errors_deg.append(rotation_deg(sample.T_world_sensor, truth.T_world_sensor))
    assert len(samples) >= 15
    assert 0.3 < np.sqrt(np.mean(np.square(errors_mm))) < 0.75  # configured RMS: 0.5 mm
    assert 0.15 < np.sqrt(np.mean(np.square(errors_deg))) < 0.5  # configured RMS: 0.3°


def test_real_time_camera_frames_arrive_after_exposure_on_an_injected_clock():
    offset = 10**12

    def clock():
        return time.monotonic_ns() + offset

    config = RigConfig(realtime=True, n_frames=15, camera_queue_size=16, truth_history=16)
    rig = SimulatedRig(config, trajectory=SweepMotion(), renderer=TinyRenderer(), clock=clock)
    with rig:
        frames = list(rig.camera)
        done = clock()
    assert frames
    for frame in frames:
        truth = rig.camera_frame(frame.sequence)
        due = truth.t_exposure_ns + rig.truth.camera_latency_ns
        assert due <= frame.t_ns <= done
    assert len(rig.camera_clock_log().sequence) == 15


def test_knee_trajectories_portal_and_sweep_at_the_configured_speed(phantom):
    portal = knee_trajectory(phantom, RigConfig(view=2))
    assert portal == phantom.portal_motion(2)
    sweep = knee_trajectory(phantom, RigConfig(view=2, motion="sweep", speed_mm_s=50.0))
    assert rms_speed_mm_s(sweep) == pytest.approx(50.0)
    t = np.arange(0.0, 300.0, 1e-3)
    velocity = np.diff(sweep.poses_at(t)[:, :3, 3], axis=0) / 1e-3
    assert np.sqrt(np.mean(np.sum(velocity**2, axis=1))) == pytest.approx(50.0, rel=0.03)
    # same place and orientation, only faster: the camera still looks into the joint
    np.testing.assert_allclose(sweep.centre_mm, portal.centre_mm)
    np.testing.assert_allclose(sweep.poses_at(t[:1000:97])[:, :3, :3],
                               portal.poses_at(t[:1000:97])[:, :3, :3])  # fmt: skip
    with pytest.raises(ValueError, match="view 99"):
        knee_trajectory(phantom, RigConfig(view=99))


@pytest.mark.parametrize("motion", ["portal", "sweep"])
def test_a_later_start_is_the_same_path_further_along(phantom, motion):
    """`start_s`: another session of the knee, view and speed moves through other phases of the
    sweep (its relative motions differ), along the same path."""
    config = RigConfig(view=1, motion=motion, speed_mm_s=12.0)
    path = knee_trajectory(phantom, config)
    later = knee_trajectory(phantom, dataclasses.replace(config, start_s=37.5))
    t = np.linspace(0.0, 12.0, 301)
    np.testing.assert_allclose(later.poses_at(t), path.poses_at(t + 37.5), atol=1e-9)
    step = lambda m: np.linalg.norm(np.diff(m.poses_at(t)[:, :3, 3], axis=0), axis=1)  # noqa: E731
    assert np.abs(step(later) - step(path)).max() > 0.2 * step(path).max()
    with pytest.raises(ValueError, match="start_s"):
        RigConfig(start_s=-1.0)


def test_the_look_picks_the_knee_phantom():
    rig = SimulatedRig(RigConfig(look="cadaver", seed=3))
    assert (rig.phantom.look, rig.phantom.seed) == ("cadaver", 3)
    assert rig.trajectory == rig.phantom.portal_motion(0)
