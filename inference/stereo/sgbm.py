"""OpenCV's semi-global matcher on a rectified pair, kept only where it is confident.

`confident_disparity` runs `cv2.StereoSGBM` (3-way, 5×5 blocks) left→right and right→left (the
right view matched by mirroring both images) and keeps a left pixel when

- the two disparities agree within `lr_tolerance_px` (left-right consistency: occlusions and
  mismatches fail it), and
- its 5×5 neighbourhood is textured (grey-level standard deviation ≥ `min_texture`, in 0–255
  levels): a matcher's guess on a flat, specular patch is not a measurement.

Disparities are in pixels of the rectified images (float32, 0 = not kept); depth is
``f·B / disparity`` (mm, with the rectified focal length in px and the baseline in mm). On the
simulated knee at 256² (f = 122 px, B = 1.52 mm) this keeps ~27 % of printed-look pixels at
abs-rel ~0.03 and ~14–22 % of cadaver-look pixels at ~0.08–0.10, in ~10–15 ms a pair.
"""

from __future__ import annotations

import cv2
import numpy as np

BLOCK = 5
MAX_DISPARITY_PX = 64  # a multiple of 16: depth ≥ f·B / 64 ≈ 2.9 mm on the simulated rig


def _matcher(max_disparity_px: int) -> cv2.StereoSGBM:
    channels = 3
    return cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=max_disparity_px,
        blockSize=BLOCK,
        P1=8 * channels * BLOCK**2,
        P2=32 * channels * BLOCK**2,
        uniquenessRatio=10,
        speckleWindowSize=50,
        speckleRange=2,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )


def _texture(image: np.ndarray) -> np.ndarray:
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32)
    mean = cv2.blur(grey, (BLOCK, BLOCK))
    square = cv2.blur(grey * grey, (BLOCK, BLOCK))
    return np.sqrt(np.maximum(square - mean * mean, 0))


def confident_disparity(
    left: np.ndarray,
    right: np.ndarray,
    *,
    max_disparity_px: int = MAX_DISPARITY_PX,
    lr_tolerance_px: float = 1.0,
    min_texture: float = 2.0,
) -> np.ndarray:
    """(H, W) float32 disparity (px, 0 = not kept) of the rectified left image, from uint8
    (H, W, 3) images of one colour order (see module)."""
    if left.shape != right.shape or left.ndim != 3 or left.dtype != np.uint8:
        raise ValueError(
            f"need two uint8 (H, W, 3) images of one shape, got {left.shape} {left.dtype} "
            f"and {right.shape} {right.dtype}"
        )
    if max_disparity_px % 16 or max_disparity_px <= 0:
        raise ValueError(
            f"max_disparity_px must be a positive multiple of 16, got {max_disparity_px}"
        )
    matcher = _matcher(max_disparity_px)
    d_left = matcher.compute(left, right).astype(np.float32) / 16
    mirrored = matcher.compute(right[:, ::-1].copy(), left[:, ::-1].copy())
    d_right = mirrored[:, ::-1].astype(np.float32) / 16
    w = d_left.shape[1]
    columns = np.arange(w, dtype=np.float32)[None, :] - d_left
    target = np.clip(np.rint(columns), 0, w - 1).astype(np.int64)
    d_back = np.take_along_axis(d_right, target, axis=1)
    keep = (
        (d_left > 0)
        & (columns >= 0)
        & (d_back > 0)
        & (np.abs(d_left - d_back) <= lr_tolerance_px)
        & (_texture(left) >= min_texture)
    )
    return np.where(keep, d_left, 0).astype(np.float32)
