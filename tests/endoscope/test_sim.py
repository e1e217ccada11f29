"""The simulated stereo endoscope: clock, sequence/drop and ground-truth properties."""

from __future__ import annotations

import itertools
import time

import numpy as np
import pytest

from hw.endoscope.sim import DeviceClock, SimulatedEndoscope
from hw.sim.motion import SweepMotion
from hw.sim.render import RenderedStereo, RenderedView

PERIOD_NS = 40_000_000
T0_NS = 2_000_000_000_000


class PoseStampRenderer:
    """A trivial renderer: the images carry the pose's x translation (mm, rounded) so a frame
    can be traced back to the pose it was rendered at; depth is the camera's distance to z=0."""

    def __init__(self):
        self.poses = []

    def render(self, T_world_cam):
        self.poses.append(np.array(T_world_cam))
        value = np.uint8(round(T_world_cam[0, 3]) % 256)
        depth = np.full((8, 8), abs(T_world_cam[2, 3]), np.float32)
        labels = np.full((8, 8), 1, np.uint8)
        eye = RenderedView(np.full((8, 8, 3), value, np.uint8), depth, labels, T_world_cam)
        right = RenderedView(eye.bgr.copy(), depth, labels * 2, T_world_cam)
        return RenderedStereo(eye, right, T_world_cam)


def run_fast(n_frames, **kwargs):
    source = SimulatedEndoscope(
        PoseStampRenderer(), SweepMotion(), realtime=False, n_frames=n_frames, t0_ns=T0_NS,
        queue_size=n_frames, truth_history=n_frames, **kwargs,
    )  # fmt: skip
    with source:
        frames = list(source)
    return source, frames


def test_device_timestamps_are_truth_through_offset_and_drift_plus_the_configured_jitter():
    offset_ns, drift_ppm, jitter_ns = -3_700_000_123, 80.0, 1_500_000
    clock = DeviceClock(offset_ns=offset_ns, drift_ppm=drift_ppm, jitter_ns=jitter_ns)
    source, frames = run_fast(2000, clock=clock, seed=7)
    log = source.clock_log()
    t_exp = T0_NS + np.arange(2000) * PERIOD_NS
    assert np.array_equal(log.t_exposure_ns, t_exp)
    ideal = offset_ns + t_exp + drift_ppm * 1e-6 * (t_exp - T0_NS)
    residual = log.t_device_ns - ideal
    assert abs(residual.mean()) < 4 * jitter_ns / np.sqrt(2000)
    assert 0.93 * jitter_ns < residual.std() < 1.07 * jitter_ns
    # the drift is recoverable from the device stamps: slope 1 + 80 ppm
    slope = np.polyfit((t_exp - T0_NS) / 1e9, (log.t_device_ns - T0_NS) / 1e9, 1)[0]
    assert slope == pytest.approx(1 + drift_ppm * 1e-6, abs=2e-6)
    # frames carry the same stamps, and host receipt is exposure + latency
    assert [f.t_device_ns for f in frames] == list(log.t_device_ns)
    assert [f.t_ns for f in frames] == list(t_exp + 30_000_000)


def test_without_jitter_the_device_clock_is_exact():
    clock = DeviceClock(offset_ns=5_000, drift_ppm=-20.0)
    _, frames = run_fast(50, clock=clock, latency_ns=0)
    for k, frame in enumerate(frames):
        t_exp = T0_NS + k * PERIOD_NS
        assert frame.t_device_ns == round(5_000 + t_exp - 20e-6 * (t_exp - T0_NS))
        assert frame.t_ns == t_exp


def test_configured_drops_leave_exact_sequence_gaps():
    drops = {0, 5, 6, 7, 19, 30}
    source, frames = run_fast(40, drop_sequences=drops)
    assert [f.sequence for f in frames] == [k for k in range(40) if k not in drops]
    assert {f.sequence: f.dropped_before for f in frames if f.dropped_before} == {
        1: 1, 8: 3, 20: 1, 31: 1,
    }  # fmt: skip
    log = source.clock_log()
    assert np.array_equal(np.flatnonzero(~log.delivered), sorted(drops))
    assert source.stats.dropped_by_device == len(drops)


def test_random_drops_follow_the_probability_and_the_seed():
    _, frames = run_fast(3000, drop_probability=0.05, seed=3)
    dropped = 3000 - len(frames)
    sigma = np.sqrt(3000 * 0.05 * 0.95)
    assert abs(dropped - 150) < 5 * sigma
    assert sum(f.dropped_before for f in frames) + (2999 - frames[-1].sequence) == dropped
    _, again = run_fast(3000, drop_probability=0.05, seed=3)
    _, other = run_fast(3000, drop_probability=0.05, seed=4)
    assert [f.sequence for f in again] == [f.sequence for f in frames]
    assert [f.sequence for f in other] != [f.sequence for f in frames]


