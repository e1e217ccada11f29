"""Which pixels of a network's depth map the fusion takes: the depth gate.

A depth net (and the stereo refinement around it) is wrong in three kinds of places, and a
TSDF turns each into surface that is not there:

- **Far surfaces.** Depth from a rectified pair is ``z = f·B / d``: with the shipped rig's
  f·B of 186 px·mm (f 122 px at 256², baseline 1.52 mm), a surface at 25 mm has a disparity of
  7.4 px and one at 50 mm of 3.7 px, so an error of one pixel is 3.4 mm at 25 mm and 13 mm at
  50 mm. Measured on held-out cadaver-look knees, the refined depth's mean error is 0.4 mm
  below 10 mm, 1.5 mm at 15–20 mm, 3.4 mm at 20–30 mm and 7–13 mm beyond 30 mm, and it stays
  the same from frame to frame (a median over 11 frames warped into one leaves it), so more
  frames do not average it away: it is about one pixel of disparity at every depth. Far
  surfaces also fill the map: a pixel at 50 mm covers 25 times the area of one at 10 mm. The
  gate keeps the range the rig resolves: where the disparity is at least `min_disparity_px`
  (7.5 px, so that one pixel is at most 13 % of the depth), ``f·B / 7.5`` — 24.7 mm on the
  shipped rig —, or to `max_depth_mm` where that is given (`--max-depth-mm`).
- **Depth edges.** Where a near surface hides a far one, the net's depth passes smoothly
  between the two, and those pixels float in the gap as a skirt of false surface whose labels
  are right for the pixel and wrong for the place. A pixel is dropped where the largest depth
  within `edge_window_px` (5×5) is more than `edge_ratio` (1.15) times the smallest. (At 1.1
  the test also fired on the seams between the stereo refinement's matched patches, differently
  in each frame, and the maps lost surface that the frames then saw too seldom, below.)
- **Grazing views.** Where the surface is seen edge-on, a small error along the ray is a large
  one across the surface. A pixel is dropped where the cosine between its viewing ray and the
  normal of the depth map (from its back-projected points, smoothed with a Gaussian of
  `normal_sigma_px`) is below `min_cos` (0.3, 73°).

A surface only one or two frames saw is **unconfirmed**. With true depth, 95 % of a map's
vertices were seen by three frames or more (the demo's knee); with the gated network depth,
about 60 %, and the others are the wrong ones: on a held-out cadaver knee, dropping them took
the vertices' mean error from 0.69 to 0.42 mm and the label accuracy from 0.89 to 0.93, while
the true surface they alone covered raised the completeness from 0.48 to 0.79 mm. The maps
keep what at least `min_observations` (3) frames saw, as multi-view stereo fusion keeps a
point that several views agree on.

True depth (simulated sessions) needs none of it; `fuse` and `live` gate network depth only
(`--max-depth-mm` sets the range instead; the map scores count the true surface within the
same range, `inference.fusion.evaluate`).

It costs ~5–7 ms a 256² frame here (in the fusion's thread, which then integrates fewer
voxels). Numpy only at import (OpenCV when applied): the command line's options take their
defaults from here.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Self

import numpy as np

from inference.fusion.errors import FusionUsageError

if TYPE_CHECKING:
    from inference.fusion.volume import VolumeConfig


DEFAULT_MIN_DISPARITY_PX = 7.5


@dataclass(frozen=True)
class DepthGate:
    """See the module docstring: the range (`max_depth_mm`, or None: from the camera and
    `min_disparity_px`), the edge test (window in px, ratio of the largest to the smallest
    depth), the grazing test (smallest cosine, normal smoothing px) and how many frames must
    have seen a voxel for the map to keep it."""

    max_depth_mm: float | None = None
    min_disparity_px: float = DEFAULT_MIN_DISPARITY_PX
    edge_window_px: int = 5
    edge_ratio: float = 1.15
    min_cos: float = 0.3
    normal_sigma_px: float = 1.5
    min_observations: int = 3

    def __post_init__(self) -> None:
        def check(name: str, ok: bool, wanted: str) -> None:
            if not ok:
                raise FusionUsageError(f"DepthGate.{name} must be {wanted}, "
                                       f"got {getattr(self, name)!r}")  # fmt: skip

        check("max_depth_mm", self.max_depth_mm is None or self.max_depth_mm > 0, "> 0 or None")
        check("min_disparity_px", self.min_disparity_px > 0, "> 0")
        check("edge_window_px", self.edge_window_px >= 3 and self.edge_window_px % 2 == 1,
              "an odd number >= 3")  # fmt: skip
        check("edge_ratio", self.edge_ratio > 1, "> 1")
        check("min_cos", 0 <= self.min_cos < 1, "in [0, 1)")
        check("normal_sigma_px", self.normal_sigma_px >= 0, ">= 0")
        check("min_observations", self.min_observations >= 1, ">= 1")

    def for_camera(self, focal_px: float, baseline_mm: float) -> DepthGate:
        """This gate with its range in mm: `max_depth_mm` where given, else the depth at which
        the rectified camera's disparity (focal length `focal_px`, baseline `baseline_mm`) falls
        to `min_disparity_px`."""
        if self.max_depth_mm is not None:
            return self
        if not focal_px > 0 or not baseline_mm > 0:
            raise FusionUsageError(f"DepthGate.for_camera needs focal_px and baseline_mm > 0, "
                                   f"got {focal_px} and {baseline_mm}")  # fmt: skip
        return replace(self, max_depth_mm=focal_px * baseline_mm / self.min_disparity_px)

    def apply(self, depth_mm: np.ndarray, K: np.ndarray, baseline_mm: float) -> np.ndarray:
        """`depth_mm` (H, W) float32 of the rectified pinhole camera `K` (3×3, pixel centres at
        integers) and `baseline_mm`, with 0 wherever the gate drops the pixel (and where it was
        0 already)."""
        if depth_mm.ndim != 2:
            raise FusionUsageError(f"DepthGate.apply: depth must be (H, W), got {depth_mm.shape}")
        max_depth_mm = self.for_camera(float(K[0, 0]), baseline_mm).max_depth_mm
        depth = np.asarray(depth_mm, np.float32)
        valid = (depth > 0) & (depth <= max_depth_mm)
        keep = valid & ~self._edges(depth, valid) & (self._view_cosine(depth, K) >= self.min_cos)
        return np.where(keep, depth, np.float32(0))

    def _edges(self, depth: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """Pixels whose window spans more than `edge_ratio` in depth (invalid pixels ignored)."""
        import cv2

        window = np.ones((self.edge_window_px, self.edge_window_px), np.uint8)
        largest = cv2.dilate(np.where(valid, depth, np.float32(0)), window)
        smallest = cv2.erode(np.where(valid, depth, np.float32(np.inf)), window)
        return largest / self.edge_ratio > smallest

    def _view_cosine(self, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
        """|cos| of the angle between each pixel's viewing ray and the depth map's normal there
        (0 where it has none). Next to invalid pixels the smoothing mixes in their zeros and
        tilts the normal: those pixels tend to be dropped too."""
        import cv2

        x_over_z, y_over_z, ray_norm = _rays(depth.shape, K)
        points = [x_over_z * depth, y_over_z * depth, depth]
        if self.normal_sigma_px > 0:
            points = [cv2.GaussianBlur(p, (0, 0), self.normal_sigma_px) for p in points]
        (xu, yu, zu), (xv, yv, zv) = ([np.gradient(p, axis=a) for p in points] for a in (1, 0))
        # the normal: the cross product of the surface's steps along u and along v
        nx, ny, nz = yu * zv - zu * yv, zu * xv - xu * zv, xu * yv - yu * xv
        dot = np.abs(nx * x_over_z + ny * y_over_z + nz)
        norms = np.sqrt(nx * nx + ny * ny + nz * nz) * ray_norm
        return np.where(norms > 0, dot / np.maximum(norms, 1e-12), 0).astype(np.float32)


def _rays(shape: tuple[int, ...], K: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x/z, y/z, |(x/z, y/z, 1)|) of each pixel's ray, (H, W) float32 each, read-only (kept for
    the next frames of the same camera)."""
    key = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    return _rays_of((int(shape[0]), int(shape[1])), key)


