"""Rectification to the training resolution, and the fast per-frame remap.

`rectify(calibration)` runs `stereoRectify` (or `cv2.fisheye.stereoRectify`) straight to the
output size (256×256 by default: the paper rectifies and downsamples 384 → 256 in one step), so
P1/P2/Q describe the 256² images. `Rectifier` builds the two remap tables once (fixed-point
``CV_16SC2`` maps, the fastest `cv2.remap` path) and `apply` rectifies a pair with two remaps.
The rectified left camera is the `rect` frame: ``T_cam_rect`` has rotation ``R1ᵀ``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from capture.calibration.detect import Detection
from capture.calibration.inputs import StereoView
from capture.calibration.stereo import CRITERIA, StereoCalibration

RECT_SIZE = (256, 256)


@dataclass(frozen=True)
class Rectification:
    """`R1`, `R2` (3×3) rotate each eye into the common rectified orientation; `P1`, `P2`
    (3×4) project into the rectified images of `size` (width, height); `Q` (4×4) maps
    (x, y, disparity, 1) to 3D (mm) in the rect frame."""

    size: tuple[int, int]
    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    Q: np.ndarray

    @property
    def K(self) -> np.ndarray:
        """The rectified intrinsic matrix (both eyes share it)."""
        return self.P1[:3, :3].copy()

    @property
    def baseline_mm(self) -> float:
        """Distance between the rectified optical centres, mm (P2[0, 3] = −f · baseline)."""
        return float(-self.P2[0, 3] / self.P2[0, 0])

    @property
    def T_cam_rect(self) -> np.ndarray:
        """The rectified left camera in the raw left one (4×4, rotation ``R1ᵀ``, no
        translation): ``T_world_rect = T_world_cam @ T_cam_rect``. The one place it is built."""
        pose = np.eye(4)
        pose[:3, :3] = self.R1.T
        return pose


def rectify(
    calibration: StereoCalibration, size: tuple[int, int] = RECT_SIZE, alpha: float = 0.0
) -> Rectification:
    """Rectify to `size`; `alpha` 0 keeps only valid pixels, 1 keeps every source pixel (for
    fisheye it is the `balance`)."""
    if calibration.model == "fisheye":
        R1, R2, P1, P2, Q = cv2.fisheye.stereoRectify(
            calibration.K1,
            calibration.D1,
            calibration.K2,
            calibration.D2,
            calibration.image_size,
            calibration.R,
            calibration.T.reshape(3, 1),
            cv2.CALIB_ZERO_DISPARITY,
            newImageSize=size,
            balance=alpha,
            fov_scale=1.0,
        )
    else:
        R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(
            calibration.K1,
            calibration.D1,
            calibration.K2,
            calibration.D2,
            calibration.image_size,
            calibration.R,
            calibration.T.reshape(3, 1),
            flags=cv2.CALIB_ZERO_DISPARITY,
            alpha=alpha,
            newImageSize=size,
        )
    return Rectification(tuple(size), R1, R2, P1, P2, Q)


class Rectifier:
    """Rectifies raw stereo pairs with precomputed remap tables.

    >>> rectifier = Rectifier(calibration, rectify(calibration))
    >>> left_rect, right_rect = rectifier.apply(frame)   # a StereoFrame, or (left, right)
    """

    def __init__(self, calibration: StereoCalibration, rectification: Rectification) -> None:
        self.calibration = calibration
        self.rectification = rectification
        self._maps = []
        for K, D, R, P in (
            (calibration.K1, calibration.D1, rectification.R1, rectification.P1),
            (calibration.K2, calibration.D2, rectification.R2, rectification.P2),
        ):
            if calibration.model == "fisheye":
                maps = cv2.fisheye.initUndistortRectifyMap(
                    K, D, R, P, rectification.size, cv2.CV_16SC2
                )
            else:
                maps = cv2.initUndistortRectifyMap(K, D, R, P, rectification.size, cv2.CV_16SC2)
            self._maps.append(maps)

    def apply(self, frame, right: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Rectified (left, right) of a `StereoFrame`, a (left, right) tuple, or two images."""
        if right is not None:
            left = frame
        elif hasattr(frame, "left") and hasattr(frame, "right"):
            left, right = frame.left, frame.right
        else:
            left, right = frame
        return self.apply_eye("left", left), self.apply_eye("right", right)

    def apply_eye(self, eye: str, image: np.ndarray) -> np.ndarray:
        """The rectified image of one `eye` ("left" or "right"), for a reader that needs only
        one eye of a frame."""
        expected = self.calibration.image_size
        if (image.shape[1], image.shape[0]) != tuple(expected):
            raise ValueError(
                f"Rectifier: frame is {image.shape[1]}×{image.shape[0]}, the calibration "
                f"is for {expected[0]}×{expected[1]}"
            )
        if eye not in ("left", "right"):
            raise ValueError(f"Rectifier: eye must be 'left' or 'right', got {eye!r}")
        m1, m2 = self._maps[("left", "right").index(eye)]
        return cv2.remap(image, m1, m2, cv2.INTER_LINEAR)

    def rectify_points(self, eye: str, pixels: np.ndarray) -> np.ndarray:
        """Rectified pixel positions (N, 2) of raw distorted pixels of `eye` (left/right)."""
        c, r = self.calibration, self.rectification
        K, D, R, P = (c.K1, c.D1, r.R1, r.P1) if eye == "left" else (c.K2, c.D2, r.R2, r.P2)
        points = np.asarray(pixels, np.float64).reshape(-1, 1, 2)
        if c.model == "fisheye":
            out = cv2.fisheye.undistortPoints(points, K, D, R=R, P=P, criteria=CRITERIA)
        else:
            out = cv2.undistortPoints(points, K, D, R=R, P=P, criteria=CRITERIA)
        return out.reshape(-1, 2)


def vertical_misalignment(rectifier: Rectifier, views: list[StereoView]) -> np.ndarray:
    """Rectified row differences (left − right, px at the rectified size) of every corner seen
    by both eyes in the usable `views`."""
    offsets = [np.zeros(0)]
    for view in views:
        if not view.usable:
            continue
        assert isinstance(view.left, Detection) and isinstance(view.right, Detection)
        _, a, b = np.intersect1d(view.left.ids, view.right.ids, return_indices=True)
        left = rectifier.rectify_points("left", view.left.corners_px[a])
        right = rectifier.rectify_points("right", view.right.corners_px[b])
        offsets.append(left[:, 1] - right[:, 1])
    return np.concatenate(offsets)