def test_jitter_does_not_depend_on_the_drop_setting():
    clock = DeviceClock(jitter_ns=1e6)
    a, _ = run_fast(100, clock=clock, seed=9)
    b, _ = run_fast(100, clock=clock, seed=9, drop_probability=0.3)
    assert np.array_equal(a.clock_log().t_device_ns, b.clock_log().t_device_ns)


def test_truth_is_the_pose_at_exposure_time_and_the_rendered_depth_and_labels():
    motion = SweepMotion()
    source, frames = run_fast(30, drop_sequences={4})
    for frame in frames:
        truth = source.truth(frame.sequence)
        t_s = (truth.t_exposure_ns - T0_NS) / 1e9
        assert t_s == pytest.approx(frame.sequence * 0.04)
        assert np.allclose(truth.T_world_cam, motion.pose_at(t_s))
        assert frame.left[0, 0, 0] == round(truth.T_world_cam[0, 3]) % 256
        assert np.all(truth.left_depth_mm == np.float32(abs(truth.T_world_cam[2, 3])))
        assert np.all(truth.right_labels == 2) and truth.t_device_ns == frame.t_device_ns
    with pytest.raises(KeyError, match="sequence 4"):
        source.truth(4)


def test_real_time_pacing_at_25_fps():
    source = SimulatedEndoscope(PoseStampRenderer(), SweepMotion(), realtime=True, n_frames=10,
                                latency_ns=0, queue_size=16)  # fmt: skip
    with source:
        started = time.monotonic_ns()
        frames = list(source)
        elapsed_s = (time.monotonic_ns() - started) / 1e9
    # paced by the frame clock: never early; a frame too late for the driver's buffers (a
    # loaded machine) is lost, counted as an overrun and in the next frame's gap
    assert elapsed_s >= 0.36 - 0.01
    sequences = [f.sequence for f in frames]
    assert sequences == sorted(set(sequences)) and set(sequences) <= set(range(10))
    assert len(frames) + source.overruns == 10
    assert [f.dropped_before for f in frames] == [
        s - p - 1 for p, s in zip([-1, *sequences], sequences, strict=False)
    ]
    truths = [source.truth(f.sequence) for f in frames]
    assert all(f.t_ns >= t.t_exposure_ns for f, t in zip(frames, truths, strict=True))


def test_the_real_renderer_drives_the_simulated_endoscope():
    source = SimulatedEndoscope.from_phantom(
        "cadaver", realtime=False, n_frames=2, threads=2, clock=DeviceClock(offset_ns=10**9)
    )
    with source:
        frames = list(source)
    assert [f.sequence for f in frames] == [0, 1]
    truth = source.truth(1)
    assert frames[1].left.shape == frames[1].right.shape == (384, 384, 3)
    assert frames[1].left.dtype == np.uint8 and 10 < frames[1].left.mean() < 245
    assert truth.left_depth_mm.shape == (384, 384) and truth.left_depth_mm.dtype == np.float32
    valid = truth.left_depth_mm > 0
    assert valid.mean() > 0.5 and 1.0 < np.median(truth.left_depth_mm[valid]) < 100.0
    assert set(np.unique(truth.left_labels)) <= {0, 1, 2, 3, 4}
    assert len(set(np.unique(truth.left_labels)) - {0}) >= 1
    assert frames[1].t_device_ns - truth.t_exposure_ns == 10**9
    assert not np.array_equal(frames[0].left, frames[1].left)  # the camera moved


class SlowClockRenderer(PoseStampRenderer):
    """Each render advances the host clock `clock` by 60 ms: a renderer 1.5 frame periods
    slow, on a clock the test controls."""

    def __init__(self, clock: list[int]):
        super().__init__()
        self.clock = clock

    def render(self, T_world_cam):
        self.clock[0] += 60_000_000
        return super().render(T_world_cam)


@pytest.mark.parametrize(("buffers", "delivered"), [(1, [0, 1, 2, 4, 5, 7]), (4, list(range(8)))])
def test_a_late_frame_is_delivered_while_the_driver_buffers_hold_it(buffers, delivered):
    clock = [T0_NS]  # exposures k·40 ms from T0; each render takes 60 ms of this clock
    source = SimulatedEndoscope(
        SlowClockRenderer(clock), SweepMotion(), realtime=True, n_frames=8, t0_ns=T0_NS,
        latency_ns=0, queue_size=8, truth_history=8, buffers=buffers,
        host_clock=lambda: clock[0],
    )  # fmt: skip
    with source:
        frames = list(source)
    # frame k is rendered at 60·n ms (n frames rendered before it) and due at 40·k ms: lost
    # once it is more than `buffers` periods late
    assert [f.sequence for f in frames] == delivered
    assert source.overruns == 8 - len(delivered)
    assert [f.dropped_before for f in frames[1:]] == [
        b.sequence - a.sequence - 1 for a, b in itertools.pairwise(frames)
    ]
