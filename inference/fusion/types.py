"""What flows between the inference stages: frozen dataclasses of numpy arrays, so that any
source (ground truth, a recorded session, the networks) can feed any consumer.

Conventions (`docs/conventions.md`): millimetres; ``T_a_b`` (4×4 float64) maps points from
frame b into frame a; ``cam`` here is the *rectified* left camera (OpenCV optical axes: x
right, y down, z forward); images are RGB uint8 (H, W, 3); depth is z-depth in mm along the
rectified optical axis, float32, 0 = invalid; labels are uint8 classes 0 background,
1 cartilage, 2 meniscus, 3 ACL, 4 other. Pixel (u, v) has its centre at (u, v), as in OpenCV.

Only numpy here: the runtime, the live pipeline and fusion share these types.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from inference.fusion.errors import FusionUsageError

SKIP_REASONS = ("no_pose", "little_depth", "pose_jump", "too_many_blocks")
"""Why a frame is not fused: no valid pose; too few pixels with valid depth; a pose that jumps
further from the last fused pose than the motion bound allows; more blocks than a whole empty
volume holds (a wall close to the camera, seen head-on)."""


def _check(name: str, array: np.ndarray | None, shape: tuple[int | None, ...],
           dtype: type | None = None) -> None:  # fmt: skip
    if array is None:
        return
    ok = array.ndim == len(shape) and all(s is None or s == a for s, a in
                                           zip(shape, array.shape, strict=True))  # fmt: skip
    if not ok:
        raise FusionUsageError(f"{name} must have shape {shape}, got {array.shape}")
    if dtype is not None and array.dtype != dtype:
        raise FusionUsageError(f"{name} must be {np.dtype(dtype).name}, got {array.dtype}")


@dataclass(frozen=True, eq=False)
class RectifiedFrame:
    """One rectified stereo frame. `t_ns` host time, `index` the session's frame index;
    `left`/`right` RGB uint8 (H, W, 3), `right` None where the reader left it out (no consumer
    of that frame needs it: `inference.fusion.offline.rectified_frames`); `K` the rectified
    intrinsics (3×3, both eyes);
    `baseline_mm`; `T_world_cam` the rectified left camera's pose from the tracker (None
    without one). Ground truth when simulated: `depth_mm` (H, W) float32, `labels` (H, W)
    uint8 and `T_world_cam_true`, each None when absent."""

    t_ns: int
    index: int
    left: np.ndarray
    right: np.ndarray | None
    K: np.ndarray
    baseline_mm: float
    T_world_cam: np.ndarray | None = None
    depth_mm: np.ndarray | None = None
    labels: np.ndarray | None = None
    T_world_cam_true: np.ndarray | None = None

    def __post_init__(self) -> None:
        _check("RectifiedFrame.left", self.left, (None, None, 3), np.uint8)
        h, w = self.left.shape[:2]
        _check("RectifiedFrame.right", self.right, (h, w, 3), np.uint8)
        _check("RectifiedFrame.K", self.K, (3, 3))
        _check("RectifiedFrame.T_world_cam", self.T_world_cam, (4, 4))
        _check("RectifiedFrame.depth_mm", self.depth_mm, (h, w), np.float32)
        _check("RectifiedFrame.labels", self.labels, (h, w), np.uint8)
        _check("RectifiedFrame.T_world_cam_true", self.T_world_cam_true, (4, 4))

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return int(self.left.shape[1]), int(self.left.shape[0])


@dataclass(frozen=True, eq=False)
class Prediction:
    """What the networks (or ground truth standing in for them) say about one frame:
    `depth_mm` (H, W) float32, 0 = invalid; `labels` (H, W) uint8; optional `probs`
    (C, H, W) float32 softmax; `T_prev_cur` the pose net's motion from the previous frame
    (4×4, maps points of this frame's camera into the previous one's), or None; `net_ms` the
    time each net took (name → ms)."""

    depth_mm: np.ndarray
    labels: np.ndarray
    probs: np.ndarray | None = None
    T_prev_cur: np.ndarray | None = None
    net_ms: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        _check("Prediction.depth_mm", self.depth_mm, (None, None), np.float32)
        h, w = self.depth_mm.shape
        _check("Prediction.labels", self.labels, (h, w), np.uint8)
        _check("Prediction.probs", self.probs, (None, h, w), np.float32)
        _check("Prediction.T_prev_cur", self.T_prev_cur, (4, 4))


@dataclass(frozen=True, eq=False)
class LabelledGeometry:
    """A surface in world mm: `vertices` (V, 3) float32, per-vertex `labels` (V,) uint8 and
    image `colours` (V, 3) uint8 RGB, unit `normals` (V, 3) float32 or None, and `triangles`
    (T, 3) int32 indexing `vertices` (a mesh) or None (a point cloud)."""

    vertices: np.ndarray
    labels: np.ndarray
    colours: np.ndarray
    normals: np.ndarray | None = None
    triangles: np.ndarray | None = None

    def __post_init__(self) -> None:
        _check("LabelledGeometry.vertices", self.vertices, (None, 3), np.float32)
        n = len(self.vertices)
        _check("LabelledGeometry.labels", self.labels, (n,), np.uint8)
        _check("LabelledGeometry.colours", self.colours, (n, 3), np.uint8)
        _check("LabelledGeometry.normals", self.normals, (n, 3), np.float32)
        _check("LabelledGeometry.triangles", self.triangles, (None, 3), np.int32)

    def __len__(self) -> int:
        return len(self.vertices)


@dataclass(frozen=True, eq=False)
class ChunkMap:
    """The map of one chunk (a sweep of frames fused into one volume): its `mesh` (and
    `points`, the same surface as a point cloud), the frames fused (`frames`: frame indices,
    with their `t_ns` (n,) and the poses used, `T_world_cam` (n, 4, 4)), the frames skipped
    while it was open by reason (`skipped`: reason → frame indices, see `SKIP_REASONS`), why
    it was closed (`closed_by`: "count", "motion", "capacity" or "end") and `voxel_mm`."""

    index: int
    mesh: LabelledGeometry
    frames: tuple[int, ...]
    t_ns: np.ndarray
    T_world_cam: np.ndarray
    skipped: Mapping[str, tuple[int, ...]]
    closed_by: str
    voxel_mm: float

    @property
    def points(self) -> LabelledGeometry:
        """The map as a point cloud: the mesh's vertices (the surface points on the voxel
        edges) with their labels, colours and normals."""
        m = self.mesh
        return LabelledGeometry(m.vertices, m.labels, m.colours, m.normals, None)
