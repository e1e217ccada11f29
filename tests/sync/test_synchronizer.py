"""The synchroniser on synthetic tracker and camera streams with known truth."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hw.endoscope.source import StereoFrame
from hw.ndi.replies import HandleStatus, PortStatus
from sync.interpolate import Refusal, pose_error
from sync.synchronizer import SyncedFrame, Synchronizer, SyncUsageError, merge_by_arrival
from sync.synthetic import counter_stream, fast_sweep, stereo_frames, tool_samples

T0 = 1_000_000_000_000
CAM_LATENCY = 30_000_000


def scenario(seconds: float = 12.0, *, seed: int = 0, late: float = 0.01, missing: float = 0.0):
    motion = fast_sweep(100.0)
    trk = counter_stream(int(seconds * 40), 25e6, t0_ns=T0, drift_ppm=50, jitter_ns=3e6,
                         drop_probability=0.05, late_probability=late, counter_start=2**32 - 200,
                         seed=seed)  # fmt: skip
    cam = counter_stream(int(seconds * 25), 40e6, t0_ns=T0 + 7_000_000, drift_ppm=-30,
                         latency_ns=CAM_LATENCY, jitter_ns=2e6, drop_probability=0.03,
                         late_probability=late, seed=seed + 1)  # fmt: skip
    rng = np.random.default_rng(seed + 2)
    samples = tool_samples(trk, motion, t_origin_ns=T0, missing=rng.random(len(trk)) < missing)
    frames = stereo_frames(cam)
    return motion, trk, cam, samples, frames


def run(sync: Synchronizer, events: list) -> list[SyncedFrame]:
    out: list[SyncedFrame] = []
    for event in events:
        out.extend(
            sync.on_frame(event) if isinstance(event, StereoFrame) else sync.on_sample(event)
        )
    return out + sync.flush()


def test_pose_at_frame_time_against_truth() -> None:
    motion, _, cam, samples, frames = scenario()
    sync = Synchronizer(offset_ns=-CAM_LATENCY)
    out = run(sync, merge_by_arrival(samples, frames))
    assert [o.frame.sequence for o in out] == [f.sequence for f in frames]  # all, in order
    ok = np.array([o.reason is Refusal.OK for o in out])
    assert ok[25:].mean() > 0.97
    t_err_ms = (np.array([o.t_ns for o in out]) - cam.t_true_ns) / 1e6
    assert np.sqrt(np.mean(t_err_ms[25:] ** 2)) < 0.2
    est = np.stack([o.T_world_sensor for o in out if o.reason is Refusal.OK])
    true = motion.poses_at((cam.t_true_ns[ok] - T0) / 1e9)
    trans, angle = pose_error(est[25:], true[25:])
    assert np.sqrt(np.mean(trans**2)) < 0.05
    assert np.degrees(np.sqrt(np.mean(angle**2))) < 0.05
    stats = sync.stats
    assert stats.emitted == stats.frames == len(frames) and stats.pending_frames == 0
    assert sum(stats.refused.values()) == int((~ok).sum())


def test_missing_samples_are_refused_with_reason() -> None:
    _, _, _, samples, frames = scenario(6.0, missing=0.2)
    out = run(Synchronizer(offset_ns=-CAM_LATENCY), merge_by_arrival(samples, frames))
    reasons = {o.reason for o in out}
    assert Refusal.SAMPLE_INVALID in reasons and Refusal.OK in reasons
    assert all(o.T_world_sensor is None for o in out if o.reason is not Refusal.OK)


def test_tracker_stall_releases_frames_by_the_wait_bound() -> None:
    _, _, _, samples, frames = scenario(10.0, late=0.0)
    stall = (T0 + 4_000_000_000, T0 + 6_000_000_000)
    kept = [s for s in samples if not stall[0] <= s.t_ns < stall[1]]
    sync = Synchronizer(offset_ns=-CAM_LATENCY, max_wait_ns=100_000_000, max_pending=8)
    out = []
    previous_t = 0
    for event in merge_by_arrival(kept, frames):
        got = sync.on_frame(event) if isinstance(event, StereoFrame) else sync.on_sample(event)
        for o in got:  # released by the first arrival past the bound, if not before
            assert previous_t < o.frame.t_ns + 100_000_000 or o.reason is Refusal.OK
        previous_t = event.t_ns
        out.extend(got)
        assert sync.stats.pending_frames <= 8
    out += sync.flush()
    during = [o for o in out if stall[0] + 100_000_000 < o.frame.t_ns < stall[1] - 100_000_000]
    assert during and all(o.reason is Refusal.NO_SAMPLE_AFTER for o in during)
    assert sync.stats.timed_out >= len(during)
    after = [o for o in out if o.frame.t_ns > stall[1] + 200_000_000]
    assert np.mean([o.reason is Refusal.OK for o in after]) > 0.95


def test_advance_releases_without_arrivals() -> None:
    sync = Synchronizer(max_wait_ns=50_000_000)
    frame = StereoFrame(np.zeros((1, 1, 3), np.uint8), np.zeros((1, 1, 3), np.uint8),
                        t_ns=T0, t_device_ns=0, sequence=0)  # fmt: skip
    assert sync.on_frame(frame) == []
    assert sync.advance(T0 + 49_000_000) == []
    (out,) = sync.advance(T0 + 50_000_000)
    assert out.reason is Refusal.NO_SAMPLE_BEFORE and out.T_world_sensor is None


def test_other_tools_feed_the_clock_but_not_the_poses() -> None:
    _, _, _, samples, frames = scenario(4.0)
    other = [dataclasses.replace(s, handle=11) for s in samples]
    events = merge_by_arrival([x for pair in zip(samples, other, strict=True) for x in pair],
                              frames)  # fmt: skip
    sync = Synchronizer(handle=10, offset_ns=-CAM_LATENCY)
    out = run(sync, events)
    assert sync.tracker_clock.stats.duplicates == len(other)
    assert sync.stats.samples_used == len(samples)
    assert np.mean([o.reason is Refusal.OK for o in out]) > 0.9


def test_out_of_volume_is_refused() -> None:
    _, _, _, samples, frames = scenario(3.0)
    flagged = int(PortStatus.OUT_OF_VOLUME | PortStatus.OCCUPIED)
    samples = [dataclasses.replace(s, port_status=flagged) if s.status is HandleStatus.VALID
               else s for s in samples]  # fmt: skip
    out = run(Synchronizer(offset_ns=-CAM_LATENCY), merge_by_arrival(samples, frames))
    assert {o.reason for o in out[5:-2]} == {Refusal.OUT_OF_VOLUME}


def test_memory_stays_bounded_when_the_camera_stalls() -> None:
    _, _, _, samples, _ = scenario(60.0)
    sync = Synchronizer(buffer_capacity=64)
    for s in samples:
        sync.on_sample(s)
    assert len(sync.poses) == 64 and sync.poses._t.shape == (128,)


def test_bad_configuration() -> None:
    with pytest.raises(SyncUsageError):
        Synchronizer(max_wait_ns=-1)
    with pytest.raises(SyncUsageError):
        Synchronizer(camera_counter="frame")  # type: ignore[arg-type]


def _key(out: list[SyncedFrame]) -> list[tuple]:
    return [
        (
            o.t_ns,
            o.frame.sequence,
            o.reason,
            None if o.T_world_sensor is None else o.T_world_sensor.tobytes(),
        )
        for o in out
    ]


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 1000), shake_ms=st.floats(0.0, 30.0))
def test_interleaving_within_the_bound_does_not_change_the_output(seed, shake_ms) -> None:
    """Arrival order across the streams shaken by up to 30 ms (each stream keeps its own order):
    with a 100 ms wait bound every bracket still arrives in time, so the output is identical."""
    _, _, _, samples, frames = scenario(3.0, seed=seed, late=0.0)
    baseline = run(Synchronizer(offset_ns=-CAM_LATENCY), merge_by_arrival(samples, frames))
    rng = np.random.default_rng(seed)
    keyed = []
    for k, stream in enumerate((samples, frames)):
        shake = np.maximum.accumulate(rng.uniform(0, shake_ms * 1e6, len(stream)))
        keyed += [(e.t_ns + shake[i], k, i, e) for i, e in enumerate(stream)]
    keyed.sort(key=lambda e: (e[0], e[1], e[2]))
    shaken = run(Synchronizer(offset_ns=-CAM_LATENCY), [e[3] for e in keyed])
    assert _key(shaken) == _key(baseline)
