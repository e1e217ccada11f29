"""Offline fusion of recorded sessions (`arthromap fuse`): each session's frames, rectified,
through a depth/label source and a pose source (`inference.fusion.sources`) into chunked
semantic maps, written with pictures, a trajectory figure and the figures as JSON.

Output, per session, in ``<out>/<session folder name>/``::

    chunk_NNN_mesh.ply     the chunk's labelled mesh (inference.fusion.ply)
    chunk_NNN_points.ply   the same surface as a labelled point cloud
    chunk_NNN.png          the mesh from a few viewpoints (inference.fusion.render)
    trajectory.png         camera centres by chunk, skipped frames by reason, bridged frames
    stereo_agreement.png   the fused depth against classical stereo (inference.fusion.
                           stereo_agreement): the figure a session without truth has
    figures.json           counts, timings, memory, stereo agreement, and for simulated
                           sessions with truth the map scores and the trajectory error

and ``<out>/figures.json`` with every session's figures. The frames of a session are read in
order; the session's own poses are the *raw* left camera's, the maps are fused in the
*rectified* one: ``T_world_rect = T_world_cam · T_cam_rect`` with ``T_cam_rect`` the inverse of
the rectifier's rotation R1; ground-truth depth and labels are remapped to the rectified grid
by the rectifier. Map scores (`inference.fusion.evaluate`) need a simulated session (the
knee phantom of the recorded look and seed) and its true poses.

Sessions run in parallel processes (``jobs``); every check that can fail before the work
(sessions readable, the sources' inputs present, the output folder) is made first.

Within a session, inference and fusion overlap as in the live pipeline: a thread reads,
rectifies and runs the depth and pose sources (the networks: onnxruntime releases the
interpreter lock), and hands the posed frames through a bounded queue (`FuseConfig.queue_frames`)
to the fusion, which runs in the calling thread (Open3D's integrate, the evidence update, the
chunk files). A failure on either side stops the other and is raised; every frame that reached
the fusion is accounted for (fused, or skipped by reason).

Trajectory error: with true poses, and poses that are not the truth, the poses used (every frame
with one, skipped or not) are scored per 100 frames (`inference.evaluate.trajectory.
chunked_ate`), beside the same figure for no motion at all (every frame at the first pose).
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import queue
import resource
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from inference.fusion.chunks import ChunkPolicy
from inference.fusion.depth_gate import DepthGate, GatedFusion
from inference.fusion.errors import FusionOutputExistsError, FusionUsageError
from inference.fusion.run_record import (
    CHUNK_PATTERNS,
    RunRecord,
    WrittenChunk,
    score_chunks,
    timing_stats,
    write_chunk,
)
from inference.fusion.sources import (
    DEFAULT_BRIDGE_FRAMES,
    DEPTH_SOURCES,
    POSE_SOURCES,
    Context,
    Posed,
)
from inference.fusion.types import ChunkMap, RectifiedFrame
from inference.fusion.volume import VolumeConfig

COLOURS = ("class", "image")
FIGURES_JSON = "figures.json"
TRAJECTORY_PNG = "trajectory.png"
STEREO_PNG = "stereo_agreement.png"
# What a run writes into a session's output folder: the only files --force replaces.
OUTPUT_PATTERNS = (*CHUNK_PATTERNS, TRAJECTORY_PNG, STEREO_PNG, FIGURES_JSON)
ATE_CHUNK_FRAMES = 100

Progress = Callable[[int], None]


@dataclass(frozen=True)
class FuseConfig(GatedFusion):
    """One run: the `pose` and `depth` sources (names in `POSE_SOURCES`, `DEPTH_SOURCES`), the
    `models` folder of the networks (None: the shipped `models/`) and `bridge_frames` (the
    longest tracking gap ``hybrid`` bridges), `refine_pose` and `refine_depth` (the pose net's
    motions refined photometrically, the depth by stereo: `inference.runtime`), the volume, the
    `gate` of network depth (`inference.fusion.depth_gate`; None: none) and the chunking, the
    PLY and picture `colour` ("class" or "image"), whether to `evaluate` simulated sessions,
    Open3D, OpenCV and onnxruntime `threads` per session, `view_px` (the size of each rendered
    view), `stereo_every` (the stereo agreement compares every n-th frame) and `queue_frames`
    (the frames posed ahead of the fusion). The volume keeps the image colour only for maps
    shown in it (``colour="image"``; `volume.image_colour` is set so): class-coloured maps are
    the same without it, and cheaper (`inference.fusion.volume`)."""

    pose: str = "tracker"
    depth: str = "network"
    models: str | None = None
    bridge_frames: int = DEFAULT_BRIDGE_FRAMES
    refine_pose: bool = True
    refine_depth: bool = True
    volume: VolumeConfig = field(default_factory=VolumeConfig)
    gate: DepthGate | None = field(default_factory=DepthGate)
    policy: ChunkPolicy = field(default_factory=ChunkPolicy)
    colour: str = "class"
    evaluate: bool = True
    threads: int = 1
    view_px: int = 320
    stereo_every: int = 5
    queue_frames: int = 8

    def __post_init__(self) -> None:
        for name, choices in (("pose", POSE_SOURCES), ("depth", DEPTH_SOURCES),
                              ("colour", COLOURS)):  # fmt: skip
            if getattr(self, name) not in choices:
                raise FusionUsageError(f"FuseConfig.{name} must be one of {sorted(choices)}, "
                                       f"got {getattr(self, name)!r}")  # fmt: skip
        if self.threads < 1 or self.view_px < 16:
            raise FusionUsageError(f"FuseConfig needs threads >= 1 and view_px >= 16, got "
                                   f"{self.threads} and {self.view_px}")  # fmt: skip
        for name in ("bridge_frames", "stereo_every", "queue_frames"):
            least = 0 if name == "bridge_frames" else 1
            if getattr(self, name) < least:
                raise FusionUsageError(f"FuseConfig.{name} must be >= {least}, got "
                                       f"{getattr(self, name)}")  # fmt: skip
        image = self.colour == "image"
        if self.volume.image_colour != image:
            object.__setattr__(self, "volume", dataclasses.replace(self.volume, image_colour=image))

    @property
    def needs_nets(self) -> bool:
        return DEPTH_SOURCES[self.depth].needs_nets or POSE_SOURCES[self.pose].needs_nets

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# -- reading ------------------------------------------------------------------------------------
def rectified_frames(session: Any, rectifier: Any,
                     right_every: int = 1) -> Iterator[RectifiedFrame]:  # fmt: skip
    """The frames of a `capture.dataset.Session` rectified by `rectifier` (a
    `capture.calib_files.StereoRectifier`), with the tracker pose, and ground truth where the
    session has it, all in the rectified left camera (see the module docstring). The right eye
    is read and rectified for every `right_every`-th frame from the first (the frames the stereo
    agreement compares), None on the others: the nets and the fusion read the left eye alone,
    and a PNG eye costs ~7 ms to decode here."""
    if right_every < 1:
        raise FusionUsageError(f"rectified_frames: right_every must be >= 1, got {right_every}")
    T_cam_rect = rectifier.T_cam_rect
    for row in range(len(session)):
        if row % right_every:
            left, right = rectifier.apply_eye("left", session.image(row, "left")), None
        else:
            left, right = rectifier.apply(*session.images(row))
        depth, labels = session.gt_depth_mm(row), session.gt_labels(row)
        yield RectifiedFrame(
            t_ns=int(session.t_ns[row]), index=int(session.frames[row].index),
            left=np.ascontiguousarray(left[..., ::-1]),
            right=None if right is None else np.ascontiguousarray(right[..., ::-1]),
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
    from inference.fusion.stereo_agreement import StereoAgreement

    o3d.utility.set_max_threads(config.threads)
    cv2.setNumThreads(config.threads)
    started = time.perf_counter()
    path, out_dir = Path(path), Path(out_dir)
    session = open_session(path, config)
    rectifier = RemapRectifier(session.calibration())
    config = config.gate_for_camera(float(rectifier.K[0, 0]), float(rectifier.baseline_mm))
    context = Context(_nets(config, rectifier), config.bridge_frames)
    depth_source = DEPTH_SOURCES[config.depth](context)
    pose_source = POSE_SOURCES[config.pose](context)
    agreement = StereoAgreement(config.stereo_every)
    out_dir.mkdir(parents=True, exist_ok=True)
    fuser = ChunkFuser(config.fusion_volume, config.policy, config.fusion_gate)
    record = RunRecord()

    def posed_frames() -> Iterator[Posed]:
        right_every = 1 if depth_source.needs_right else config.stereo_every
        for frame in rectified_frames(session, rectifier, right_every=right_every):
            prediction = depth_source.predict(frame)
            agreement.add(frame, prediction)
            yield from pose_source.push(frame, prediction)
        yield from pose_source.flush()

    for frame, prediction, T_world_cam in overlapped(posed_frames(), config.queue_frames):
        for chunk in fuser.add(frame, prediction, T_world_cam):
            record.chunks.append(_write_chunk(chunk, out_dir, config))
        record.add(frame, T_world_cam)
        if progress is not None:
            progress(1)
    last = fuser.finish()
    if last is not None:
        record.chunks.append(_write_chunk(last, out_dir, config))
    fusing_s = time.perf_counter() - started
    record.resolve(fuser.skipped)
    figures: dict[str, Any] = {
        "session": str(path), "out": str(out_dir), "frames": len(session),
        "fused": fuser.fused, "skipped": {k: len(v) for k, v in fuser.skipped.items()},
        "bridged": len(pose_source.bridged),
        "config": config.as_dict(),
        "models": None if context.nets is None else {
            **{k: str(getattr(context.nets, k).source) for k in ("depth", "seg", "pose")},
            "pose_refined": [context.nets.refined, context.nets.refinements]},
        "chunks": [c.summary for c in record.chunks],
        "stereo_agreement": agreement.result(),
        "trajectory_error": _trajectory_error(record, config),
        "timing": {"integrate_ms": timing_stats(fuser.integrate_ms),
                   "extract_s": timing_stats(fuser.extract_s), "fusing_s": fusing_s,
                   "frames_per_s": len(record.index) / fusing_s if fusing_s > 0 else 0.0},
        "evaluation": None,
    }  # fmt: skip
    if config.evaluate:
        figures["evaluation"] = _evaluate(session, record, rectifier, config)
    title = f"{path.name}: {len(record.chunks)} chunks, {fuser.fused}/{len(session)} frames fused"
    bridged = set(pose_source.bridged)
    plot_trajectory(out_dir / TRAJECTORY_PNG, record.t_s(), record.positions(), record.status,
                    record.true_positions(), title=title,
                    bridged=[i in bridged for i in record.index])  # fmt: skip
    agreement.plot(out_dir / STEREO_PNG, title=f"{path.name} (--depth {config.depth})",
                   test_name=config.depth)  # fmt: skip
    figures["timing"]["total_s"] = time.perf_counter() - started
    figures["memory"] = {
        "volume_mb": fuser.volume_bytes / 2**20,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    (out_dir / FIGURES_JSON).write_text(json.dumps(figures, indent=2) + "\n", encoding="utf-8")
    return figures


def _nets(config: FuseConfig, rectifier: Any) -> Any:
    """The run's `FrameNets` (checked against the session's rectified camera), or None when no
    source needs them."""
    if not config.needs_nets:
        return None
    from inference.fusion.network import SHIPPED_MODELS, load_nets

    folder = SHIPPED_MODELS if config.models is None else Path(config.models)
    return load_nets(folder, threads=config.threads, K=rectifier.K,
                     baseline_mm=rectifier.baseline_mm, refine_pose=config.refine_pose,
                     refine_depth=config.refine_depth)  # fmt: skip


_END = object()


class _Failed:
    def __init__(self, error: BaseException) -> None:
        self.error = error


def overlapped(items: Iterator[Posed], queue_frames: int) -> Iterator[Posed]:
    """`items`, produced in a thread of their own at most `queue_frames` ahead of the caller's
    loop. An error in the producer is raised in the caller; when the caller stops early (an
    error in its loop, or it closes the generator), the producer stops at its next item."""
    handoff: queue.Queue[Any] = queue.Queue(maxsize=queue_frames)
    stop = threading.Event()

    def put(item: Any) -> bool:
        while not stop.is_set():
            try:
                handoff.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for item in items:
                if not put(item):
                    return
        except BaseException as exc:  # handed to the caller, raised there
            put(_Failed(exc))
            return
        put(_END)

    producer = threading.Thread(target=produce, name="fuse-infer")
    producer.start()
    try:
        while True:
            item = handoff.get()
            if item is _END:
                return
            if isinstance(item, _Failed):
                raise item.error
            yield item
    finally:
        stop.set()
        producer.join()


def _trajectory_error(record: RunRecord, config: FuseConfig) -> dict[str, Any] | None:
    """ATE per `ATE_CHUNK_FRAMES` frames of the poses used against the true ones, and of no
    motion (see the module docstring); None without true poses or with `--pose gt`."""
    from inference.errors import InferenceUsageError
    from inference.evaluate.trajectory import chunked_ate

    if config.pose == "gt":
        return None
    T_true = np.array(record.T_true).reshape(-1, 4, 4)
    used = np.array([np.isfinite(c).all() for c in record.centre], bool)
    rows = np.flatnonzero(used & np.isfinite(T_true[:, 0, 0]))
    if not len(rows):
        return None
    poses = np.array([record.T_used[i] for i in rows])
    still = np.repeat(poses[:1], len(rows), axis=0)
    try:
        moving = chunked_ate(poses, T_true[rows], chunk=ATE_CHUNK_FRAMES)
        none = chunked_ate(still, T_true[rows], chunk=ATE_CHUNK_FRAMES)
    except InferenceUsageError as exc:  # too few frames
        return {"skipped": str(exc)}
    return {
        "frames": len(rows), "chunk_frames": ATE_CHUNK_FRAMES,
        "ate_mm": moving["mean_rmse_mm"], "drift_mm": moving["mean_drift_mm"],
        "no_motion_ate_mm": none["mean_rmse_mm"], "no_motion_drift_mm": none["mean_drift_mm"],
        "per_chunk": {k: moving[k] for k in ("start", "length", "rmse_mm", "drift_mm")},
    }  # fmt: skip


def _write_chunk(chunk: ChunkMap, out_dir: Path, config: FuseConfig) -> WrittenChunk:
    return write_chunk(chunk, out_dir, config.colour, config.view_px, config.volume.n_classes)


def _evaluate(session: Any, record: RunRecord, rectifier: Any,
              config: FuseConfig) -> dict[str, Any] | None:  # fmt: skip
    """Scores per chunk and over all chunks (`inference.fusion.run_record.score_chunks`);
    None (with the reason in the JSON) when they cannot be made."""
    truth = simulated_truth(session)
    if truth is None:
        return {"skipped": "not a simulated session"}
    volume = config.fusion_volume
    return score_chunks(record, truth, rectifier.K, volume.depth_max_mm, volume.voxel_mm)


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
    from inference.errors import InferenceError

    try:
        return fuse_session(path, out_dir, config, progress)
    except (InferenceError, CaptureError, OSError) as exc:  # fusion's, the runtime's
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
    if config.needs_nets:
        from inference.fusion.network import SHIPPED_MODELS, model_files

        model_files(SHIPPED_MODELS if config.models is None else config.models)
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
