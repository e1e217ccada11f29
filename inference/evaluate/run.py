"""`arthromap evaluate`: trained checkpoints scored on recorded simulated sessions against
their ground truth (true depth, labels and camera poses, never the noisy tracker).

Per session, with a depth+pose checkpoint: depth metrics on every frame with true depth, posed
by the tracker or not (`frames.TruthFrames`; metric, no median scaling:
`metrics.DepthAccumulator`), of the net's depth and of it refined by stereo as the runtime
refines it (``depth_refined``, `inference.runtime.depth_refine`); the pose net's relative
motions over pairs `stride` frames apart (the training stride) chained into a trajectory of the
rectified left camera, scored by ATE after SE(3) alignment over the whole sequence and per chunk
of `chunk` frames, and RPE, beside the RPE of assuming no motion (``rpe_no_motion``); the same
motions refined photometrically through the depth net's depth of each pair's first frame
(`inference.runtime.pose_refine`, as the runtime refines them), scored alike (``pose_refined``,
with how many refinements were kept); the tracker's own poses scored the same way for scale; the
self-supervised losses on the test pairs (photometric, translation, angle, as during training).
A checkpoint whose depth net was never trained (a pose stage from scratch) gets its pose net's
figures alone. With a segmentation checkpoint: per-class IoU, mIoU and the confusion matrix
over every frame with true labels (of the probabilities averaged over each image and its
mirror image with `seg_flip_average`, and their upside-down images with `seg_flip_vertical`).
Writes ``figures.json``, TUM files of the estimated, tracked and true trajectories (evo reads
them) and PNGs. A session that a checkpoint was trained or validated on (same checksum,
`inference.evaluate.held_out`) is scored all the same, under a loud warning, and marked so in
the figures.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import torch

from hw.classes import CLASS_NAMES
from inference.errors import InferenceDataError, InferenceUsageError
from inference.evaluate.frames import TruthFrames
from inference.evaluate.held_out import seen_sessions, warn

BATCH = 8


def _batches(n: int) -> list[range]:
    return [range(i, min(n, i + BATCH)) for i in range(0, n, BATCH)]


def open_for_evaluation(session_path: Path) -> tuple[Any, TruthFrames]:
    """The session at `session_path` (`capture.dataset.Session`) and its frames with true depth
    or labels (`TruthFrames`: every such frame, posed by the tracker or not); an
    `InferenceDataError` when it has no true poses (not simulated) or no frame with truth."""
    from capture.dataset import Session

    session = Session(session_path)
    if not session.has_pose_gt.any():
        raise InferenceDataError(
            f"{session_path}: no true camera poses (gt/poses.tum); "
            "evaluate needs a simulated session"
        )
    frames = TruthFrames(session)
    if len(frames) == 0:
        raise InferenceDataError(f"{session_path}: no frames with true depth or labels (gt/)")
    return session, frames


def evaluate_session(
    session: Any, frames: TruthFrames, out: Path, *, depth_pose: tuple | None,
    seg: tuple | None, chunk: int, seg_flip_average: bool = False,
    seg_flip_vertical: bool = False,
) -> dict[str, Any]:  # fmt: skip
    """Figures of one session and its `frames` (`open_for_evaluation`, see module); files go to
    ``out/<session name>/``. `seg_flip_average`: the labels of the probabilities averaged
    over each image and its mirror image, as a model exported with it gives them;
    `seg_flip_vertical`: over their upside-down images too."""
    from inference.evaluate import plots
    from inference.evaluate.metrics import DepthAccumulator, SegAccumulator
    from inference.nets.segnet import class_probabilities
    from inference.runtime.depth_refine import StereoRefiner
    from inference.train.checkpoint import depth_net_trained
    from inference.train.data import to_tensor

    folder = out / session.name
    folder.mkdir(parents=True, exist_ok=False)
    figures: dict[str, Any] = {"session": str(session.path), "frames": len(session)}
    examples: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    state, depth_net, pose_net = (None, None, None) if depth_pose is None else depth_pose
    if state is not None and not depth_net_trained(state):
        # a pose stage from scratch: its depth net is not for use
        figures["pose"], _ = _pose_figures(session, None, pose_net, state, folder, chunk)
    elif state is not None:
        rect = state["rectified"]
        stereo = StereoRefiner(float(rect["K"][0][0]), float(rect["baseline_mm"]))
        acc, acc_refined = DepthAccumulator(), DepthAccumulator()
        with torch.no_grad():
            for k, batch in enumerate(_batches(len(frames))):
                samples = [frames[i] for i in batch]
                rgb = torch.stack([to_tensor(s.left_rgb) for s in samples])
                if depth_net.eyes == 2:
                    right = torch.stack([to_tensor(s.right_rgb) for s in samples])
                    rgb = torch.cat([rgb, right], 1)
                depth = depth_net(rgb)[0][:, 0].numpy()
                for s, d in zip(samples, depth, strict=True):
                    if s.depth_mm is not None:
                        acc.update(d, s.depth_mm)
                        refined = stereo.refine(s.left_rgb, s.right_rgb, d).depth_mm
                        acc_refined.update(refined, s.depth_mm)
                if k % 5 == 0 and len(examples) < 3 and samples[0].depth_mm is not None:
                    examples.append((samples[0].left_rgb, depth[0], samples[0].depth_mm))
        figures["depth"], figures["depth_refined"] = acc.result(), acc_refined.result()
        if examples:
            plots.plot_depth_examples(*map(list, zip(*examples, strict=True)), folder / "depth.png")
        figures["pose"], figures["pose_refined"] = _pose_figures(
            session, depth_net, pose_net, state, folder, chunk
        )
        figures["losses"] = _loss_figures(session, depth_net, pose_net, state)
    if seg is not None:
        _, seg_net = seg
        acc = SegAccumulator(len(CLASS_NAMES))
        with torch.no_grad():
            for batch in _batches(len(frames)):
                samples = [frames[i] for i in batch]
                rgb = torch.stack([to_tensor(s.left_rgb) for s in samples])
                probs = class_probabilities(seg_net, rgb, flip_average=seg_flip_average,
                                            flip_vertical=seg_flip_vertical)  # fmt: skip
                labels = probs.argmax(1).numpy().astype(np.uint8)
                for s, p in zip(samples, labels, strict=True):
                    if s.labels is not None:
                        acc.update(p, s.labels)
        figures["seg"] = {**acc.result(), "frames": frames.label_frames}
        plots.plot_confusion(
            np.asarray(figures["seg"]["confusion"]), CLASS_NAMES, folder / "confusion.png"
        )
    return figures


def _pose_figures(
    session: Any,
    depth_net: torch.nn.Module | None,
    pose_net: torch.nn.Module,
    state: dict[str, Any],
    folder: Path,
    chunk: int,
) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """(the pose net's figures, those of its motions refined through `depth_net`'s depth, or
    None without a depth net), see module."""
    from capture.dataset import StereoPairDataset
    from inference.evaluate import plots, trajectory
    from inference.runtime.pose_refine import PoseRefiner
    from inference.train.data import to_tensor

    stride = int(state["config"]["stride"])
    keep = trajectory.chained_keys(session.has_pose_gt, stride)
    if len(keep) < 3:
        raise InferenceDataError(f"{session.path}: too few frames with true poses to chain")
    pairs = StereoPairDataset(
        [session], stride=stride, pairs=[(0, a, a + stride) for a in keep[:-1]]
    )
    T_cam_rect = pairs.rectifier(0).T_cam_rect  # T_world_rect = T_world_cam @ T_cam_rect
    rect = state["rectified"]
    refiner = PoseRefiner(np.asarray(rect["K"]), float(rect["baseline_mm"]))
    X, X_refined, kept = [], [], 0
    with torch.no_grad():
        for batch in _batches(len(pairs)):
            samples = [pairs[i] for i in batch]
            left_a = [np.ascontiguousarray(s.left_t[..., ::-1]) for s in samples]
            left_b = [np.ascontiguousarray(s.left_t1[..., ::-1]) for s in samples]
            a = torch.stack([to_tensor(x) for x in left_a])
            b = torch.stack([to_tensor(x) for x in left_b])
            motions = pose_net(a, b)[1].double().numpy()
            X.append(motions)
            if depth_net is None:
                continue
            if depth_net.eyes == 2:
                a = torch.cat(
                    [a, torch.stack([to_tensor(s.right_t[..., ::-1]) for s in samples])], 1
                )
            depths = depth_net(a)[0][:, 0].numpy()
            for k, T in enumerate(motions):
                refinement = refiner.refine(left_a[k], left_b[k], depths[k], T)
                X_refined.append(refinement.T_a_b)
                kept += refinement.accepted
    T_gt = session.T_world_cam_gt[keep] @ T_cam_rect
    T_est = trajectory.chain_relative(np.concatenate(X), T_gt[0])
    T_tracker = session.T_world_cam[keep] @ T_cam_rect  # NaN rows stay NaN
    t_ns = session.t_ns[keep]
    t_s = (t_ns - t_ns[0]) / 1e9
    trajectory.write_tum(folder / "estimated.tum", t_ns, T_est)
    trajectory.write_tum(folder / "truth.tum", t_ns, T_gt)
    plots.plot_trajectory_axes(t_s, T_est, T_gt, folder / "trajectory.png")
    figures = _chain_figures(T_est, T_gt, stride, chunk)
    refined = None
    if X_refined:
        T_refined = trajectory.chain_relative(np.stack(X_refined), T_gt[0])
        trajectory.write_tum(folder / "refined.tum", t_ns, T_refined)
        plots.plot_trajectory_axes(t_s, T_refined, T_gt, folder / "trajectory_refined.png")
        refined = {**_chain_figures(T_refined, T_gt, stride, chunk), "kept": kept,
                   "pairs": len(pairs)}  # fmt: skip
    tracked = ~np.isnan(T_tracker[:, 0, 0])
    if tracked.sum() >= 3:
        trajectory.write_tum(folder / "tracker.tum", t_ns[tracked], T_tracker[tracked])
        figures["tracker_ate"] = trajectory.ate(T_tracker[tracked], T_gt[tracked])
    return figures, refined


def _chain_figures(T_est: np.ndarray, T_gt: np.ndarray, stride: int, chunk: int) -> dict[str, Any]:
    """ATE (whole and per chunk of `chunk` frames) and RPE of the chained poses `T_est` (N, 4, 4)
    against `T_gt`, `stride` frames apart, and the RPE of assuming no motion."""
    from inference.evaluate import trajectory

    per_chunk = max(2, chunk // stride)
    return {
        "stride": stride,
        "poses": len(T_est),
        "ate": trajectory.ate(T_est, T_gt),
        "ate_per_chunk": trajectory.chunked_ate(
            T_est, T_gt, per_chunk, min_chunk=min(10, per_chunk)
        ),
        "rpe": trajectory.rpe(T_est, T_gt),
        "rpe_no_motion": trajectory.rpe(np.repeat(T_gt[:1], len(T_gt), axis=0), T_gt),
    }


def _loss_figures(
    session: Any, depth_net: torch.nn.Module, pose_net: torch.nn.Module, state: dict[str, Any]
) -> dict[str, float]:
    """The training losses on this session's pairs (stereo sources included, whatever the
    variant, so that every variant is judged on the same photometric figure)."""
    from capture.dataset import StereoPairDataset
    from inference.train.data import DepthPoseData
    from inference.train.depth_pose import DepthPoseConfig, DepthPoseObjective

    config = DepthPoseConfig.from_dict(
        {**state["config"], "encoder_weights": None, "stereo": True, "jitter_p": 0.0}
    )
    data = DepthPoseData(
        StereoPairDataset([session], stride=config.stride),
        pose_filter_s=config.pose_filter_s,
        stereo=True,
    )
    objective = DepthPoseObjective(depth_net, pose_net, config).eval()
    sums: dict[str, float] = {}
    with torch.no_grad():
        for batch in _batches(len(data)):
            losses = objective(torch.utils.data.default_collate([data[i] for i in batch]), 0)
            for k, v in losses.items():
                sums[k] = sums.get(k, 0.0) + float(v) * len(batch)
    return {k: v / len(data) for k, v in sums.items()}


def evaluate(
    sessions: Sequence[Path],
    out: Path,
    *,
    depth_pose_ckpt: Path | None,
    seg_ckpt: Path | None,
    chunk: int = 100,
    seg_flip_average: bool = False,
    seg_flip_vertical: bool = False,
    log: TextIO | None = None,
) -> dict[str, Any]:
    """Score the checkpoints on every session; writes ``out/figures.json`` and per-session
    folders. `out` must be absent or empty; it is checked first, and made only once the
    checkpoints and every session have been read. A session a checkpoint was trained or
    validated on gets a warning on `log` (before and after the work) and its ``seen_by``
    (`held_out.SeenSession.as_dict`) in the figures."""
    from inference.train.checkpoint import load_depth_pose, load_seg
    from inference.train.run import check_new_run, prepare_new, write_json

    log = sys.stderr if log is None else log

    if depth_pose_ckpt is None and seg_ckpt is None:
        raise InferenceUsageError("give --depth-pose CHECKPOINT and/or --seg CHECKPOINT")
    if chunk < 2:
        raise InferenceUsageError(f"--chunk must be >= 2 frames, got {chunk}")
    if seg_flip_average and seg_ckpt is None:
        raise InferenceUsageError("--seg-flip-average needs --seg CHECKPOINT")
    if seg_flip_vertical and not seg_flip_average:
        raise InferenceUsageError("--seg-flip-vertical needs --seg-flip-average")
    check_new_run(out)
    depth_pose = None if depth_pose_ckpt is None else load_depth_pose(depth_pose_ckpt)
    seg = None if seg_ckpt is None else load_seg(seg_ckpt)
    opened = [open_for_evaluation(Path(path)) for path in sessions]
    loaded = ((depth_pose_ckpt, depth_pose), (seg_ckpt, seg))
    states = {path: nets[0] for path, nets in loaded if nets is not None}
    seen = seen_sessions([session.path for session, _ in opened], states)
    warn(seen, log)
    prepare_new(out)
    result: dict[str, Any] = {
        "depth_pose_checkpoint": None if depth_pose_ckpt is None else str(depth_pose_ckpt),
        "seg_checkpoint": None if seg_ckpt is None else str(seg_ckpt),
        "seg_flip_average": seg_flip_average,
        "seg_flip_vertical": seg_flip_vertical,
        "scored_on_seen_data": bool(seen),
        "sessions": [],
    }
    for session, frames in opened:
        print(f"evaluating {session.path} ...", file=log, flush=True)
        figures = evaluate_session(
            session, frames, out, depth_pose=depth_pose, seg=seg, chunk=chunk,
            seg_flip_average=seg_flip_average, seg_flip_vertical=seg_flip_vertical,
        )  # fmt: skip
        figures["seen_by"] = [s.as_dict() for s in seen if s.path == session.path]
        result["sessions"].append(figures)
    warn(seen, log)  # again, after the progress lines, beside the figures
    write_json(out / "figures.json", result)
    return result
