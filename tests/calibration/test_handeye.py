"""Hand-eye against the simulated truth, and its warnings and errors."""

from __future__ import annotations

import numpy as np
import pytest

from capture.calibration.commands import handeye_views
from capture.calibration.handeye import HandEyeView, calibrate_hand_eye
from capture.calibration.sim import camera_path, noisy, rotation_error_deg
from capture.errors import CalibrationError
from hw.sim.rig import RigConfig


def test_the_calibration_simulator_mounts_the_sensor_as_the_simulated_rig(session):
    """One default sensor mount: the calibration views' truth is the simulated rig's, so that
    a hand-eye calibrated on them is the `T_sensor_cam` that `record --sim` uses."""
    assert np.array_equal(session.T_sensor_cam, RigConfig().T_sensor_cam)


def test_hand_eye_meets_the_quality_bar(session, board, outcome):
    views, skipped = handeye_views(session.pairs, list(session.T_world_sensor), board)
    assert len(views) == 30 and not skipped
    K, D = outcome.calibration.K1, outcome.calibration.D1
    for method in ("park", "tsai"):
        result = calibrate_hand_eye(views, K, D, method)
        assert rotation_error_deg(result.T_sensor_cam, session.T_sensor_cam) <= 0.3
        assert np.linalg.norm(result.T_sensor_cam[:3, 3] - session.T_sensor_cam[:3, 3]) <= 0.5
        assert result.rotation_spread_deg >= 40 and not result.warnings
        # residuals are the tracker's noise (0.3° / 0.5 mm RMS), corners fit to a fraction of a px
        assert 0.15 < np.sqrt(np.mean(result.rotation_residual_deg**2)) < 0.5
        assert 0.25 < np.sqrt(np.mean(result.translation_residual_mm**2)) < 0.8
        assert result.reprojection_rms_px < 0.3


def _projected_views(
    session, board, tilt_rad: float, n: int = 12, seconds: float = 60.0
) -> list[HandEyeView]:
    """Views with exactly projected corners (no rendering): enough to test the warnings."""
    motion = camera_path(board, session.T_world_board, tilt_rad)
    T_world_cam = motion.poses_at(np.linspace(0.0, seconds, n, endpoint=False))
    T_world_sensor = noisy(
        T_world_cam @ np.linalg.inv(session.T_sensor_cam), np.random.default_rng(1)
    )
    points = board.object_points()
    views = []
    for i, (T_wc, T_ws) in enumerate(zip(T_world_cam, T_world_sensor, strict=True)):
        T = np.linalg.inv(T_wc) @ session.T_world_board
        px = session.rig.left.project(points @ T[:3, :3].T + T[:3, 3])
        views.append(HandEyeView(f"{i}", T_ws, points, px))
    return views


def test_small_rotation_spread_warns(session, board):
    views = _projected_views(session, board, tilt_rad=0.4, seconds=1.5)
    rig = session.rig.left
    result = calibrate_hand_eye(views, rig.K, rig.dist_coeffs)
    assert result.rotation_spread_deg < 30
    assert any("rotation spread of the views is only" in w for w in result.warnings)


def test_rotation_about_one_axis_warns(session, board):
    views = _projected_views(session, board, tilt_rad=0.01)  # the scope only rolls
    rig = session.rig.left
    result = calibrate_hand_eye(views, rig.K, rig.dist_coeffs)
    assert any("nearly one axis" in w for w in result.warnings)


def test_hand_eye_input_errors(session, board):
    views = _projected_views(session, board, tilt_rad=0.4, n=6)
    rig = session.rig.left
    with pytest.raises(CalibrationError, match="at least 5 views"):
        calibrate_hand_eye(views[:3], rig.K, rig.dist_coeffs)
    with pytest.raises(CalibrationError, match="unknown hand-eye method 'magic'"):
        calibrate_hand_eye(views, rig.K, rig.dist_coeffs, method="magic")
    pairs = session.pairs[:2]
    kept, skipped = handeye_views(pairs, [None, session.T_world_sensor[1]], board)
    assert len(kept) == 1 and "no valid tracker pose" in skipped[pairs[0].name]
