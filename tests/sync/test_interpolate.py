"""Pose interpolation: accuracy on a smooth trajectory, exactness, refusals, properties."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from hw.sim.motion import make_pose
from sync.interpolate import (
    InterpolationError,
    Refusal,
    SampleState,
    interpolate_poses,
    pose_at,
    pose_error,
)
from sync.synthetic import fast_sweep

PERIOD = 25_000_000


def _samples(seconds: float = 10.0, speed: float = 100.0):
    motion = fast_sweep(speed)
    t_ns = np.arange(0, int(seconds * 1e9), PERIOD, dtype=np.int64)
    return motion, t_ns, motion.poses_at(t_ns / 1e9)


def test_speed_of_the_test_trajectory() -> None:
    _, _, T = _samples()
    v = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1) / (PERIOD / 1e9)
    assert 90 < v.max() < 130 and v.mean() > 50


def test_accuracy_at_100_mm_per_s() -> None:
    motion, t_ns, T = _samples()
    rng = np.random.default_rng(0)
    t_q = rng.integers(t_ns[0], t_ns[-1], 5000)
    est, why = interpolate_poses(t_q, t_ns, T)
    assert np.all(why == Refusal.OK)
    trans, angle = pose_error(est, motion.poses_at(t_q / 1e9))
    assert np.sqrt(np.mean(trans**2)) < 0.05
    assert np.degrees(np.sqrt(np.mean(angle**2))) < 0.05
    assert trans.max() < 0.05


def test_exact_at_sample_times() -> None:
    _, t_ns, T = _samples(2.0)
    est, why = interpolate_poses(t_ns, t_ns, T)
    assert np.all(why == Refusal.OK)
    assert np.array_equal(est, T)


def test_refusals_say_why() -> None:
    _, t_ns, T = _samples(1.0)
    state = np.zeros(len(t_ns), np.int8)
    state[10] = SampleState.INVALID
    state[20] = SampleState.OUT_OF_VOLUME
    keep = np.ones(len(t_ns), bool)
    keep[30:33] = False  # three samples lost: a 100 ms gap
    t_ns, T, state = t_ns[keep], T[keep], state[keep]
    queries = {
        Refusal.NO_SAMPLE_BEFORE: -1,
        Refusal.NO_SAMPLE_AFTER: int(t_ns[-1]) + 1,
        Refusal.SAMPLE_INVALID: int(t_ns[10]) - 5,  # bracket's upper end invalid
        Refusal.OUT_OF_VOLUME: int(t_ns[20]) + 5,
        Refusal.GAP_TOO_LONG: int(t_ns[29]) + 50_000_000,
        Refusal.OK: int(t_ns[28]) + 5,
    }
    for reason, t in queries.items():
        pose, why = pose_at(t, t_ns, T, state)
        assert why is reason, (reason, why)
        assert (pose is None) == (reason is not Refusal.OK)
    pose, why = pose_at(int(t_ns[10]), t_ns, T, state)  # exactly on an invalid sample
    assert why is Refusal.SAMPLE_INVALID and pose is None


def test_one_lost_sample_is_bridged_by_default() -> None:
    motion, t_ns, T = _samples(1.0)
    keep = np.arange(len(t_ns)) != 15
    pose, why = pose_at(int(t_ns[15]), t_ns[keep], T[keep])
    assert why is Refusal.OK
    trans, _ = pose_error(pose, motion.pose_at(t_ns[15] / 1e9))
    assert trans[0] < 0.2


def test_empty_and_bad_input() -> None:
    est, why = interpolate_poses(np.array([5]), np.zeros(0, np.int64), np.zeros((0, 4, 4)))
    assert why[0] == Refusal.NO_SAMPLE_BEFORE and np.isnan(est).all()
    with pytest.raises(InterpolationError, match="increasing"):
        interpolate_poses(np.array([5]), np.array([0, 0]), np.stack([np.eye(4)] * 2))
    with pytest.raises(InterpolationError):
        interpolate_poses(np.array([5]), np.array([0, 1]), np.eye(4)[None])


# -- properties ---------------------------------------------------------------------------------
rotvecs = st.lists(st.floats(-2.0, 2.0), min_size=3, max_size=3)
positions = st.lists(st.floats(-300.0, 300.0), min_size=3, max_size=3)


@settings(max_examples=80, deadline=None)
@given(r0=rotvecs, r1=rotvecs, p0=positions, p1=positions,
       alphas=st.lists(st.floats(0.0, 1.0), min_size=1, max_size=20))  # fmt: skip
def test_slerp_is_on_the_geodesic_and_monotone(r0, r1, p0, p1, alphas) -> None:
    R0, R1 = Rotation.from_rotvec(r0), Rotation.from_rotvec(r1)
    T = np.stack([make_pose(R0, np.array(p0)), make_pose(R1, np.array(p1))])
    t_ns = np.array([0, PERIOD])
    alphas = np.sort(np.asarray(alphas))
    t_q = np.round(alphas * PERIOD).astype(np.int64)
    est, why = interpolate_poses(t_q, t_ns, T)
    assert np.all(why == Refusal.OK)
    a = (t_q / PERIOD)[:, None]
    np.testing.assert_allclose(est[:, :3, 3], (1 - a) * np.array(p0) + a * np.array(p1),
                               atol=1e-9)  # fmt: skip
    # rotation: angle from R0 grows linearly with α along the geodesic
    total = (R0.inv() * R1).magnitude()
    from_start = (R0.inv() * Rotation.from_matrix(est[:, :3, :3])).magnitude()
    np.testing.assert_allclose(from_start, a[:, 0] * total, atol=1e-7)
    assert np.all(np.diff(from_start) >= -1e-9)


@settings(max_examples=40, deadline=None)
@given(n=st.integers(2, 60), seed=st.integers(0, 1000), split=st.integers(0, 100))
def test_query_order_and_chunking_do_not_matter(n, seed, split) -> None:
    rng = np.random.default_rng(seed)
    t_ns = np.cumsum(rng.integers(1, 2 * PERIOD, n)).astype(np.int64)
    T = make_pose(Rotation.random(n, random_state=seed), rng.normal(0, 50, (n, 3)))
    state = rng.choice([0, 0, 0, 1, 2], n).astype(np.int8)
    t_q = rng.integers(t_ns[0] - PERIOD, t_ns[-1] + PERIOD, 50)
    est, why = interpolate_poses(t_q, t_ns, T, state)
    order = rng.permutation(50)
    est2, why2 = interpolate_poses(t_q[order], t_ns, T, state)
    np.testing.assert_array_equal(why2, why[order])
    np.testing.assert_array_equal(est2, est[order])
    k = split % 50
    est3 = np.concatenate([interpolate_poses(t_q[:k], t_ns, T, state)[0],
                           interpolate_poses(t_q[k:], t_ns, T, state)[0]])  # fmt: skip
    np.testing.assert_array_equal(est3, est)
    exact, why_exact = interpolate_poses(t_ns, t_ns, T, state)
    ok = why_exact == Refusal.OK
    assert np.array_equal(exact[ok], T[ok])
    np.testing.assert_array_equal(why_exact[~ok] == Refusal.OK, False)
