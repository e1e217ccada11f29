"""Stereo calibration and rectification against the simulated rig's truth."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from capture.calibration.commands import stereo_from_pairs
from capture.calibration.detect import Detection, Detector
from capture.calibration.inputs import StereoView, detect_pairs
from capture.calibration.rectify import Rectifier, rectify, vertical_misalignment
from capture.calibration.sim import simulate
from capture.calibration.stereo import calibrate_stereo
from capture.calibration.targets import load_board
from capture.errors import CalibrationError
from tests.calibration.conftest import CHARUCO


def _intrinsic_errors(rig, calibration) -> np.ndarray:
    errors = []
    for eye, K in ((rig.left, calibration.K1), (rig.right, calibration.K2)):
        got = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
        errors.append(got / [eye.fx, eye.fy, eye.cx, eye.cy] - 1)
    return np.abs(np.array(errors))


def test_detected_corners_are_numbered_like_the_board(session, board):
    detector = Detector(board)
    target = board.sim_target()
    for pair, T_world_cam in list(zip(session.pairs, session.T_world_cam, strict=True))[:3]:
        detection = detector.detect(pair.left)
        assert isinstance(detection, Detection)
        T_cam_board = np.linalg.inv(T_world_cam) @ session.T_world_board
        truth = target.render(session.rig.left, T_cam_board).corners_px
        error = np.linalg.norm(detection.corners_px - truth[detection.ids], axis=1)
        assert error.max() < 0.5


def test_stereo_meets_the_quality_bar(outcome, session):
    calibration = outcome.calibration
    assert len(calibration.views) == 30 and not calibration.dropped
    assert calibration.rms_px <= 0.3
    assert _intrinsic_errors(session.rig, calibration).max() <= 0.005
    assert abs(calibration.baseline_mm / session.rig.baseline_mm - 1) <= 0.01
    np.testing.assert_allclose(calibration.T, session.rig.T_right_left[:3, 3], atol=0.05)
    assert outcome.vertical_on == "held-out views" and len(outcome.vertical_px) > 300
    assert np.sqrt(np.mean(outcome.vertical_px**2)) <= 0.2
    assert np.abs(outcome.vertical_px).max() <= 1.0
    assert outcome.epipolar_px < 0.2


def test_rectification_is_256_with_a_shared_K_and_the_baseline(outcome, session):
    rect = outcome.rectification
    assert rect.size == (256, 256)
    np.testing.assert_allclose(rect.P2[:3, :3], rect.P1[:3, :3])
    assert abs(rect.baseline_mm / session.rig.baseline_mm - 1) < 0.01
    # scaling 384 -> 256 shrinks the focal length by about 2/3 (alpha 0 zooms in a little)
    assert 0.6 < rect.K[0, 0] / session.rig.left.fx < 0.8


def test_rectifier_applies_to_frames_tuples_and_pairs(outcome, session):
    rectifier = outcome.rectifier
    pair = session.heldout[0]
    left, right = rectifier.apply(pair.left, pair.right)
    assert left.shape == right.shape == (256, 256, 3) and left.dtype == np.uint8
    frame = type("Frame", (), {"left": pair.left, "right": pair.right})()
    for other in (rectifier.apply(frame), rectifier.apply((pair.left, pair.right))):
        np.testing.assert_array_equal(other[0], left)
    with pytest.raises(ValueError, match="256×256"):
        rectifier.apply(left, right)


def test_rational_model_keeps_eight_coefficients(session, board, outcome):
    views = outcome.views[:15]
    calibration = calibrate_stereo(views, board, (384, 384), "rational")
    assert calibration.D1.size >= 8 and calibration.D2.size >= 8
    assert calibration.rms_px <= 0.3
    assert abs(calibration.baseline_mm / session.rig.baseline_mm - 1) <= 0.01


def test_fisheye_model_calibrates_and_rectifies(session, board, outcome):
    calibration = calibrate_stereo(outcome.views, board, (384, 384), "fisheye")
    assert calibration.D1.size == 4 and calibration.rms_px < 0.5
    assert abs(calibration.baseline_mm / session.rig.baseline_mm - 1) <= 0.02
    rectifier = Rectifier(calibration, rectify(calibration))
    offsets = vertical_misalignment(rectifier, outcome.views)
    assert np.sqrt(np.mean(offsets**2)) < 0.5
    assert rectifier.apply(session.pairs[0].left, session.pairs[0].right)[0].shape == (256, 256, 3)


def test_an_outlier_view_is_dropped_with_its_error(outcome, board):
    views = list(outcome.views[:12])
    bad = views[3]
    assert isinstance(bad.right, Detection)
    shifted = dataclasses.replace(bad.right, corners_px=bad.right.corners_px + np.array([0.0, 2.5]))
    views[3] = StereoView(bad.name, bad.left, shifted)
    calibration = calibrate_stereo(views, board, (384, 384))
    assert bad.name not in calibration.views
    assert "outlier" in calibration.dropped[bad.name]
    assert calibration.rms_px <= 0.3


def test_charuco_board_calibrates():
    board = load_board(CHARUCO)
    session = simulate(board, n_views=12, n_heldout=2, seed=3)
    outcome = stereo_from_pairs(session.pairs, board, heldout=session.heldout)
    assert outcome.calibration.rms_px <= 0.3
    assert _intrinsic_errors(session.rig, outcome.calibration).max() <= 0.01
    assert abs(outcome.calibration.baseline_mm / session.rig.baseline_mm - 1) <= 0.02


def test_the_simulator_renders_as_many_views_as_asked(board):
    for n_views, n_heldout in ((2, 0), (1, 1)):  # none held out is none, not every one in view
        session = simulate(board, n_views=n_views, n_heldout=n_heldout)
        assert (len(session.pairs), len(session.heldout)) == (n_views, n_heldout)
        assert len(session.T_world_cam) == len(session.T_world_sensor) == n_views


def test_too_few_views_name_the_minimum(outcome, board):
    with pytest.raises(CalibrationError, match=r"only 4 usable stereo views.*at least 6"):
        calibrate_stereo(outcome.views[:4], board, (384, 384))


def test_unknown_model_is_refused(outcome, board):
    with pytest.raises(CalibrationError, match="unknown camera model 'kannala'"):
        calibrate_stereo(outcome.views, board, (384, 384), "kannala")


def test_no_board_anywhere_is_a_clear_error(session, board):
    blank = [dataclasses.replace(p, left=p.left * 0, right=p.right * 0) for p in session.pairs[:3]]
    with pytest.raises(CalibrationError, match="no board found in any of the 3 pairs"):
        stereo_from_pairs(blank, board)
    views, size = detect_pairs(blank, Detector(board))
    assert size == (384, 384) and all("no complete checkerboard" in v.reason for v in views)
