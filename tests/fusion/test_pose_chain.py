"""The stride chain: key frames `stride` apart composed with the relative motion, the frames
between resolved at the next key (on SE(3), or the nearer key), in order, with a bounded lag;
fewer chained steps, less accumulated error."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from inference.evaluate.trajectory import chunked_ate
from inference.fusion.errors import FusionUsageError
from inference.fusion.pose_chain import StrideChain


def trajectory(n: int) -> np.ndarray:
    """A smooth camera path (n, 4, 4): 0.4 mm and 0.5° a frame, turning."""
    T = np.tile(np.eye(4), (n, 1, 1))
    k = np.arange(n)
    T[:, :3, 3] = np.stack([0.4 * k, 3 * np.sin(k / 15), 0.1 * k], axis=1)
    T[:, :3, :3] = Rotation.from_euler(
        "zy", np.stack([0.5 * k, 0.2 * k], 1), degrees=True
    ).as_matrix()
    return T


def exact(T: np.ndarray, noise_mm: float = 0.0, seed: int = 0):
    """A `RelativePose` reading frame indices from the 'images' (each image is its index), and
    the number of calls; with `noise_mm`, each call's translation is off by that much."""
    rng = np.random.default_rng(seed)
    calls = []

    def relative(a: np.ndarray, b: np.ndarray, depth_a: np.ndarray | None) -> np.ndarray:
        calls.append((int(a[0]), int(b[0])))
        X = np.linalg.inv(T[int(a[0])]) @ T[int(b[0])]
        X[:3, 3] += rng.normal(0, noise_mm, 3)
        return X

    return relative, calls


def run(chain: StrideChain, indices, anchor=None) -> dict[int, np.ndarray]:
    out: dict[int, np.ndarray] = {}
    order = []
    for i in indices:
        for index, T in chain.push(i, np.array([i]), anchor if not out and not order else None):
            order.append(index)
            out[index] = T
        assert max(order, default=i) >= i - chain.lag_frames  # a pose comes within the lag
    for index, T in chain.flush():
        order.append(index)
        out[index] = T
    assert order == sorted(order) == sorted(indices)
    return out


def test_keys_are_chained_at_the_stride_and_frames_between_interpolated():
    T = trajectory(31)
    relative, calls = exact(T)
    chain = StrideChain(3, relative)
    poses = run(chain, range(31), anchor=T[0])
    assert calls == [(k, k + 3) for k in range(0, 28, 3)] and chain.keys == 11
    for k in range(0, 31, 3):  # keys: exact
        np.testing.assert_allclose(poses[k], T[k], atol=1e-9)
    for k in range(1, 30):  # between: the path is smooth, interpolation is close
        assert np.linalg.norm(poses[k][:3, 3] - T[k][:3, 3]) < 0.05
    np.testing.assert_allclose(poses[30], T[30], atol=1e-9)


def test_nearest_key_frames_skipped_indices_and_the_tail():
    T = trajectory(20)
    relative, calls = exact(T)
    chain = StrideChain(4, relative, interpolate=False)
    indices = [0, 1, 2, 5, 6, 7, 9, 10, 13, 14]  # frames lost: a key is >= 4 after the last
    poses = run(chain, indices)  # no anchor: the identity
    assert calls == [(0, 5), (5, 9), (9, 13)]
    np.testing.assert_allclose(poses[0], np.eye(4))
    key = {i: np.linalg.inv(T[0]) @ T[i] for i in (5, 9, 13)}
    np.testing.assert_allclose(poses[2], np.eye(4))  # nearer to 0 than to 5
    np.testing.assert_allclose(poses[7], key[5], atol=1e-9)  # 7: as near to 5 as to 9 → 5
    np.testing.assert_allclose(poses[10], key[9], atol=1e-9)
    np.testing.assert_allclose(poses[6], key[5], atol=1e-9)
    np.testing.assert_allclose(poses[14], key[13], atol=1e-9)  # the tail: the last key
    assert chain.latest is not None and np.allclose(chain.latest, key[13])


def test_each_motion_gets_the_depth_pushed_with_its_key():
    T = trajectory(12)
    seen = []

    def relative(a: np.ndarray, b: np.ndarray, depth_a: np.ndarray | None) -> np.ndarray:
        seen.append((int(a[0]), None if depth_a is None else float(depth_a[0])))
        return np.linalg.inv(T[int(a[0])]) @ T[int(b[0])]

    chain = StrideChain(3, relative)
    for i in range(12):  # frame 6 comes without a depth
        chain.push(i, np.array([i]), depth_mm=None if i == 6 else np.array([10.0 + i]))
    assert seen == [(0, 10.0), (3, 13.0), (6, None)]


def test_fewer_chained_steps_accumulate_less_error():
    T = trajectory(200)
    ates = {}
    for stride in (1, 3):
        relative, _ = exact(T, noise_mm=0.05, seed=stride)
        poses = run(StrideChain(stride, relative), range(200), anchor=T[0])
        ates[stride] = chunked_ate(np.array([poses[i] for i in range(200)]), T)["mean_rmse_mm"]
    assert ates[3] < 0.8 * ates[1]


def test_bad_use_is_refused():
    relative, _ = exact(trajectory(5))
    with pytest.raises(FusionUsageError, match="stride must be an integer >= 1"):
        StrideChain(0, relative)
    chain = StrideChain(2, relative)
    chain.push(3, np.array([3]))
    with pytest.raises(FusionUsageError, match="in order: frame 3 after 3"):
        chain.push(3, np.array([3]))
    chain.reset()
    assert chain.latest is None and chain.push(1, np.array([1])) == [(1, pytest.approx(np.eye(4)))]
