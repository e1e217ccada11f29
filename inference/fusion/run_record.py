"""What a fusion run keeps of its frames and chunks, the chunk files it writes, and its map
scores — shared by offline fusion (`inference.fusion.offline`) and the live pipeline
(`inference.live`), so both write and score maps the same way.

Chunk files, in the run's output folder (this module owns their names)::

    chunk_NNN_mesh.ply     the chunk's labelled mesh (inference.fusion.ply)
    chunk_NNN_points.ply   the same surface as a labelled point cloud
    chunk_NNN.png          the mesh from a few viewpoints (inference.fusion.render)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from inference.fusion.types import ChunkMap, LabelledGeometry, RectifiedFrame

TRUTH_STRIDE = 4  # the truth samples of the scores: every 4th pixel of the true depth maps
CHUNK_PATTERNS = ("chunk_*_mesh.ply", "chunk_*_points.ply", "chunk_*.png")


@dataclass
class WrittenChunk:
    """A chunk whose files are written: its mesh, the frames fused into it, the poses used
    (n, 4, 4) and its summary (counts, files, and scores once scored) for the figures."""

    mesh: LabelledGeometry
    frames: tuple[int, ...]
    T_world_cam: np.ndarray
    summary: dict[str, Any]


@dataclass
class RunRecord:
    """Per frame: time, camera pose used `T_used` and its centre (NaN: none), true camera pose
    (NaN: none) and true depth every `TRUTH_STRIDE`-th pixel (None: none), for the scores;
    after `resolve`, its status: the chunk index, or the skip reason."""

    t_ns: list[int] = field(default_factory=list)
    centre: list[np.ndarray] = field(default_factory=list)
    T_used: list[np.ndarray] = field(default_factory=list)
    T_true: list[np.ndarray] = field(default_factory=list)
    depth_true: list[np.ndarray | None] = field(default_factory=list)
    index: list[int] = field(default_factory=list)
    status: list[int | str] = field(default_factory=list)
    chunks: list[WrittenChunk] = field(default_factory=list)
    rows: dict[int, int] = field(default_factory=dict)  # frame index → its row

    def add(self, frame: RectifiedFrame, T_world_cam: np.ndarray | None) -> None:
        self.rows[frame.index] = len(self.index)
        self.t_ns.append(frame.t_ns)
        self.index.append(frame.index)
        T_used = np.full((4, 4), np.nan) if T_world_cam is None else np.asarray(T_world_cam)
        self.T_used.append(T_used)
        self.centre.append(T_used[:3, 3])
        self.T_true.append(np.full((4, 4), np.nan) if frame.T_world_cam_true is None
                           else frame.T_world_cam_true)  # fmt: skip
        self.depth_true.append(None if frame.depth_mm is None else
                               frame.depth_mm[::TRUTH_STRIDE, ::TRUTH_STRIDE].copy())  # fmt: skip

    def resolve(self, skipped: dict[str, list[int]]) -> None:
        status: dict[int, int | str] = {i: r for r, frames in skipped.items() for i in frames}
        status.update({i: n for n, c in enumerate(self.chunks) for i in c.frames})
        self.status = [status.get(i, "not_fused") for i in self.index]

    def t_s(self) -> np.ndarray:
        t = np.array(self.t_ns, np.int64)
        return (t - t[0]) / 1e9 if len(t) else np.zeros(0)

    def positions(self) -> np.ndarray:
        return np.array(self.centre).reshape(-1, 3)

    def true_positions(self) -> np.ndarray | None:
        T = np.array(self.T_true).reshape(-1, 4, 4)
        return T[:, :3, 3] if np.isfinite(T[:, 0, 0]).any() else None

    def truth_of(self, frames: Sequence[int]) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """(true depth maps, true poses) of those of `frames` that have both."""
        rows = [self.rows[i] for i in frames]
        rows = [k for k in rows if self.depth_true[k] is not None
                and np.isfinite(self.T_true[k][0, 0])]  # fmt: skip
        return [self.depth_true[k] for k in rows], [self.T_true[k] for k in rows]  # type: ignore[misc]

    def forget_depth(self, frames: Sequence[int]) -> None:
        """Drop the true depth of `frames` (scored already): a long run's memory stays flat."""
        for i in frames:
            self.depth_true[self.rows[i]] = None


