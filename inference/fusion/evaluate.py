"""Scoring a map against the true surface: Chamfer distance, F-score and label accuracy.

Definitions (world mm):

- *accuracy* a(m) of a map vertex m: its distance to the true surface (exact point-to-triangle
  distance, Open3D `RaycastingScene.compute_distance`); *completeness* c(s) of a truth sample s:
  its distance to the map mesh (the same query on the map's triangles);
- **Chamfer** = (mean a + mean c) / 2, the mean of both directions;
- **F-score** at τ: precision P = share of map vertices with a < τ, recall R = share of truth
  samples with c < τ, F = 2PR / (P + R) (0 when both are 0);
- **label accuracy**: share of map vertices whose label is the class of the nearest true
  triangle.

Only the part of the surface the camera saw counts on the truth side (`seen_surface`): the
truth samples are the ground-truth depth maps of the fused frames, every `stride`-th pixel
with depth in (0, `depth_max_mm`] (the range the map was fused to: for network depth, the
depth gate's, `inference.fusion.depth_gate`), back-projected from the frames' true poses and
moved onto the nearest point of the true surface (which removes what the remap to the
rectified grid costs the depth maps), then thinned to one sample per cell of `spacing_mm`, so
that surface seen by many frames does not weigh more. The map side is every vertex of the map,
against the whole true surface.

**Overall** scores of a run (`overall_scores`, offline and live alike) pool the chunk maps'
scores: accuracy, precision and label accuracy over all the chunks' vertices, completeness and
recall over all their truth samples, each chunk's truth samples against that chunk's own map.
Not one score of the chunks' meshes concatenated: overlapping chunks would then fill each
other's holes (a truth sample near any chunk counts as covered) and the truth samples that
several chunks saw would count once; pooled, the overall figures are exactly the vertex- and
sample-weighted means of the chunk scores, and a run can score each chunk as it closes and
keep no mesh (live memory stays flat).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass

import numpy as np
import open3d as o3d

from inference.fusion.errors import FusionUsageError
from inference.fusion.types import LabelledGeometry

F_SCORE_THRESHOLDS_MM = (0.5, 1.0)


class TruthSurface:
    """A labelled triangle surface in world mm: `vertices` (V, 3), `triangles` (T, 3) and the
    class of each triangle `triangle_labels` (T,) uint8."""

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray,
                 triangle_labels: np.ndarray) -> None:  # fmt: skip
        if len(triangles) != len(triangle_labels):
            raise FusionUsageError(f"{len(triangles)} triangles but {len(triangle_labels)} "
                                   "triangle labels")  # fmt: skip
        self.triangle_labels = np.asarray(triangle_labels, np.uint8)
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)),
                                  o3d.core.Tensor(np.asarray(triangles, np.uint32)))  # fmt: skip

    @classmethod
    def from_meshes(cls, meshes: Mapping[int, o3d.geometry.TriangleMesh]) -> TruthSurface:
        """From one legacy Open3D mesh per class (e.g. `hw.sim.phantom.Phantom.meshes`)."""
        vertices, triangles, labels, offset = [], [], [], 0
        for label, mesh in meshes.items():
            v, t = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
            vertices.append(v)
            triangles.append(t + offset)
            labels.append(np.full(len(t), label, np.uint8))
            offset += len(v)
        return cls(np.concatenate(vertices), np.concatenate(triangles), np.concatenate(labels))

    def cast(self, K: np.ndarray, size: tuple[int, int], T_world_cam: np.ndarray,
             stride: int = 1) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """(z-depth mm float32, labels uint8) of the pinhole view `K` (pixel centres at
        integers) of `size` (w, h) pixels from `T_world_cam`, every `stride`-th pixel; 0 where
        nothing is hit."""
        w, h = size
        v, u = np.mgrid[0:h:stride, 0:w:stride]
        # camera rays with z = 1, so that the hit distance t is the z-depth
        rays_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1],
                             np.ones(u.shape)], axis=-1)  # fmt: skip
        directions = rays_cam @ np.asarray(T_world_cam)[:3, :3].T
        origins = np.broadcast_to(np.asarray(T_world_cam)[:3, 3], directions.shape)
        rays = np.concatenate([origins, directions], axis=-1).astype(np.float32)
        hits = self._scene.cast_rays(o3d.core.Tensor(rays))
        t = hits["t_hit"].numpy()
        hit = np.isfinite(t)
        primitive = np.where(hit, hits["primitive_ids"].numpy(), 0).astype(np.int64)
        depth = np.where(hit, t, 0.0).astype(np.float32)
        labels = np.where(hit, self.triangle_labels[primitive], 0).astype(np.uint8)
        return depth, labels

    def closest(self, points_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(nearest surface point (N, 3), distance mm (N,), class of the nearest triangle (N,))
        of each point (N, 3)."""
        query = o3d.core.Tensor(np.asarray(points_mm, np.float32).reshape(-1, 3))
        closest = self._scene.compute_closest_points(query)
        nearest = closest["points"].numpy()
        distance = np.linalg.norm(nearest - query.numpy(), axis=1)
        labels = self.triangle_labels[closest["primitive_ids"].numpy().astype(np.int64)]
        return nearest, distance, labels


