"""Finding a board's corners in an image, and deciding which views are worth calibrating on.

`Detector.detect(image)` returns a `Detection` (corner ids into `BoardConfig.object_points()`,
their sub-pixel positions, and which detector found them) or a `Rejection` with the reason: the
board was not found, only part of it was seen, its corners are inconsistent, or it is blurred.
`ViewFilter` then drops views that repeat one already kept (a lab capture at 25 fps sees the
same pose many times). ChArUco boards go through `cv2.aruco.CharucoDetector(board).detectBoard`
(``detector="charuco"``).

Checkerboards go first through `cv2.findChessboardCornersSB` (``"sb"``: it finds the board in
more views than the classic detector, blurred, noisy or dim ones). When SB finds no board, the
classic `cv2.findChessboardCorners` runs (``"classic"``) and `cv2.cornerSubPix` refines its
corners in a window of half the closest corner spacing (at most 11 × 11 px): SB misses small,
oblique boards (squares of 4-8 px: a 1.5 mm board 40 mm from the arthroscope, turned 40°) that
the classic detector still finds. The classic corners are numbered by the board itself rather
than by OpenCV's habits: seen from its printed side, the grid's x then y axes turn clockwise
in the image (else its rows are flipped), and its black squares are those whose row and column
add up to an even number, as the square at the top left of the print (else the grid is turned
by a half turn, which a board with one even and one odd corner count shows; `BoardConfig`
refuses symmetric boards). A classic detection is kept only if every corner lies within
`DetectorConfig.max_grid_px` of where a homography fitted to its neighbours (up to two corners
away) puts it; on the views SB misses, that refuses the ones with corners 1.5-6 px off, which
the quad-based detector misplaced or cornerSubPix pulled towards a neighbour.

Blur is measured the same way for all, as the width of the board's edges around each corner:
contrast / steepest gradient, which is ≈ 2.5 σ for an edge blurred by a Gaussian of σ px.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from capture.calibration.targets import BoardConfig

SB_FLAGS = cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
CLASSIC_FLAGS = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 0.01)
DETECTORS = ("sb", "classic", "charuco")
NOT_FOUND = "no complete checkerboard (out of view, occluded or too small)"


@dataclass(frozen=True)
class Detection:
    """Corners found in one image: `ids` (N,) into the board's object points, `corners_px`
    (N, 2) float64 distorted pixel positions, `edge_px` the median edge width (blur),
    `detector` which detector found them: one of `DETECTORS`."""

    ids: np.ndarray
    corners_px: np.ndarray
    edge_px: float
    detector: str


@dataclass(frozen=True)
class Rejection:
    """Why an image gives no usable view."""

    reason: str


@dataclass(frozen=True)
class DetectorConfig:
    """`min_corners_fraction`: a ChArUco view needs this share of the board's corners (a
    checkerboard is always all or nothing); `max_edge_px`: views whose edges are wider than this
    are blurred; `duplicate_px`: a view whose corners all lie within this median distance of a
    kept view's is a duplicate; `max_grid_px`: a classic checkerboard detection is refused when
    a corner lies farther than this from where its neighbours put it."""

    min_corners_fraction: float = 0.5
    max_edge_px: float = 4.0
    duplicate_px: float = 2.0
    max_grid_px: float = 1.0


class Detector:
    def __init__(self, board: BoardConfig, config: DetectorConfig | None = None) -> None:
        self.board = board
        self.config = config or DetectorConfig()
        self._charuco = None
        if board.kind == "charuco":
            self._charuco = cv2.aruco.CharucoDetector(board.charuco_board())

    def detect(self, image: np.ndarray) -> Detection | Rejection:
        grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if self._charuco is None:
            found, corners = cv2.findChessboardCornersSB(
                grey, self.board.pattern_size, flags=SB_FLAGS
            )
            if found:
                # SB numbers the corners from the far end of the board's corner list
                corners, detector = corners.reshape(-1, 2)[::-1].astype(np.float64), "sb"
            else:
                classic = classic_corners(grey, self.board, self.config.max_grid_px)
                if isinstance(classic, Rejection):
                    return classic
                corners, detector = classic, "classic"
            ids = np.arange(len(corners))
        else:
            detector = "charuco"
            corners, ids, _, _ = self._charuco.detectBoard(grey)
            if ids is None or len(ids) == 0:
                return Rejection("no ChArUco corners found")
            ids = ids.ravel().astype(np.int64)
            corners = corners.reshape(-1, 2).astype(np.float64)
            needed = max(6, int(np.ceil(self.config.min_corners_fraction * self.board.n_corners)))
            if len(ids) < needed:
                return Rejection(f"partial board: {len(ids)}/{self.board.n_corners} corners")
            if _collinear(self.board.object_points()[ids]):
                return Rejection("partial board: the corners found lie on one line")
        edge = edge_width_px(grey, corners)
        if edge > self.config.max_edge_px:
            return Rejection(
                f"blurred: edges {edge:.1f} px wide (limit {self.config.max_edge_px:g} px)"
            )
        return Detection(ids, corners, edge, detector)


def classic_corners(
    grey: np.ndarray, board: BoardConfig, max_grid_px: float = 1.0
) -> np.ndarray | Rejection:
    """A checkerboard's corners by `cv2.findChessboardCorners` + `cv2.cornerSubPix`, (N, 2)
    float64 in the board's corner order; or why there are none (see the module docstring)."""
    found, corners = cv2.findChessboardCorners(grey, board.pattern_size, flags=CLASSIC_FLAGS)
    if not found:
        return Rejection(NOT_FOUND)
    grid = corners.reshape(board.inner_rows, board.inner_cols, 2)
    spacing = min(float(np.linalg.norm(np.diff(grid, axis=axis), axis=2).min()) for axis in (0, 1))
    half = int(np.clip(round(spacing / 2), 1, 5))
    corners = cv2.cornerSubPix(grey, corners, (half, half), (-1, -1), SUBPIX_CRITERIA)
    grid = in_board_order(grey, corners.reshape(grid.shape).astype(np.float64))
    off_px = grid_residuals_px(grid)
    worst = int(np.argmax(off_px))
    if off_px[worst] > max_grid_px:
        return Rejection(
            f"inconsistent corners: SB found no board, and the classic detector's corner {worst} "
            f"lies {off_px[worst]:.1f} px from where its neighbours put it (limit "
            f"{max_grid_px:g} px)"
        )
    return grid.reshape(-1, 2)


