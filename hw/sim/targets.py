"""Calibration targets rendered through the simulated lens, with their ground-truth corners.

A target is a flat printed board in its own frame (mm): x to the right of the printed image, y
down it, z = x × y pointing away from a camera that reads it (so a camera at identity
orientation sees it upright). Each target has a texture (the printed image, a known number of
pixels per mm) and its 3D corner points. `render` casts the camera's distorted rays (with s × s
sub-pixel rays per pixel, averaged: anti-aliasing) onto the board's plane, samples the texture
bilinearly, adds a little lens vignetting, optical blur and sensor noise, and returns the BGR
image together with the corners projected by the same camera model (`cv2.projectPoints`) — the
ground truth that a detector's corners are scored against.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from hw.sim.camera import PinholeCamera, StereoRig


@dataclass(frozen=True)
class TargetView:
    """A rendered target: ``bgr`` (H, W, 3) uint8; ``corners_px`` (N, 2) the ground-truth
    distorted pixel positions of every corner (NaN behind the camera); ``ids`` (N,) each
    corner's index in the target's corner list; ``visible`` (N,) whether it is in front of the
    camera and at least ``margin_px`` inside the image."""

    bgr: np.ndarray
    corners_px: np.ndarray
    ids: np.ndarray
    visible: np.ndarray


class PlanarTarget:
    """A printed board: ``texture`` (rows × cols uint8 grey) covering the board-frame rectangle
    whose top-left corner is ``origin_mm`` at ``px_per_mm``; ``corners_mm`` (N, 3) in the board
    frame."""

    def __init__(
        self,
        texture: np.ndarray,
        px_per_mm: float,
        origin_mm: tuple[float, float],
        corners_mm: np.ndarray,
    ) -> None:
        if texture.ndim != 2 or texture.dtype != np.uint8:
            raise ValueError(
                f"texture must be a 2D uint8 image, got {texture.dtype} {texture.shape}"
            )
        self.texture = texture
        self.px_per_mm = float(px_per_mm)
        self.origin_mm = (float(origin_mm[0]), float(origin_mm[1]))
        self.corners_mm = np.asarray(corners_mm, dtype=np.float64)

    @property
    def size_mm(self) -> tuple[float, float]:
        """Printed width and height (mm)."""
        rows, cols = self.texture.shape
        return cols / self.px_per_mm, rows / self.px_per_mm

    @property
    def centre_mm(self) -> np.ndarray:
        """Centre of the printed area in the board frame (mm), shape (3,)."""
        width, height = self.size_mm
        return np.array([self.origin_mm[0] + width / 2, self.origin_mm[1] + height / 2, 0.0])

    def render(
        self,
        camera: PinholeCamera,
        T_cam_board: np.ndarray,
        rng: np.random.Generator | None = None,
        oversample: int = 3,
        background: int = 40,
        blur_sigma_px: float = 0.5,
        noise_sigma: float = 1.5,
        margin_px: float = 4.0,
    ) -> TargetView:
        """The board as ``camera`` sees it at ``T_cam_board`` (4×4, mm, board → camera).

        ``background`` is the grey level where the rays miss the board; ``noise_sigma`` the
        sensor noise in grey levels (drawn from ``rng``, seeded 0 when None).
        """
        rng = np.random.default_rng(0) if rng is None else rng
        T_board_cam = np.linalg.inv(np.asarray(T_cam_board, dtype=np.float64))
        rays = camera.ray_directions(oversample) @ T_board_cam[:3, :3].T  # board frame
        origin = T_board_cam[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -origin[2] / rays[..., 2]
        hit = np.isfinite(t) & (t > 0)
        t = np.where(hit, t, 0.0)
        x = origin[0] + t * rays[..., 0]
        y = origin[1] + t * rays[..., 1]
        # texture pixel centres sit at (i + 0.5) / px_per_mm from the origin
        map_u = ((x - self.origin_mm[0]) * self.px_per_mm - 0.5).astype(np.float32)
        map_v = ((y - self.origin_mm[1]) * self.px_per_mm - 0.5).astype(np.float32)
        map_u[~hit] = -1e4
        grey = cv2.remap(
            self.texture.astype(np.float32),
            map_u,
            map_v,
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=float(background),
        )
        # a little light falloff towards the image edges, like the tip light and the lens give
        grey *= (0.55 + 0.45 * camera.ray_directions(oversample)[..., 2] ** 2).astype(np.float32)
        grey = cv2.resize(grey, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
        if blur_sigma_px > 0:
            grey = cv2.GaussianBlur(grey, (0, 0), blur_sigma_px)
        grey += rng.normal(0.0, noise_sigma, grey.shape).astype(np.float32)
        bgr = cv2.cvtColor(np.clip(np.round(grey), 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)

        corners_cam = self.corners_mm @ np.asarray(T_cam_board)[:3, :3].T + T_cam_board[:3, 3]
        in_front = corners_cam[:, 2] > 1e-6
        corners_px = np.full((len(corners_cam), 2), np.nan)
        if in_front.any():
            corners_px[in_front] = camera.project(corners_cam[in_front])
        with np.errstate(invalid="ignore"):
            inside = (
                (corners_px[:, 0] >= margin_px)
                & (corners_px[:, 1] >= margin_px)
                & (corners_px[:, 0] <= camera.width - 1 - margin_px)
                & (corners_px[:, 1] <= camera.height - 1 - margin_px)
            )
        ids = np.arange(len(corners_cam))
        return TargetView(bgr, corners_px, ids, in_front & inside)

    def render_stereo(
        self, rig: StereoRig, T_left_board: np.ndarray, rng: np.random.Generator | None = None
    ) -> tuple[TargetView, TargetView]:
        """Left and right views of the board at ``T_left_board`` (board → left camera)."""
        rng = np.random.default_rng(0) if rng is None else rng
        T_right_board = rig.T_right_left @ np.asarray(T_left_board, dtype=np.float64)
        return self.render(rig.left, T_left_board, rng), self.render(rig.right, T_right_board, rng)


class CheckerboardTarget(PlanarTarget):
    """A chessboard of (inner_cols + 1) × (inner_rows + 1) squares of ``square_mm``, with a
    white border one square wide. Corners are row-major (row by row, each left to right) in
    the board frame with the first inner corner at the origin, as OpenCV's object points."""

    def __init__(
        self, inner_cols: int = 9, inner_rows: int = 6, square_mm: float = 1.5, px_per_mm: int = 40
    ) -> None:
        if inner_cols < 2 or inner_rows < 2 or square_mm <= 0:
            raise ValueError(
                f"need ≥ 2 × 2 inner corners and a positive square, got {inner_cols} × "
                f"{inner_rows}, {square_mm} mm"
            )
        self.inner_cols, self.inner_rows, self.square_mm = inner_cols, inner_rows, square_mm
        square_px = round(square_mm * px_per_mm)
        squares = np.indices((inner_rows + 1, inner_cols + 1)).sum(axis=0) % 2
        board = np.where(squares == 0, 0, 255).astype(np.uint8)
        board = np.kron(board, np.ones((square_px, square_px), dtype=np.uint8))
        texture = cv2.copyMakeBorder(board, *[square_px] * 4, cv2.BORDER_CONSTANT, value=255)
        jj, ii = np.mgrid[0:inner_rows, 0:inner_cols]
        corners = np.stack([ii.ravel(), jj.ravel(), np.zeros(ii.size)], axis=1) * square_mm
        origin = -2.0 * square_mm  # the border and the first square lie left of and above (0, 0)
        super().__init__(texture, square_px / square_mm, (origin, origin), corners)

    @property
    def pattern_size(self) -> tuple[int, int]:
        """(inner_cols, inner_rows), as `cv2.findChessboardCornersSB` takes it."""
        return self.inner_cols, self.inner_rows


