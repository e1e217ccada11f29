"""Finding a board's corners in an image, and deciding which views are worth calibrating on.

`Detector.detect(image)` returns a `Detection` (corner ids into `BoardConfig.object_points()`
and their sub-pixel positions) or a `Rejection` with the reason: the board was not found, only
part of it was seen, or it is blurred. `ViewFilter` then drops views that repeat one already
kept (a lab capture at 25 fps sees the same pose many times). Checkerboards go through
`cv2.findChessboardCornersSB` (more accurate than the classic detector + cornerSubPix), ChArUco
boards through `cv2.aruco.CharucoDetector(board).detectBoard`.

Blur is measured the same way for both kinds, as the width of the board's edges around each
corner: contrast / steepest gradient, which is ≈ 2.5 σ for an edge blurred by a Gaussian of σ px.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from capture.calibration.targets import BoardConfig

SB_FLAGS = cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY


@dataclass(frozen=True)
class Detection:
    """Corners found in one image: `ids` (N,) into the board's object points, `corners_px`
    (N, 2) float64 distorted pixel positions, `edge_px` the median edge width (blur)."""

    ids: np.ndarray
    corners_px: np.ndarray
    edge_px: float


@dataclass(frozen=True)
class Rejection:
    """Why an image gives no usable view."""

    reason: str


@dataclass(frozen=True)
class DetectorConfig:
    """`min_corners_fraction`: a ChArUco view needs this share of the board's corners (a
    checkerboard is always all or nothing); `max_edge_px`: views whose edges are wider than this
    are blurred; `duplicate_px`: a view whose corners all lie within this median distance of a
    kept view's is a duplicate."""

    min_corners_fraction: float = 0.5
    max_edge_px: float = 4.0
    duplicate_px: float = 2.0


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
            if not found:
                return Rejection("no complete checkerboard (out of view, occluded or too small)")
            # SB numbers the corners from the far end of the board's corner list
            corners = corners.reshape(-1, 2)[::-1].astype(np.float64)
            ids = np.arange(len(corners))
        else:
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
        return Detection(ids, corners, edge)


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
