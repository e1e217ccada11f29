"""The photometric pose refinement (`inference.runtime.pose_refine`) on rendered frames of the
simulated knee, against their true motion: started 1° and 0.58 mm off, with the true depth."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from inference.errors import InferenceUsageError
from inference.runtime.pose_refine import PoseRefiner, RefinerConfig
from tests.inference.rendered import render_sequence

OFF = np.eye(4)
OFF[:3, :3] = cv2.Rodrigues(np.array([0.012, -0.01, 0.008]))[0]  # 1.0°
OFF[:3, 3] = [0.4, -0.3, 0.3]  # 0.58 mm


def errors(T: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(rotation deg, translation mm) between two motions."""
    E = np.linalg.inv(T_true) @ T
    return float(np.degrees(np.linalg.norm(cv2.Rodrigues(E[:3, :3])[0]))), float(
        np.linalg.norm(E[:3, 3])
    )


@pytest.fixture(scope="module", params=["printed", "cadaver"])
def pair(request, tmp_path_factory):
    """Two frames 0.12 s (3 frames at 25 Hz) apart along a sweep, with their true motion."""
    look = request.param
    return render_sequence(tmp_path_factory.mktemp(look), (0.0, 0.12), look=look)


def test_a_motion_off_by_a_degree_is_brought_back_to_the_truth(pair):
    a, b = pair.frames
    T_true = pair.T_t_t1[0]
    start = T_true @ OFF
    refinement = PoseRefiner(pair.K, pair.baseline_mm).refine(a.left, b.left, a.depth_mm, start)
    rotation, translation = errors(refinement.T_a_b, T_true)
    # measured: 0.11° / 0.03 mm on the printed look, 0.31° / 0.13 mm on the cadaver look (the
    # prior on the offset from the start holds it back a little where the images say little)
    assert refinement.accepted and refinement.cost_after < refinement.cost_before
    assert rotation < 0.5 * errors(start, T_true)[0]
    assert translation < 0.35 * errors(start, T_true)[1]
    assert refinement.pixels > 5000


def test_without_depth_or_with_too_far_a_move_the_start_comes_back(pair):
    a, b = pair.frames
    start = pair.T_t_t1[0] @ OFF
    refiner = PoseRefiner(pair.K, pair.baseline_mm)
    blind = refiner.refine(a.left, b.left, np.zeros_like(a.depth_mm), start)
    assert not blind.accepted and blind.pixels == 0
    np.testing.assert_array_equal(blind.T_a_b, start)
    tight = PoseRefiner(pair.K, pair.baseline_mm, RefinerConfig(max_rotation_rad=1e-4))
    held = tight.refine(a.left, b.left, a.depth_mm, start)
    assert not held.accepted  # it would turn the motion by ~1°, beyond the bound
    np.testing.assert_array_equal(held.T_a_b, start)


def test_bad_input_is_refused():
    with pytest.raises(InferenceUsageError, match="levels must be divisors of 256"):
        RefinerConfig(levels=(3,))
    with pytest.raises(InferenceUsageError, match="huber must be > 0"):
        RefinerConfig(huber=0)
    with pytest.raises(InferenceUsageError, match="dark < bright"):
        RefinerConfig(dark=0.5, bright=0.4)
    with pytest.raises(InferenceUsageError, match="K must be 3×3"):
        PoseRefiner(np.eye(4), 1.5)
    refiner = PoseRefiner(np.diag([122.0, 122.0, 1.0]), 1.5)
    image = np.zeros((256, 256, 3), np.uint8)
    with pytest.raises(InferenceUsageError, match="RGB uint8"):
        refiner.refine(image.astype(np.float32), image, np.ones((256, 256)), np.eye(4))
