"""Offline fusion of recorded sessions (`arthromap fuse`): each session's frames, rectified,
through a depth/label source and a pose source (`inference.fusion.sources`) into chunked
semantic maps, written with pictures, a trajectory figure and the figures as JSON.

Output, per session, in ``<out>/<session folder name>/``::

    chunk_NNN_mesh.ply     the chunk's labelled mesh (inference.fusion.ply)
    chunk_NNN_points.ply   the same surface as a labelled point cloud
    chunk_NNN.png          the mesh from a few viewpoints (inference.fusion.render)
    trajectory.png         camera centres by chunk, skipped frames by reason
    figures.json           counts, timings, memory and (simulated sessions) map scores

and ``<out>/figures.json`` with every session's figures. The frames of a session are read in
order; the session's own poses are the *raw* left camera's, the maps are fused in the
*rectified* one: ``T_world_rect = T_world_cam · T_cam_rect`` with ``T_cam_rect`` the inverse of
the rectifier's rotation R1; ground-truth depth and labels are remapped to the rectified grid
by the rectifier. Map scores (`inference.fusion.evaluate`) need a simulated session (the
knee phantom of the recorded look and seed) and its true poses.

Sessions run in parallel processes (``jobs``); every check that can fail before the work
(sessions readable, the sources' inputs present, the output folder) is made first.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import queue
import resource
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from inference.fusion.chunks import ChunkPolicy
from inference.fusion.errors import FusionOutputExistsError, FusionUsageError
from inference.fusion.run_record import (
    CHUNK_PATTERNS,
    RunRecord,
    WrittenChunk,
    score_chunks,
    timing_stats,
    write_chunk,
)
from inference.fusion.sources import DEPTH_SOURCES, POSE_SOURCES
from inference.fusion.types import ChunkMap, RectifiedFrame
from inference.fusion.volume import VolumeConfig

COLOURS = ("class", "image")
FIGURES_JSON = "figures.json"
TRAJECTORY_PNG = "trajectory.png"
# What a run writes into a session's output folder: the only files --force replaces.
OUTPUT_PATTERNS = (*CHUNK_PATTERNS, TRAJECTORY_PNG, FIGURES_JSON)

Progress = Callable[[int], None]


@dataclass(frozen=True)
class FuseConfig:
    """One run: the `pose` and `depth` sources (names in `POSE_SOURCES`, `DEPTH_SOURCES`), the
    volume and the chunking, the PLY and picture `colour` ("class" or "image"), whether to
    `evaluate` simulated sessions, Open3D/OpenCV `threads` per session and `view_px`, the
    size of each rendered view."""

    pose: str = "gt"
    depth: str = "gt"
    volume: VolumeConfig = field(default_factory=VolumeConfig)
    policy: ChunkPolicy = field(default_factory=ChunkPolicy)
    colour: str = "class"
    evaluate: bool = True
    threads: int = 1
    view_px: int = 320

    def __post_init__(self) -> None:
        for name, choices in (("pose", POSE_SOURCES), ("depth", DEPTH_SOURCES),
                              ("colour", COLOURS)):  # fmt: skip
            if getattr(self, name) not in choices:
                raise FusionUsageError(f"FuseConfig.{name} must be one of {sorted(choices)}, "
                                       f"got {getattr(self, name)!r}")  # fmt: skip
        if self.threads < 1 or self.view_px < 16:
            raise FusionUsageError(f"FuseConfig needs threads >= 1 and view_px >= 16, got "
                                   f"{self.threads} and {self.view_px}")  # fmt: skip

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# -- reading ------------------------------------------------------------------------------------
def rectified_frames(session: Any, rectifier: Any) -> Iterator[RectifiedFrame]:
    """The frames of a `capture.dataset.Session` rectified by `rectifier` (a
    `capture.calib_files.StereoRectifier`), with the tracker pose, and ground truth where the
    session has it, all in the rectified left camera (see the module docstring)."""
    T_cam_rect = np.eye(4)
    T_cam_rect[:3, :3] = np.asarray(rectifier.R1).T
    for row in range(len(session)):
        left, right = rectifier.apply(*session.images(row))
        depth, labels = session.gt_depth_mm(row), session.gt_labels(row)
        yield RectifiedFrame(
            t_ns=int(session.t_ns[row]), index=int(session.frames[row].index),
            left=np.ascontiguousarray(left[..., ::-1]),
            right=np.ascontiguousarray(right[..., ::-1]),
            K=np.asarray(rectifier.K, np.float64), baseline_mm=float(rectifier.baseline_mm),
            T_world_cam=session.T_world_cam[row] @ T_cam_rect if session.has_pose[row] else None,
            depth_mm=None if depth is None else rectifier.depth(depth),
            labels=None if labels is None else rectifier.labels(labels),
            T_world_cam_true=(session.T_world_cam_gt[row] @ T_cam_rect
                              if session.has_pose_gt[row] else None),
        )  # fmt: skip


def open_session(path: Path, config: FuseConfig) -> Any:
    """The session at `path`, checked against what the run's sources need; errors name the
    session and what is missing."""
    from capture.dataset import Session
    from capture.errors import CaptureError

    if not path.is_dir():
        raise FusionUsageError(f"{path}: no such session folder")
    try:
        session = Session(path)
    except CaptureError as exc:
        raise FusionUsageError(f"{path}: {exc}") from exc
    if DEPTH_SOURCES[config.depth].needs_truth and session.manifest.gt is None:
        raise FusionUsageError(f"{path}: no ground truth (gt/) for --depth {config.depth}; "
                               "a simulated session has it")  # fmt: skip
    if POSE_SOURCES[config.pose].needs_truth and not session.has_pose_gt.any():
        raise FusionUsageError(f"{path}: no true poses (gt/poses.tum) for --pose {config.pose}")
    return session


def simulated_truth(session: Any) -> Any:
    """The `TruthSurface` of a simulated session (the knee phantom of its recorded look and
    seed), or None for a real one."""
    rig = session.manifest.devices.get("simulated_rig")
    if not isinstance(rig, dict):
        return None
    from hw.sim.phantom import knee_phantom
    from hw.sim.rig import RigConfig
    from inference.fusion.evaluate import TruthSurface

    phantom = knee_phantom(rig.get("look", RigConfig.look), int(rig.get("seed", RigConfig.seed)))
    return TruthSurface.from_meshes(phantom.meshes)


# -- one session --------------------------------------------------------------------------------
def fuse_session(path: str | Path, out_dir: str | Path, config: FuseConfig,
                 progress: Progress | None = None) -> dict[str, Any]:  # fmt: skip
    """Fuse one session into `out_dir` (created); its figures (also written as JSON).
    `progress` is called with the number of frames done since its last call."""
    import cv2
    import open3d as o3d

    from capture.calib_files import RemapRectifier
    from inference.fusion.chunks import ChunkFuser
    from inference.fusion.plots import plot_trajectory

    o3d.utility.set_max_threads(config.threads)
    cv2.setNumThreads(config.threads)
    started = time.perf_counter()
    path, out_dir = Path(path), Path(out_dir)
    session = open_session(path, config)
    rectifier = RemapRectifier(session.calibration())
    out_dir.mkdir(parents=True, exist_ok=True)
    depth_source, pose_source = DEPTH_SOURCES[config.depth](), POSE_SOURCES[config.pose]()
    fuser = ChunkFuser(config.volume, config.policy)
    record = RunRecord()
    for frame in rectified_frames(session, rectifier):
        prediction = depth_source.predict(frame)
        T_world_cam = pose_source.pose(frame, prediction)
        for chunk in fuser.add(frame, prediction, T_world_cam):
            record.chunks.append(_write_chunk(chunk, out_dir, config))
        record.add(frame, T_world_cam)
        if progress is not None:
            progress(1)
    last = fuser.finish()
    if last is not None:
        record.chunks.append(_write_chunk(last, out_dir, config))
    record.resolve(fuser.skipped)
    figures: dict[str, Any] = {
        "session": str(path), "out": str(out_dir), "frames": len(session),
        "fused": fuser.fused, "skipped": {k: len(v) for k, v in fuser.skipped.items()},
        "config": config.as_dict(),
        "chunks": [c.summary for c in record.chunks],
        "timing": {"integrate_ms": timing_stats(fuser.integrate_ms),
                   "extract_s": timing_stats(fuser.extract_s)},
        "evaluation": None,
    }  # fmt: skip
    if config.evaluate:
        figures["evaluation"] = _evaluate(session, record, rectifier, config)
    plot_trajectory(out_dir / TRAJECTORY_PNG, record.t_s(), record.positions(), record.status,
                    record.true_positions(), title=f"{path.name}: {len(record.chunks)} chunks, "
                    f"{fuser.fused}/{len(session)} frames fused")  # fmt: skip
    figures["timing"]["total_s"] = time.perf_counter() - started
    figures["memory"] = {
        "volume_mb": fuser.volume_bytes / 2**20,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    (out_dir / FIGURES_JSON).write_text(json.dumps(figures, indent=2) + "\n", encoding="utf-8")
    return figures


def _write_chunk(chunk: ChunkMap, out_dir: Path, config: FuseConfig) -> WrittenChunk:
    return write_chunk(chunk, out_dir, config.colour, config.view_px, config.volume.n_classes)


def _evaluate(session: Any, record: RunRecord, rectifier: Any,
              config: FuseConfig) -> dict[str, Any] | None:  # fmt: skip
    """Scores per chunk and over all chunks (`inference.fusion.run_record.score_chunks`);
    None (with the reason in the JSON) when they cannot be made."""
    truth = simulated_truth(session)
    if truth is None:
        return {"skipped": "not a simulated session"}
    return score_chunks(record, truth, rectifier.K, config.volume.depth_max_mm,
                        config.volume.voxel_mm)  # fmt: skip


# -- many sessions ------------------------------------------------------------------------------
def prepare_output(sessions: Sequence[Path], out: Path, force: bool) -> list[Path]:
    """Each session's output folder under `out`, after the checks of the module docstring:
    unique session names; no output folder inside or around an input; `out` empty unless
    `force`, and then only our own files (`OUTPUT_PATTERNS`) in the session folders are
    removed — never anything else, never an input."""
    names = [p.name for p in sessions]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise FusionUsageError(f"two sessions share the folder name {duplicates[0]!r}: their "
                               "maps would land in one output folder")  # fmt: skip
    targets = [out / name for name in names]
    for session in sessions:
        resolved = session.resolve()
        for target in targets:
            t = target.resolve()
            if t == resolved or resolved in t.parents or t in resolved.parents:
                raise FusionUsageError(f"--out {out}: output folder {target} overlaps the "
                                       f"session {session}")  # fmt: skip
    if out.exists() and not out.is_dir():
        raise FusionUsageError(f"--out {out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        if not force:
            raise FusionOutputExistsError(f"--out {out}: not empty (use --force to replace "
                                          "the maps of the same sessions)")  # fmt: skip
        for target in targets:
            for pattern in OUTPUT_PATTERNS if target.is_dir() else ():
                for stale in target.glob(pattern):
                    stale.unlink()
    return targets


def _fuse_in_worker(path: Path, out_dir: Path, config: FuseConfig,
                    updates: Any) -> dict[str, Any]:  # fmt: skip
    return _fuse_reporting(path, out_dir, config, lambda n: updates.put(n))


def _fuse_reporting(path: Path, out_dir: Path, config: FuseConfig,
                    progress: Progress) -> dict[str, Any]:  # fmt: skip
    """`fuse_session`, with the package errors turned into a figures entry ``error`` (one
    line naming the session)."""
    from capture.errors import CaptureError
    from inference.fusion.errors import FusionError

    try:
        return fuse_session(path, out_dir, config, progress)
    except (FusionError, CaptureError, OSError) as exc:
        message = str(exc) if str(path) in str(exc) else f"{path}: {exc}"
        return {"session": str(path), "error": message}


def fuse_sessions(sessions: Sequence[str | Path], out: str | Path, config: FuseConfig, *,
                  jobs: int = 1, force: bool = False,
                  progress_to: TextIO | None = None) -> dict[str, Any]:  # fmt: skip
    """Fuse every session (`jobs` at a time, each in its own process when jobs > 1) into
    `out`; every session's figures, also written to ``<out>/figures.json``. A session that
    fails gets an ``error`` entry; the others go on. A progress bar (frames) goes to
    `progress_to` (None: none)."""
    from tqdm import tqdm

    if jobs < 1:
        raise FusionUsageError(f"--jobs must be >= 1, got {jobs}")
    paths = [Path(s) for s in sessions]
    if not paths:
        raise FusionUsageError("no session given")
    total = sum(len(open_session(p, config)) for p in paths)
    out = Path(out)
    targets = prepare_output(paths, out, force)
    out.mkdir(parents=True, exist_ok=True)
    results: dict[Path, dict[str, Any]] = {}
    with tqdm(total=total, unit="frame", desc="fuse", file=progress_to,
              disable=progress_to is None, dynamic_ncols=True) as bar:  # fmt: skip
        if jobs == 1 or len(paths) == 1:
            for path, target in zip(paths, targets, strict=True):
                results[path] = _fuse_reporting(path, target, config, bar.update)
        else:
            context = multiprocessing.get_context("spawn")  # no forked Open3D/OpenMP state
            with (
                context.Manager() as manager,
                ProcessPoolExecutor(min(jobs, len(paths)), mp_context=context) as pool,
            ):
                updates = manager.Queue()
                futures = {pool.submit(_fuse_in_worker, p, t, config, updates): p
                           for p, t in zip(paths, targets, strict=True)}  # fmt: skip
                pending = set(futures)
                while pending:
                    done, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
                    _drain(updates, bar)
                    for future in done:
                        results[futures[future]] = future.result()
                _drain(updates, bar)
    summary = {"out": str(out), "config": config.as_dict(),
               "sessions": [results[p] for p in paths]}  # fmt: skip
    (out / FIGURES_JSON).write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    return summary


def _drain(updates: Any, bar: Any) -> None:
    while True:
        try:
            bar.update(updates.get_nowait())
        except queue.Empty:
            return
