"""Camera↔tracker offset estimation against known offsets."""

from __future__ import annotations

import numpy as np
import pytest

from sync.synthetic import fast_sweep
from sync.temporal import (
    TemporalError,
    angular_speed,
    estimate_offset,
    image_motion_speed,
    linear_speed,
)

MOTION = fast_sweep(100.0)


def _signals(offset_ms: float, *, noise: bool, seconds: float = 30.0, seed: int = 0):
    rng = np.random.default_rng(seed)
    t_trk = np.arange(0, int(seconds * 1e9), 25_000_000, dtype=np.int64)
    T = MOTION.poses_at(t_trk / 1e9)
    t_true = np.arange(0, int(seconds * 1e9), 40_000_000, dtype=np.int64) + 3_000_000
    Tc = MOTION.poses_at(t_true / 1e9)
    smooth = 0.0
    if noise:  # Aurora-like tracker noise, a camera-side pose noise
        T[:, :3, 3] += rng.normal(0, 0.5 / np.sqrt(3), (len(T), 3))
        Tc[:, :3, 3] += rng.normal(0, 0.2, (len(Tc), 3))
        smooth = 80e6
    # frames are stamped `offset` early: the pose of the frame stamped t is at t + offset
    tc, sc = linear_speed(t_true - int(offset_ms * 1e6), Tc, smooth_ns=smooth)
    tt, st = linear_speed(t_trk, T, smooth_ns=smooth)
    return tc, sc, tt, st


@pytest.mark.parametrize("offset_ms", [0.0, 13.3, 37.7, 80.0, -25.0])
def test_exact_signals_give_the_offset(offset_ms: float) -> None:
    est = estimate_offset(*_signals(offset_ms, noise=False))
    assert est.offset_ns / 1e6 == pytest.approx(offset_ms, abs=0.05)
    assert est.uncertainty_ns < 0.1e6 and est.correlation > 0.999


@pytest.mark.parametrize("offset_ms", [0.0, 37.7, 80.0])
def test_noisy_signals_within_a_millisecond(offset_ms: float) -> None:
    est = estimate_offset(*_signals(offset_ms, noise=True))
    assert abs(est.offset_ns / 1e6 - offset_ms) < 1.0
    assert 0 < est.uncertainty_ns < 1e6
    assert len(est.scores) == len(est.lags_ns) and np.nanargmax(est.scores) >= 0


def test_angular_speed_is_invariant_to_a_fixed_rotation() -> None:
    from scipy.spatial.transform import Rotation

    t = np.arange(0, 2_000_000_000, 25_000_000, dtype=np.int64)
    T = MOTION.poses_at(t / 1e9)
    X = np.eye(4)
    X[:3, :3] = Rotation.from_rotvec([0.3, -1.0, 0.5]).as_matrix()
    X[:3, 3] = [3.0, 4.0, 5.0]
    _, a = angular_speed(t, T)
    _, b = angular_speed(t, T @ X)
    np.testing.assert_allclose(a, b, atol=1e-9)


def test_image_motion_speed_follows_a_shift() -> None:
    rng = np.random.default_rng(1)
    from scipy.ndimage import gaussian_filter

    base = gaussian_filter(rng.random((128, 128)), 2.0).astype(np.float32)
    frames = [np.roll(base, (0, 2 * k), axis=(0, 1)) for k in range(5)]
    t = np.arange(5, dtype=np.int64) * 40_000_000
    _, speed = image_motion_speed(t, frames)
    np.testing.assert_allclose(speed, 2 / 0.04, rtol=0.1)


def test_refuses_what_cannot_give_an_offset() -> None:
    t = np.arange(100, dtype=np.int64) * 40_000_000
    with pytest.raises(TemporalError, match="constant"):
        estimate_offset(t, np.ones(100), t, np.arange(100.0))
    with pytest.raises(TemporalError, match="few"):
        estimate_offset(t[:10], np.arange(10.0), t, np.arange(100.0))
