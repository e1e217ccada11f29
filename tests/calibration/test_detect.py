"""Detection: corners, rejections with a reason, duplicates and coverage; board configs."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from capture.calibration.detect import (
    SB_FLAGS,
    Detection,
    Detector,
    Rejection,
    ViewFilter,
    classic_corners,
    coverage,
    grid_residuals_px,
    in_board_order,
)
from capture.calibration.inputs import detect_pairs
from capture.calibration.targets import BoardConfig, board_image, load_board
from capture.errors import CalibrationError
from hw.sim.camera import arthroscope_rig
from hw.sim.motion import look_at, make_pose
from tests.calibration.conftest import CHARUCO


def test_blurred_view_is_rejected_with_its_edge_width(session, board):
    image = session.pairs[0].left
    detector = Detector(board)
    sharp = detector.detect(image)
    assert isinstance(sharp, Detection) and sharp.edge_px < 3.0
    blurred = detector.detect(cv2.GaussianBlur(image, (0, 0), 2.5))
    assert isinstance(blurred, Rejection) and blurred.reason.startswith("blurred: edges")


def test_partial_charuco_view_is_rejected(session):
    board = load_board(CHARUCO)
    target = board.sim_target()
    # the camera sees only the board's top-left corner
    T_cam_board = np.linalg.inv(look_at([0.0, 0.0, -9.0], [0.0, 0.0, 0.0], up=[0, -1, 0]))
    view = target.render(session.rig.left, T_cam_board)
    result = Detector(board).detect(view.bgr)
    assert isinstance(result, Rejection) and "partial board" in result.reason


def test_checkerboard_out_of_view_is_not_found(session, board):
    T_cam_board = np.linalg.inv(look_at([-2.0, -2.0, -6.0], [-2.0, -2.0, 0.0], up=[0, -1, 0]))
    view = board.sim_target().render(session.rig.left, T_cam_board)
    result = Detector(board).detect(view.bgr)
    assert isinstance(result, Rejection) and "no complete checkerboard" in result.reason


def _board_view(board, distance_mm, tilt_x_deg, tilt_y_deg, roll_deg):
    """The checkerboard through the simulated left eye (lens distortion, vignetting, blur and
    noise), its corner grid's centre `distance_mm` ahead on the optical axis, turned by
    `tilt_x_deg` and `tilt_y_deg` about the board's x and y axes and rolled by `roll_deg`."""
    turn = Rotation.from_euler("zyx", [roll_deg, tilt_y_deg, tilt_x_deg], degrees=True)
    centre = board.object_points().mean(axis=0)
    T_cam_board = make_pose(turn, [0.0, 0.0, distance_mm] - turn.as_matrix() @ centre)
    view = board.sim_target().render(arthroscope_rig().left, T_cam_board)
    assert view.visible.all()
    return view


def _max_error_px(detection, view):
    return float(
        np.linalg.norm(detection.corners_px - view.corners_px[detection.ids], axis=1).max()
    )


def test_board_that_sb_misses_is_found_by_the_classic_detector(board):
    # 40 mm away and turned 35° and 40°: squares of 4-7 px, which SB does not find
    view = _board_view(board, 40.0, 35.0, 40.0, 25.0)
    grey = cv2.cvtColor(view.bgr, cv2.COLOR_BGR2GRAY)
    assert not cv2.findChessboardCornersSB(grey, board.pattern_size, flags=SB_FLAGS)[0]
    result = Detector(board).detect(view.bgr)
    assert isinstance(result, Detection), result
    assert result.detector == "classic"
    assert np.array_equal(result.ids, np.arange(board.n_corners))
    assert _max_error_px(result, view) < 0.3


def test_board_that_sb_finds_says_sb_and_the_classic_detector_numbers_it_alike(board):
    view = _board_view(board, 22.0, -20.0, 15.0, 200.0)  # nearly upside down
    result = Detector(board).detect(view.bgr)
    assert isinstance(result, Detection) and result.detector == "sb"
    assert np.array_equal(result.ids, np.arange(board.n_corners))
    assert _max_error_px(result, view) < 0.3
    classic = classic_corners(cv2.cvtColor(view.bgr, cv2.COLOR_BGR2GRAY), board)
    assert isinstance(classic, np.ndarray)
    assert np.linalg.norm(classic - result.corners_px, axis=1).max() < 0.5  # id by id


