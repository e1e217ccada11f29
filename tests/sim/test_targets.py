"""Calibration targets: rendered boards must show their corners where the camera model puts them."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hw.sim.camera import StereoRig, arthroscope_rig
from hw.sim.motion import TiltMotion, look_at
from hw.sim.targets import CharucoTarget, CheckerboardTarget

SB_FLAGS = cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY


@pytest.fixture(scope="module")
def rig() -> StereoRig:
    return arthroscope_rig()


def _sweep(target, n: int, distance_mm: float) -> list[np.ndarray]:
    """`T_cam_board` along a calibration tilt sweep in front of ``target``."""
    motion = TiltMotion(np.eye(4), aim_mm=tuple(target.centre_mm[:2]), distance_mm=distance_mm)
    return [np.linalg.inv(T) for T in motion.poses_at(np.linspace(0.0, 30.0, n))]


def _match(detected: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Distance from each detected corner to its nearest true corner; the match must be 1:1."""
    distance = np.linalg.norm(detected[:, None] - truth[None], axis=2)
    nearest = distance.argmin(axis=1)
    assert len(set(nearest)) == len(detected), "two detections matched the same corner"
    return distance.min(axis=1)


def test_checkerboard_corners_detected_where_projected(rig: StereoRig) -> None:
    board = CheckerboardTarget(inner_cols=9, inner_rows=6, square_mm=1.5)
    errors = []
    rng = np.random.default_rng(0)
    for T_cam_board in _sweep(board, 10, 17.0):
        view = board.render(rig.left, T_cam_board, rng)
        assert view.visible.all()
        grey = cv2.cvtColor(view.bgr, cv2.COLOR_BGR2GRAY)
        found, corners = cv2.findChessboardCornersSB(grey, board.pattern_size, flags=SB_FLAGS)
        assert found
        errors.append(_match(corners.reshape(-1, 2), view.corners_px))
    errors = np.concatenate(errors)
    rms = np.sqrt(np.mean(errors**2))
    assert rms < 0.3, f"checkerboard RMS {rms:.3f} px"
    assert errors.max() < 1.0


def test_charuco_corners_detected_where_projected(rig: StereoRig) -> None:
    board = CharucoTarget(squares_x=8, squares_y=6, square_mm=2.0, marker_mm=1.5)
    detector = cv2.aruco.CharucoDetector(board.board)
    errors = []
    for T_cam_board in _sweep(board, 6, 16.0):
        view = board.render(rig.left, T_cam_board)
        corners, ids, _, _ = detector.detectBoard(view.bgr)
        assert ids is not None and len(ids) >= 20
        errors.append(np.linalg.norm(corners.reshape(-1, 2) - view.corners_px[ids.ravel()], axis=1))
    errors = np.concatenate(errors)
    rms = np.sqrt(np.mean(errors**2))
    assert rms < 0.35, f"ChArUco RMS {rms:.3f} px"


def test_stereo_corners_share_rectified_rows(rig: StereoRig) -> None:
    board = CheckerboardTarget()
    T = rig.T_right_left
    R1, R2, P1, P2, *_ = cv2.stereoRectify(
        rig.left.K, rig.left.dist_coeffs, rig.right.K, rig.right.dist_coeffs, (384, 384),
        T[:3, :3], T[:3, 3:].copy(), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0,
    )  # fmt: skip
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    offsets = []
    for T_left_board in _sweep(board, 5, 15.0):
        rows = []
        views = board.render_stereo(rig, T_left_board)
        for view, eye, R, P in zip(views, (rig.left, rig.right), (R1, R2), (P1, P2), strict=True):
            grey = cv2.cvtColor(view.bgr, cv2.COLOR_BGR2GRAY)
            found, corners = cv2.findChessboardCornersSB(grey, board.pattern_size, flags=SB_FLAGS)
            assert found
            corners = corners.reshape(-1, 2)
            # put the detections in the board's corner order, via the nearest true corner
            order = np.linalg.norm(corners[:, None] - view.corners_px[None], axis=2).argmin(0)
            rectified = cv2.undistortPoints(
                corners[order].reshape(-1, 1, 2), eye.K, eye.dist_coeffs, R=R, P=P,
                criteria=criteria,
            )  # fmt: skip
            rows.append(rectified.reshape(-1, 2)[:, 1])
        offsets.append(rows[0] - rows[1])
    offsets = np.concatenate(offsets)
    rms = np.sqrt(np.mean(offsets**2))
    assert rms < 0.1, f"rectified row offset RMS {rms:.3f} px"


def test_corners_outside_the_image_are_not_visible(rig: StereoRig) -> None:
    board = CheckerboardTarget()
    T_cam_board = np.linalg.inv(look_at([-2.0, -2.0, -6.0], [-2.0, -2.0, 0.0], up=[0, -1, 0]))
    view = board.render(rig.left, T_cam_board)
    assert 0 < view.visible.sum() < len(view.ids)
    px = view.corners_px[view.visible]
    assert np.all((px >= 0) & (px < 384))
    behind = board.render(
        rig.left, np.linalg.inv(look_at([0, 0, -12.0], [0, 0, -30.0], up=[0, -1, 0]))
    )
    assert not behind.visible.any()
    assert (behind.bgr < 60).all()  # the board is behind the camera: background only


def test_tilt_motion_spreads_over_forty_degrees() -> None:
    motion = TiltMotion(np.eye(4), distance_mm=20.0, tilt_amplitude_rad=(0.4, 0.4))
    poses = motion.poses_at(np.linspace(0.0, 60.0, 600))
    axes = poses[:, :3, 2]  # camera viewing directions in the board frame
    spread = np.degrees(np.arccos(np.clip(axes @ axes.T, -1.0, 1.0))).max()
    assert spread >= 40.0
    np.testing.assert_allclose(motion.pose_at(1.25), motion.poses_at(np.array([1.25]))[0])
    # the camera keeps looking at the board from its front (board z is away from the camera)
    assert np.all(poses[:, 2, 3] < 0) and np.all(axes[:, 2] > 0.8)
    angles = Rotation.from_matrix(poses[:, :3, :3]).magnitude()
    assert angles.max() < 1.0


def test_look_at_puts_the_target_ahead_and_up_at_the_top(rig: StereoRig) -> None:
    T_world_cam = look_at([5.0, -3.0, 2.0], [0.0, 10.0, 4.0], up=[0.0, 0.0, 1.0])
    T_cam_world = np.linalg.inv(T_world_cam)
    target_cam = T_cam_world[:3, :3] @ [0.0, 10.0, 4.0] + T_cam_world[:3, 3]
    np.testing.assert_allclose(target_cam[:2], 0.0, atol=1e-12)
    above = T_cam_world[:3, :3] @ [0.0, 10.0, 6.0] + T_cam_world[:3, 3]
    assert rig.left.project(above[None])[0, 1] < rig.left.cy
    with pytest.raises(ValueError, match="parallel"):
        look_at([0, 0, 0], [0, 0, 5], up=[0, 0, 1])


def test_targets_reject_bad_geometry() -> None:
    with pytest.raises(ValueError):
        CheckerboardTarget(inner_cols=1)
    with pytest.raises(ValueError):
        CharucoTarget(square_mm=2.0, marker_mm=2.5)
