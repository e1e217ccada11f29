"""Stereo refinement of a predicted depth map: a short search along each pixel's epipolar line in
the rectified right image, around the disparity the depth net predicts.

The rig is stereo, and where the tissue has texture a match between the eyes measures depth far
better than one image can tell it: at the knee's 20 mm a pixel of disparity is ~2 mm, and a
match finds a fraction of one. Where it has none (the cadaver look's smooth shading), a match is
weak or wrong. So the net's depth stays the guide and the fallback: its disparity
``d₀ = f·B / z`` centres a search of ``±search_px`` in steps of ``step_px``; each candidate
``d`` scores the zero-mean normalised cross-correlation (ZNCC) of the left image and the right
image shifted by ``d`` (``x_right = x_left − d``) over a ``window_px`` square; the best one,
refined by a parabola through its neighbours, replaces the net's where the match is confident:
its ZNCC at least ``min_zncc``, the peak inside the search (not at either end), the left
window textured (variance above ``min_variance`` of the grey level in [0, 1]), and the
disparity within ``max_relative_change`` of the net's (at a far surface a few pixels are a
large share of the disparity: a wrong match there scattered points far off, raised the RMSE
of the cadaver look's depth by ~0.5 mm and filled the fusion's volumes sooner).

On simulated knees that trained no net and score none (printed t169, t174; cadaver k105, k117),
the chosen settings took the depth net's abs-rel from 0.097–0.102 to 0.051–0.066 on the printed
look and from 0.104–0.126 to 0.093–0.113 on the cadaver look, its RMSE about as it was.

Units: depth in mm (z along the rectified left camera's axis, 0 = none), disparities and
windows in pixels of the rectified 256² frames, images RGB uint8.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from inference.errors import InferenceUsageError


@dataclass(frozen=True)
class StereoRefinerConfig:
    """Settings of `StereoRefiner` (module docstring)."""

    search_px: float = 4.0
    step_px: float = 1.0
    window_px: int = 11
    min_zncc: float = 0.7
    min_variance: float = 1e-5
    max_relative_change: float = 0.3

    def __post_init__(self) -> None:
        if not 0 < self.step_px <= self.search_px:
            raise InferenceUsageError(
                f"StereoRefinerConfig needs 0 < step_px <= search_px, got {self.step_px}, "
                f"{self.search_px}"
            )
        if self.window_px < 3 or self.window_px % 2 == 0:
            raise InferenceUsageError(
                f"StereoRefinerConfig.window_px must be odd and >= 3, got {self.window_px}"
            )
        if not 0 < self.max_relative_change < 1:
            raise InferenceUsageError(
                "StereoRefinerConfig.max_relative_change must be in (0, 1), got "
                f"{self.max_relative_change}"
            )
        if not -1 <= self.min_zncc <= 1 or self.min_variance < 0:
            raise InferenceUsageError(
                f"StereoRefinerConfig needs min_zncc in [-1, 1] and min_variance >= 0, got "
                f"{self.min_zncc}, {self.min_variance}"
            )


@dataclass(frozen=True)
class StereoRefinement:
    """`depth_mm` (H, W) float32: the matched depth where `matched`, the given one elsewhere."""

    depth_mm: np.ndarray
    matched: np.ndarray


class StereoRefiner:
    """Refines depth maps of one rectified stereo camera: `focal_px` and `baseline_mm`."""

    def __init__(
        self, focal_px: float, baseline_mm: float, config: StereoRefinerConfig | None = None
    ) -> None:
        if not focal_px > 0 or not baseline_mm > 0:
            raise InferenceUsageError(
                f"StereoRefiner needs focal_px and baseline_mm > 0, got {focal_px}, {baseline_mm}"
            )
        self.focal_baseline = float(focal_px) * float(baseline_mm)
        self.config = config or StereoRefinerConfig()
        c = self.config
        self.offsets = np.arange(-c.search_px, c.search_px + 1e-6, c.step_px, dtype=np.float32)

    def refine(self, left: np.ndarray, right: np.ndarray, depth_mm: np.ndarray) -> StereoRefinement:
        """Refine `depth_mm` (H, W) of the rectified `left` image with the `right` one (RGB
        uint8 (H, W, 3) each)."""
        for name, image in (("left", left), ("right", right)):
            if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
                raise InferenceUsageError(
                    f"StereoRefiner: the {name} image must be RGB uint8 (H, W, 3), got "
                    f"{image.dtype} {image.shape}"
                )
        if left.shape != right.shape or depth_mm.shape != left.shape[:2]:
            raise InferenceUsageError(
                f"StereoRefiner: left {left.shape}, right {right.shape} and depth "
                f"{depth_mm.shape} must be of one size"
            )
        grey_left, grey_right = (
            cv2.cvtColor(x, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255 for x in (left, right)
        )
        known = depth_mm > 0
        d0 = np.where(known, self.focal_baseline / np.where(known, depth_mm, 1), 0)
        d0 = d0.astype(np.float32)
        h, w = grey_left.shape
        columns = np.broadcast_to(np.arange(w, dtype=np.float32), (h, w))
        rows = np.ascontiguousarray(
            np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w))
        )
        mean_left = self._box(grey_left)
        var_left = self._box(grey_left * grey_left) - mean_left * mean_left
        scores = np.empty((len(self.offsets), h, w), np.float32)
        for k, offset in enumerate(self.offsets):
            shifted = cv2.remap(grey_right, columns - (d0 + offset), rows, cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_REPLICATE)  # fmt: skip
            mean_right = self._box(shifted)
            var_right = self._box(shifted * shifted) - mean_right * mean_right
            covariance = self._box(grey_left * shifted) - mean_left * mean_right
            scores[k] = covariance / np.sqrt(np.maximum(var_left * var_right, 1e-12))
        best = np.argmax(scores, axis=0)
        inner = (best > 0) & (best < len(self.offsets) - 1)  # a peak with two neighbours
        at = np.clip(best, 1, len(self.offsets) - 2)[None]
        peak, before, after = (np.take_along_axis(scores, at + k, 0)[0] for k in (0, -1, 1))
        curvature = before - 2 * peak + after  # < 0 at a maximum
        vertex = np.where(
            curvature < 0, 0.5 * (before - after) / np.where(curvature < 0, curvature, -1), 0
        )  # the parabola's maximum, in steps from the best candidate
        disparity = d0 + self.offsets[best] + vertex * self.config.step_px
        near = np.abs(disparity - d0) <= self.config.max_relative_change * d0
        matched = (
            known & inner & near & (peak >= self.config.min_zncc)
            & (var_left > self.config.min_variance) & (disparity > 0.5)
        )  # fmt: skip
        refined = np.where(matched, self.focal_baseline / np.where(matched, disparity, 1), depth_mm)
        return StereoRefinement(refined.astype(np.float32), matched)

    def _box(self, image: np.ndarray) -> np.ndarray:
        size = (self.config.window_px, self.config.window_px)
        return cv2.boxFilter(image, -1, size, normalize=True, borderType=cv2.BORDER_REFLECT)