def in_board_order(grey: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """A checkerboard's corner grid (rows, cols, 2) as a detector numbered it, renumbered in
    the board's order: x (along a row) then y turning clockwise in the image, as a board seen
    from its printed side does, and black squares where a row and a column index add up to an
    even number (the square before corner 0, at the top left of the print, is black)."""
    along, down = grid[:, 1:] - grid[:, :-1], grid[1:] - grid[:-1]
    turn = along[:-1, :, 0] * down[:, :-1, 1] - along[:-1, :, 1] * down[:, :-1, 0]
    if turn.mean() < 0:  # mirrored: the rows run the wrong way
        grid = grid[::-1]
    centres = (grid[:-1, :-1] + grid[1:, 1:] + grid[:-1, 1:] + grid[1:, :-1]) / 4
    height, width = grey.shape
    u = np.clip(np.round(centres[..., 0]).astype(int), 0, width - 1)
    v = np.clip(np.round(centres[..., 1]).astype(int), 0, height - 1)
    level = grey[v, u].astype(np.float64)
    black = np.indices(level.shape).sum(axis=0) % 2 == 0
    if level[black].mean() > level[~black].mean():  # a half turn from the board's order
        grid = grid[::-1, ::-1]
    return grid


def grid_residuals_px(grid: np.ndarray, reach: int = 2) -> np.ndarray:
    """Per corner of a grid (rows, cols, 2), row-major: its distance (px) from the position a
    homography fitted to its neighbours within `reach` grid steps predicts. Locally a board's
    image is a homography (lens distortion barely bends it over a few squares), so a corner the
    detector misplaced stands out."""
    rows, cols = grid.shape[:2]
    jj, ii = np.mgrid[0:rows, 0:cols]
    residuals = np.empty(rows * cols)
    for k, (j, i) in enumerate(zip(jj.ravel(), ii.ravel(), strict=True)):
        near = (abs(jj - j) <= reach) & (abs(ii - i) <= reach)
        near[j, i] = False
        board_xy = np.stack([ii[near], jj[near]], axis=1).astype(np.float64)
        H, _ = cv2.findHomography(board_xy, grid[near], 0)
        if H is None:
            residuals[k] = np.inf
            continue
        predicted = H @ np.array([i, j, 1.0])
        residuals[k] = np.linalg.norm(predicted[:2] / predicted[2] - grid[j, i])
    return residuals


def _collinear(points: np.ndarray) -> bool:
    centred = points[:, :2] - points[:, :2].mean(axis=0)
    singular = np.linalg.svd(centred, compute_uv=False)
    return bool(singular[-1] < 1e-6 * max(singular[0], 1e-12))


def edge_width_px(grey: np.ndarray, corners_px: np.ndarray, radius: int = 4) -> float:
    """Median over corners of (local contrast) / (steepest local gradient), in px."""
    image = grey.astype(np.float32)
    gy, gx = np.gradient(image)
    magnitude = np.hypot(gx, gy)
    height, width = image.shape
    widths = []
    for u, v in np.round(corners_px).astype(int):
        x0, x1 = max(u - radius, 0), min(u + radius + 1, width)
        y0, y1 = max(v - radius, 0), min(v + radius + 1, height)
        patch = image[y0:y1, x0:x1]
        if patch.size < 9:
            continue
        contrast = float(np.percentile(patch, 95) - np.percentile(patch, 5))
        steepest = float(magnitude[y0:y1, x0:x1].max())
        if steepest > 0 and contrast > 10:
            widths.append(contrast / steepest)
    return float(np.median(widths)) if widths else float("inf")


class ViewFilter:
    """Keeps views that add information: a view whose corners (those with shared ids) lie within
    `duplicate_px` median distance of a kept view's is a duplicate of it."""

    def __init__(self, duplicate_px: float = 2.0) -> None:
        self.duplicate_px = duplicate_px
        self._kept: list[tuple[str, Detection]] = []

    def duplicate_of(self, detection: Detection) -> str | None:
        for name, kept in self._kept:
            shared, a, b = np.intersect1d(kept.ids, detection.ids, return_indices=True)
            if len(shared) < 0.8 * max(len(kept.ids), len(detection.ids)):
                continue
            distance = np.linalg.norm(kept.corners_px[a] - detection.corners_px[b], axis=1)
            if np.median(distance) < self.duplicate_px:
                return name
        return None

    def keep(self, name: str, detection: Detection) -> None:
        self._kept.append((name, detection))


def coverage(
    detections: list[Detection], image_size: tuple[int, int], cells: tuple[int, int] = (8, 8)
) -> np.ndarray:
    """Corner counts on a `cells` (cols, rows) grid over the image, shape (rows, cols)."""
    width, height = image_size
    counts = np.zeros((cells[1], cells[0]), dtype=np.int64)
    for detection in detections:
        col = np.clip((detection.corners_px[:, 0] / width * cells[0]).astype(int), 0, cells[0] - 1)
        row = np.clip((detection.corners_px[:, 1] / height * cells[1]).astype(int), 0, cells[1] - 1)
        np.add.at(counts, (row, col), 1)
    return counts