def write_chunk(chunk: ChunkMap, out_dir: Path, colour: str, view_px: int, n_classes: int,
                picture: bool = True) -> WrittenChunk:  # fmt: skip
    """Write the chunk's PLY files (coloured by class, or by image with ``colour="image"``)
    and, with `picture`, its PNG (`write_picture`); the `WrittenChunk`."""
    from inference.fusion.ply import write_ply
    from inference.fusion.render import class_rgb

    stem = f"chunk_{chunk.index:03d}"
    mesh = chunk.mesh
    rgb = class_rgb(mesh.labels) if colour == "class" else None
    files = [write_ply(out_dir / f"{stem}_mesh.ply", mesh, rgb).name,
             write_ply(out_dir / f"{stem}_points.ply", chunk.points, rgb).name]  # fmt: skip
    summary = {
        "index": chunk.index, "frames": len(chunk.frames),
        "first_frame": chunk.frames[0], "last_frame": chunk.frames[-1],
        "closed_by": chunk.closed_by, "vertices": len(mesh),
        "triangles": 0 if mesh.triangles is None else len(mesh.triangles),
        "skipped": {k: len(v) for k, v in chunk.skipped.items()},
        "labels": np.bincount(mesh.labels, minlength=n_classes).tolist(),
        "files": files,
    }  # fmt: skip
    written = WrittenChunk(mesh, chunk.frames, np.asarray(chunk.T_world_cam), summary)
    if picture:
        write_picture(written, out_dir, colour, view_px)
    return written


def write_picture(chunk: WrittenChunk, out_dir: Path, colour: str, view_px: int) -> None:
    """``chunk_NNN.png``: the chunk's mesh from a few viewpoints, `view_px` square each (none
    for an empty mesh); added to the chunk's files."""
    import cv2

    from inference.fusion.render import render_map

    if not len(chunk.mesh):
        return
    stem = f"chunk_{chunk.summary['index']:03d}"
    title = f"{stem}: {len(chunk.frames)} frames"
    picture = render_map(chunk.mesh, chunk.T_world_cam, (view_px, view_px), colour, title=title)
    cv2.imwrite(str(out_dir / f"{stem}.png"), picture[..., ::-1])
    chunk.summary["files"].append(f"{stem}.png")


def score_chunks(record: RunRecord, truth: Any, K: np.ndarray, depth_max_mm: float,
                 voxel_mm: float) -> dict[str, Any]:  # fmt: skip
    """Scores per chunk (stored in each chunk's summary) and over all chunks
    (`inference.fusion.evaluate.overall_scores`: pooled chunk by chunk), against `truth`
    (an `inference.fusion.evaluate.TruthSurface`); `K` is the rectified intrinsics of the
    full-size depth maps. ``{"skipped": why}`` when nothing can be scored."""
    from inference.fusion.evaluate import overall_scores, score_map

    scored = []
    for chunk in record.chunks:
        seen = chunk_truth(chunk, record, truth, K, depth_max_mm, voxel_mm)
        if seen is None:
            continue
        scores = score_map(chunk.mesh, truth, seen)
        chunk.summary["scores"] = scores.as_dict()
        scored.append(scores)
    overall = overall_scores(scored)
    if overall is None:
        return {"skipped": "no chunk with true poses and a mesh"}
    return {"overall": overall.as_dict(), "chunks_scored": len(scored),
            "overall_definition": "pooled chunk by chunk (inference.fusion.evaluate)"}  # fmt: skip


def chunk_truth(chunk: WrittenChunk, record: RunRecord, truth: Any, K: np.ndarray,
                depth_max_mm: float, voxel_mm: float) -> np.ndarray | None:  # fmt: skip
    """The truth samples the chunk's frames saw (`inference.fusion.evaluate.seen_surface`),
    or None when the chunk cannot be scored (no mesh, no true depth and poses)."""
    depth, poses = record.truth_of(chunk.frames)
    if not poses or not len(chunk.mesh) or chunk.mesh.triangles is None:
        return None
    return truth_samples(truth, K, depth, poses, depth_max_mm, voxel_mm)


def truth_samples(truth: Any, K: np.ndarray, depth_kept: Sequence[np.ndarray],
                  T_world_cam: Sequence[np.ndarray], depth_max_mm: float,
                  voxel_mm: float) -> np.ndarray | None:  # fmt: skip
    """`seen_surface` of the true depth maps `RunRecord` keeps (every `TRUTH_STRIDE`-th pixel
    of the full-size maps, whose rectified intrinsics are `K`), or None when nothing is seen."""
    from inference.fusion.evaluate import seen_surface

    # the intrinsics of the depth maps kept every TRUTH_STRIDE-th pixel
    K_kept = np.diag([1 / TRUTH_STRIDE, 1 / TRUTH_STRIDE, 1.0]) @ np.asarray(K)
    seen = seen_surface(truth, K_kept, depth_kept, T_world_cam, depth_max_mm, stride=1,
                        spacing_mm=voxel_mm)  # fmt: skip
    return seen if len(seen) else None


def timing_stats(values: Sequence[float]) -> dict[str, float]:
    """n, mean, p50, p95 and max of a list of timings (0 for an empty one)."""
    if not len(values):
        return {"n": 0, "mean": 0.0, "p50": 0.0, "p95": 0.0, "max": 0.0}
    x = np.asarray(values, np.float64)
    return {"n": len(x), "mean": float(x.mean()), "p50": float(np.percentile(x, 50)),
            "p95": float(np.percentile(x, 95)), "max": float(x.max())}  # fmt: skip
