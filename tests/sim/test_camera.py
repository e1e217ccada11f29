"""The simulated rig's camera model: distortion round trips, the default rig, rectification."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hw.sim.camera import PinholeCamera, StereoRig, arthroscope_rig


@pytest.fixture(scope="module")
def rig() -> StereoRig:
    return arthroscope_rig()


def test_default_rig_matches_the_hardware_spec(rig: StereoRig) -> None:
    for eye in (rig.left, rig.right):
        assert (eye.width, eye.height) == (384, 384)
        assert np.degrees(eye.horizontal_fov_rad) == pytest.approx(87.5, abs=0.3)
        assert abs(eye.cx - 191.5) < 3 and abs(eye.cy - 191.5) < 3
        assert -0.2 < eye.dist[0] < -0.05  # barrel
    assert rig.left.dist != rig.right.dist
    assert rig.baseline_mm == pytest.approx(1.52, abs=1e-3)
    assert rig.T_left_right[0, 3] == pytest.approx(1.52, abs=1e-2)  # right eye along +x
    angle = np.degrees(Rotation.from_matrix(rig.T_left_right[:3, :3]).magnitude())
    assert 0.1 < angle < 0.5
    np.testing.assert_allclose(rig.T_right_left @ rig.T_left_right, np.eye(4), atol=1e-12)


def test_rays_are_unit_and_project_back_onto_their_pixels(rig: StereoRig) -> None:
    for eye in (rig.left, rig.right):
        rays = eye.ray_directions()
        assert rays.shape == (384, 384, 3)
        np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0, atol=1e-12)
        pixels = eye.project(rays.reshape(-1, 3)).reshape(384, 384, 2)
        v, u = np.mgrid[0:384, 0:384]
        error = np.hypot(pixels[..., 0] - u, pixels[..., 1] - v)
        assert error.max() < 1e-6, f"worst round trip {error.max():.2e} px"


def test_distortion_is_applied_to_the_rays(rig: StereoRig) -> None:
    eye = rig.left
    pinhole = PinholeCamera(eye.width, eye.height, eye.fx, eye.fy, eye.cx, eye.cy)
    corner_distorted = eye.ray_directions()[0, 0]
    corner_pinhole = pinhole.ray_directions()[0, 0]
    # barrel distortion: the corner pixel sees further off-axis than a pinhole would
    assert corner_distorted[2] < corner_pinhole[2] - 0.02
    np.testing.assert_allclose(
        eye.ray_directions()[192, 192], pinhole.ray_directions()[192, 192], atol=0.01
    )


def test_oversampled_rays_average_to_the_pixel_ray(rig: StereoRig) -> None:
    fine = rig.left.ray_directions(oversample=3)
    assert fine.shape == (3 * 384, 3 * 384, 3)
    centre = fine[1::3, 1::3]
    np.testing.assert_allclose(centre, rig.left.ray_directions(), atol=1e-12)


def test_points_on_a_rectified_row_in_both_eyes(rig: StereoRig) -> None:
    rng = np.random.default_rng(3)
    rays = rig.left.ray_directions()[rng.integers(20, 364, 500), rng.integers(20, 364, 500)]
    points_left = rays * rng.uniform(5, 30, (500, 1)) / rays[:, 2:]
    T = rig.T_right_left
    points_right = points_left @ T[:3, :3].T + T[:3, 3]
    left_px = rig.left.project(points_left)
    right_px = rig.right.project(points_right)
    seen = np.all((right_px > 0) & (right_px < 383), axis=1)
    assert seen.sum() > 400
    left_px, right_px = left_px[seen], right_px[seen]
    R1, R2, P1, P2, *_ = cv2.stereoRectify(
        rig.left.K, rig.left.dist_coeffs, rig.right.K, rig.right.dist_coeffs, (384, 384),
        T[:3, :3], T[:3, 3:].copy(), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0,
    )  # fmt: skip
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    left_rect = cv2.undistortPoints(
        left_px.reshape(-1, 1, 2), rig.left.K, rig.left.dist_coeffs, R=R1, P=P1, criteria=criteria
    ).reshape(-1, 2)
    right_rect = cv2.undistortPoints(
        right_px.reshape(-1, 1, 2), rig.right.K, rig.right.dist_coeffs, R=R2, P=P2,
        criteria=criteria,
    ).reshape(-1, 2)  # fmt: skip
    assert np.abs(left_rect[:, 1] - right_rect[:, 1]).max() < 1e-3
    assert np.all(left_rect[:, 0] - right_rect[:, 0] > 0)  # positive disparity


@pytest.mark.parametrize(
    "kwargs",
    [
        {"width": 0},
        {"fx": -1.0},
        {"dist": (0.1, 0.0, 0.0)},
    ],
)
def test_camera_rejects_bad_parameters(kwargs: dict) -> None:
    base = {"width": 10, "height": 10, "fx": 5.0, "fy": 5.0, "cx": 5.0, "cy": 5.0}
    with pytest.raises(ValueError):
        PinholeCamera(**(base | kwargs))


def test_project_rejects_points_behind_the_camera(rig: StereoRig) -> None:
    with pytest.raises(ValueError, match="z > 0"):
        rig.left.project(np.array([[0.0, 0.0, -1.0]]))


def test_rig_rejects_a_non_rigid_transform(rig: StereoRig) -> None:
    with pytest.raises(ValueError, match="orthonormal"):
        StereoRig(rig.left, rig.right, np.diag([2.0, 1.0, 1.0, 1.0]))
