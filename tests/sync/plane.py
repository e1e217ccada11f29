"""A cheap renderer for offset tests: a textured plane seen through a pinhole camera.

Images come from the camera pose alone (ray–plane intersection, `cv2.remap` of a smooth random
texture), so an image-motion signal computed from them is honest, at ~1 ms a frame instead of
the phantom ray caster's ~0.4 s."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter

from hw.sim.motion import SweepMotion

# The camera's sweep in the offset tests: ~30 mm/s across the plane, tilting a little.
SWEEP = SweepMotion(
    amplitude_mm=(14.0, 10.0, 2.0),
    period_s=(2.4, 1.8, 3.6),
    rotation_amplitude_rad=(0.05, 0.04, 0.1),
    rotation_period_s=(2.8, 2.0, 3.2),
)


@dataclass
class _Eye:
    bgr: np.ndarray
    depth_mm: np.ndarray
    labels: np.ndarray


@dataclass
class _Pair:
    left: _Eye
    right: _Eye


class PlaneRenderer:
    """The plane lies `distance_mm` in front of `T_world_cam0` (facing it); `size` px square
    images with a focal length of `focal_px`."""

    def __init__(self, T_world_cam0: np.ndarray, *, distance_mm: float = 60.0, size: int = 160,
                 focal_px: float = 110.0, seed: int = 0) -> None:  # fmt: skip
        rng = np.random.default_rng(seed)
        noise = rng.random((600, 600))
        texture = sum(gaussian_filter(noise, sigma) * sigma for sigma in (4.0, 12.0, 30.0))
        texture = (texture - texture.min()) / (np.ptp(texture) + 1e-12)
        self.texture = (40 + 200 * texture).astype(np.float32)
        self.mm_per_px = 0.15  # texture scale: 600 px = 90 mm
        R0 = T_world_cam0[:3, :3]
        self.normal = R0[:, 2]
        self.origin = T_world_cam0[:3, 3] + distance_mm * self.normal
        self.e1, self.e2 = R0[:, 0], R0[:, 1]
        u, v = np.meshgrid(np.arange(size) + 0.5 - size / 2, np.arange(size) + 0.5 - size / 2)
        self.rays = np.stack([u / focal_px, v / focal_px, np.ones_like(u)], axis=-1)
        self.size = size

    def render(self, T_world_cam: np.ndarray) -> _Pair:
        d = self.rays @ T_world_cam[:3, :3].T
        c = T_world_cam[:3, 3]
        s = ((self.origin - c) @ self.normal) / (d @ self.normal)
        X = c + s[..., None] * d - self.origin
        map_x = (X @ self.e1 / self.mm_per_px + 300).astype(np.float32)
        map_y = (X @ self.e2 / self.mm_per_px + 300).astype(np.float32)
        grey = cv2.remap(self.texture, map_x, map_y, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REFLECT)  # fmt: skip
        bgr = cv2.cvtColor(grey.astype(np.uint8), cv2.COLOR_GRAY2BGR)
        depth = s.astype(np.float32)
        eye = _Eye(bgr, depth, np.zeros(depth.shape, np.uint8))
        return _Pair(eye, eye)