def seen_surface(truth: TruthSurface, K: np.ndarray, depth_mm: Sequence[np.ndarray],
                 T_world_cam_true: Sequence[np.ndarray] | np.ndarray, depth_max_mm: float,
                 stride: int = 4, spacing_mm: float = 0.25) -> np.ndarray:  # fmt: skip
    """Truth samples (N, 3) float32 (see the module docstring) from the ground-truth depth maps
    (H, W) of the fused frames, seen through `K` from the frames' true poses."""
    chunks = []
    for depth, T in zip(depth_mm, T_world_cam_true, strict=True):
        z = np.asarray(depth)[::stride, ::stride].astype(np.float64)
        v, u = np.mgrid[0 : depth.shape[0] : stride, 0 : depth.shape[1] : stride]
        keep = (z > 0) & (z <= depth_max_mm)
        z = z[keep]
        cam = np.stack([(u[keep] - K[0, 2]) / K[0, 0] * z, (v[keep] - K[1, 2]) / K[1, 1] * z,
                        z], axis=1)  # fmt: skip
        chunks.append(cam @ np.asarray(T)[:3, :3].T + np.asarray(T)[:3, 3])
    if not chunks or not sum(len(c) for c in chunks):
        return np.zeros((0, 3), np.float32)
    points, _, _ = truth.closest(np.concatenate(chunks))
    cells = np.floor(points / spacing_mm).astype(np.int64)
    cells -= cells.min(axis=0)  # < 2²¹ cells an axis: one int64 key a cell
    keys = (cells[:, 0] << 42) | (cells[:, 1] << 21) | cells[:, 2]
    _, first = np.unique(keys, return_index=True)
    return points[np.sort(first)].astype(np.float32)


@dataclass(frozen=True)
class MapScores:
    """See the module docstring; distances in mm, shares in [0, 1]; `fscore`, `precision` and
    `recall` are keyed by the threshold in mm (as a string, for JSON)."""

    chamfer_mm: float
    accuracy_mm: float
    completeness_mm: float
    fscore: dict[str, float]
    precision: dict[str, float]
    recall: dict[str, float]
    label_accuracy: float
    vertices: int
    truth_samples: int

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


def score_map(mesh: LabelledGeometry, truth: TruthSurface, seen: np.ndarray,
              thresholds_mm: Sequence[float] = F_SCORE_THRESHOLDS_MM) -> MapScores:  # fmt: skip
    """Score a map mesh against `truth`, the truth side restricted to `seen` (from
    `seen_surface`). A map with no vertices or no triangles, or no truth samples, is refused."""
    if not len(mesh) or mesh.triangles is None or not len(mesh.triangles):
        raise FusionUsageError("score_map needs a mesh with vertices and triangles")
    if not len(seen):
        raise FusionUsageError("score_map needs truth samples (seen is empty)")
    _, accuracy, true_labels = truth.closest(mesh.vertices)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices),
                        o3d.core.Tensor(mesh.triangles.astype(np.uint32)))  # fmt: skip
    completeness = scene.compute_distance(o3d.core.Tensor(np.asarray(seen, np.float32))).numpy()
    precision, recall, fscore = {}, {}, {}
    for tau in thresholds_mm:
        key = f"{tau:g}"
        p, r = float(np.mean(accuracy < tau)), float(np.mean(completeness < tau))
        precision[key], recall[key] = p, r
        fscore[key] = 2 * p * r / (p + r) if p + r > 0 else 0.0
    return MapScores(
        chamfer_mm=float((accuracy.mean() + completeness.mean()) / 2),
        accuracy_mm=float(accuracy.mean()), completeness_mm=float(completeness.mean()),
        fscore=fscore, precision=precision, recall=recall,
        label_accuracy=float(np.mean(mesh.labels == true_labels)),
        vertices=len(mesh), truth_samples=len(seen),
    )  # fmt: skip


def overall_scores(chunk_scores: Sequence[MapScores]) -> MapScores | None:
    """The overall scores of a run's chunk maps (see the module docstring); None for none."""
    pooled = PooledScores()
    for scores in chunk_scores:
        pooled.add(scores)
    return pooled.result()


class PooledScores:
    """`MapScores` of many maps pooled as one: accuracy, precision and label accuracy over all
    their vertices, completeness and recall over all their truth samples, each map's truth
    samples scored against that map (so a chunk's completeness is its own, not helped by its
    neighbours). For a run that scores chunk maps as they close and keeps no mesh."""

    def __init__(self) -> None:
        self.maps = 0
        self.vertices = 0
        self.samples = 0
        self._accuracy = 0.0  # sums over vertices / samples
        self._completeness = 0.0
        self._labels = 0.0
        self._precision: dict[str, float] = {}
        self._recall: dict[str, float] = {}

    def add(self, scores: MapScores) -> None:
        n, m = scores.vertices, scores.truth_samples
        self.maps += 1
        self.vertices += n
        self.samples += m
        self._accuracy += scores.accuracy_mm * n
        self._completeness += scores.completeness_mm * m
        self._labels += scores.label_accuracy * n
        for key, p in scores.precision.items():
            self._precision[key] = self._precision.get(key, 0.0) + p * n
        for key, r in scores.recall.items():
            self._recall[key] = self._recall.get(key, 0.0) + r * m

    def result(self) -> MapScores | None:
        """The pooled scores; None before any map."""
        if not self.maps:
            return None
        accuracy, completeness = self._accuracy / self.vertices, self._completeness / self.samples
        precision = {k: v / self.vertices for k, v in self._precision.items()}
        recall = {k: v / self.samples for k, v in self._recall.items()}
        fscore = {k: 2 * precision[k] * recall[k] / (precision[k] + recall[k])
                  if precision[k] + recall[k] > 0 else 0.0 for k in precision}  # fmt: skip
        return MapScores(
            chamfer_mm=(accuracy + completeness) / 2, accuracy_mm=accuracy,
            completeness_mm=completeness, fscore=fscore, precision=precision, recall=recall,
            label_accuracy=self._labels / self.vertices, vertices=self.vertices,
            truth_samples=self.samples,
        )  # fmt: skip