def test_classic_corners_are_put_in_the_boards_order_however_they_come(board):
    view = _board_view(board, 22.0, -20.0, 15.0, 200.0)
    grey = cv2.cvtColor(view.bgr, cv2.COLOR_BGR2GRAY)
    truth = view.corners_px.reshape(board.inner_rows, board.inner_cols, 2)
    numberings = {
        "as is": truth,
        "half turn": truth[::-1, ::-1],
        "rows mirrored": truth[::-1],
        "columns mirrored": truth[:, ::-1],
    }
    for name, grid in numberings.items():
        assert np.array_equal(in_board_order(grey, grid), truth), name


def test_classic_corner_off_the_grid_is_refused(board):
    view = _board_view(board, 40.0, 35.0, 40.0, 25.0)
    grid = view.corners_px.reshape(board.inner_rows, board.inner_cols, 2).copy()
    assert grid_residuals_px(grid).max() < 0.05  # a true grid: a homography near each corner
    grid[2, 4] += (1.5, -0.8)
    residuals = grid_residuals_px(grid)
    assert residuals.argmax() == 2 * board.inner_cols + 4 and residuals.max() > 1.2
    grey = cv2.cvtColor(view.bgr, cv2.COLOR_BGR2GRAY)
    refused = classic_corners(grey, board, max_grid_px=0.01)
    assert isinstance(refused, Rejection) and refused.reason.startswith("inconsistent corners:")


def test_repeated_views_are_duplicates(session, board):
    pairs = [session.pairs[0], session.pairs[1], session.pairs[0]]
    views, _ = detect_pairs(pairs, Detector(board))
    assert views[0].usable and views[1].usable
    assert (
        not views[2].usable
        and views[2].reason == "left: duplicate of view _000; right: duplicate of view _000"
    )
    assert ViewFilter().duplicate_of(views[0].left) is None


def test_coverage_counts_every_corner(outcome):
    detections = [v.left for v in outcome.views if v.usable]
    counts = coverage(detections, (384, 384), (8, 8))
    assert counts.sum() == sum(len(d.ids) for d in detections)
    assert (counts > 0).mean() > 0.6  # the sweep reaches most of the image


def test_board_configs_load_from_toml_and_yaml(tmp_path):
    toml = load_board(CHARUCO)
    assert toml.kind == "charuco" and toml.n_corners == 35
    yaml = tmp_path / "board.yaml"
    yaml.write_text(
        "%YAML:1.0\nboard:\n  kind: charuco\n  squares_x: 8\n  squares_y: 6\n"
        "  square_mm: 2.0\n  marker_mm: 1.5\n  dictionary: DICT_4X4_50\n"
    )
    assert load_board(yaml) == toml
    assert len(toml.object_points()) == toml.n_corners


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            '[board]\nkind = "checkerboard"\ninner_cols = 9\ninner_rows = 6\nsquare_mm = 1.5\n'
            "colour = 1\n",
            r"unknown keys \['colour'\]",
        ),
        (
            '[board]\nkind = "checkerboard"\ninner_cols = 9\nsquare_mm = 1.5\n',
            r"missing keys \['inner_rows'\]",
        ),
        (
            '[board]\nkind = "checkerboard"\ninner_cols = 9\ninner_rows = 7\nsquare_mm = 1.5\n',
            "symmetric under a half turn",
        ),
        ('[board]\nkind = "dots"\n', "kind must be one of"),
        ("[board\n", "not valid TOML"),
        (
            '[board]\nkind = "charuco"\nsquares_x = 8\nsquares_y = 6\nsquare_mm = 2.0\n'
            "marker_mm = 2.5\n",
            "marker_mm must be in",
        ),
    ],
)
def test_bad_board_configs_name_the_file_and_field(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(CalibrationError, match=message) as info:
        load_board(path)
    assert str(path) in str(info.value)


def test_missing_board_config_is_named(tmp_path):
    with pytest.raises(CalibrationError, match="cannot read the board config"):
        load_board(tmp_path / "none.toml")


def test_printed_board_is_true_scale():
    board = BoardConfig(kind="checkerboard", square_mm=2.0, inner_cols=9, inner_rows=6)
    image = board_image(board, dpi=508.0, caption=False)  # 20 px per mm: 40 px squares
    assert image.shape == (9 * 40, 12 * 40)
    # the first black square starts one square in from the top-left corner
    assert image[40 + 5, 40 + 5] == 0 and image[5, 5] == 255 and image[45, 85] == 255