@functools.lru_cache(maxsize=4)
def _rays_of(shape: tuple[int, int],
             f_and_c: tuple[float, float, float, float]) -> tuple[np.ndarray, ...]:  # fmt: skip
    (h, w), (fx, fy, cx, cy) = shape, f_and_c
    x_over_z = np.tile((np.arange(w, dtype=np.float32) - cx) / fx, (h, 1))
    y_over_z = np.tile(((np.arange(h, dtype=np.float32) - cy) / fy)[:, None], (1, w))
    ray_norm = np.sqrt(x_over_z * x_over_z + y_over_z * y_over_z + 1)
    for array in (x_over_z, y_over_z, ray_norm):
        array.flags.writeable = False
    return x_over_z, y_over_z, ray_norm


def gated_volume(volume: VolumeConfig, gate: DepthGate | None) -> VolumeConfig:
    """`volume` with its range cut to the `gate`'s (None: as it is; the gate's range known:
    `DepthGate.for_camera`): the depth the fusion integrates, and the extent of the true
    surface its maps are scored against."""
    if gate is None:
        return volume
    if gate.max_depth_mm is None:
        raise FusionUsageError("gated_volume: the gate's range is not known yet (bind it to the "
                               "camera with DepthGate.for_camera)")  # fmt: skip
    if gate.max_depth_mm >= volume.depth_max_mm:
        return volume
    return replace(volume, depth_max_mm=gate.max_depth_mm)


def source_gate(depth_source: str, gate: DepthGate | None) -> DepthGate | None:
    """`gate` for a depth source (a name in `inference.fusion.sources.DEPTH_SOURCES`) whose
    depth the fusion gates, else None."""
    from inference.fusion.sources import DEPTH_SOURCES

    return gate if DEPTH_SOURCES[depth_source].gated else None


class GatedFusion:
    """What a run's config (a frozen dataclass with the fields ``depth``, a name in
    `inference.fusion.sources.DEPTH_SOURCES`, ``volume`` and ``gate``:
    `inference.fusion.offline.FuseConfig`, `inference.live.pipeline.LiveConfig`) gives the
    fusion."""

    depth: str
    volume: VolumeConfig
    gate: DepthGate | None

    @property
    def fusion_gate(self) -> DepthGate | None:
        """The gate the fusion applies: `gate` for a depth source that is gated, else None."""
        return source_gate(self.depth, self.gate)

    @property
    def fusion_volume(self) -> VolumeConfig:
        """`volume` with the range of `fusion_gate` (`gated_volume`): what the fusion integrates
        and the scores count."""
        return gated_volume(self.volume, self.fusion_gate)

    def gate_for_camera(self, focal_px: float, baseline_mm: float) -> Self:
        """This config with its gate's range known for the rectified camera
        (`DepthGate.for_camera`)."""
        if self.gate is None:
            return self
        return replace(self, gate=self.gate.for_camera(focal_px, baseline_mm))