class CharucoTarget(PlanarTarget):
    """An OpenCV ChArUco board (``cv2.aruco.CharucoBoard``) with a white margin of one square.

    Corners are the board's chessboard corners (``board.getChessboardCorners()``, ids 0..N-1),
    in the board frame whose origin is the board's top-left outer corner.
    """

    def __init__(
        self,
        squares_x: int = 8,
        squares_y: int = 6,
        square_mm: float = 2.0,
        marker_mm: float = 1.5,
        dictionary: int = cv2.aruco.DICT_4X4_50,
        px_per_mm: int = 40,
    ) -> None:
        if not 0 < marker_mm < square_mm:
            raise ValueError(f"marker_mm must be in (0, square_mm), got {marker_mm}, {square_mm}")
        self.board = cv2.aruco.CharucoBoard(
            (squares_x, squares_y),
            square_mm,
            marker_mm,
            cv2.aruco.getPredefinedDictionary(dictionary),
        )
        square_px = round(square_mm * px_per_mm)
        size = (squares_x * square_px + 2 * square_px, squares_y * square_px + 2 * square_px)
        texture = self.board.generateImage(size, marginSize=square_px, borderBits=1)
        origin = -square_mm
        corners = np.asarray(self.board.getChessboardCorners(), dtype=np.float64)
        super().__init__(texture, square_px / square_mm, (origin, origin), corners)
