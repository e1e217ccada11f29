"""Training data: recorded sessions (through `capture.dataset`) as torch tensors in memory.

Every frame a split needs is read, rectified to 256² and converted to RGB once, and kept as
uint8 (0.4 MB a stereo frame); epochs then cost no I/O. Images reach the nets as RGB floats in
[0, 1] (the nets normalise inside their graphs).

Pose targets. The tracker's poses carry Aurora-like noise (~0.5 mm, ~0.3°), while neighbouring
frames of a slow sweep are 0.1–0.3 mm apart: the raw relative motion between them is mostly
noise. So the supervised targets come from the trajectory *smoothed in time*
(`smooth_trajectory`: local quadratic regression over a Gaussian window of `pose_filter_s`
seconds, on positions and rotations), taken at frame pairs `stride` frames apart, where motion
dominates what noise is left. The filter
assumes the camera moves smoothly over that window (a surgeon's hand at 25 fps does); its
residual error is measured against truth by `target_error` and printed before training.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from capture.dataset import Session, StereoPairDataset, relative_motion
from inference.errors import InferenceDataError, InferenceUsageError


def smooth_trajectory(t_ns: np.ndarray, T: np.ndarray, sigma_s: float) -> np.ndarray:
    """(N, 4, 4) poses smoothed by local quadratic regression in time, weighted by a Gaussian
    of `sigma_s` seconds (truncated at 3σ): positions, and rotations as rotation vectors
    relative to the pose being smoothed. A quadratic fit follows a turning or accelerating
    camera without the lag a plain moving average has (a Gaussian mean of 0.2 s shrinks the
    motion of a 25 mm/s sweep between frames three apart by a third). Rows that are NaN stay
    NaN and do not contribute; ``sigma_s = 0`` returns a copy."""
    out = np.array(T, dtype=np.float64, copy=True)
    if sigma_s <= 0:
        return out
    rows = np.flatnonzero(~np.isnan(T[:, 0, 0]))
    t = np.asarray(t_ns, np.int64)[rows]
    reach_ns = round(3 * sigma_s * 1e9)  # integer ns: the window is symmetric to the ns
    rotations = Rotation.from_matrix(T[rows, :3, :3])
    positions = T[rows, :3, 3]
    for j, (i, t_i) in enumerate(zip(rows, t, strict=True)):
        near = np.flatnonzero(np.abs(t - t_i) <= reach_ns)
        dt = (t[near] - t_i) / 1e9
        w = np.exp(-0.5 * (dt / sigma_s) ** 2)
        design = np.stack([np.ones_like(dt), dt, dt * dt], 1)
        if len(near) < 3 or np.linalg.matrix_rank(design) < 3:
            design = design[:, :1]  # too few neighbours for a quadratic: a weighted mean
        lhs = design.T @ (w[:, None] * design)
        rotvecs = (rotations[j].inv() * rotations[near]).as_rotvec()
        values = np.concatenate([positions[near], rotvecs], 1)
        coefficients = np.linalg.solve(lhs, design.T @ (w[:, None] * values))
        out[i, :3, 3] = coefficients[0, :3]
        out[i, :3, :3] = (rotations[j] * Rotation.from_rotvec(coefficients[0, 3:])).as_matrix()
    return out


def pose_vector(T: np.ndarray) -> np.ndarray:
    """``[α, β, γ, tx, ty, tz]`` (rad, mm) of a 4×4 motion: scipy's ``as_euler("xyz")``."""
    return np.concatenate([Rotation.from_matrix(T[:3, :3]).as_euler("xyz"), T[:3, 3]])


@dataclass(frozen=True)
class TargetAccuracy:
    """How far the supervision targets are from the truth (mm, deg RMS over pairs), with the
    mean true motion per pair for scale; None where a session has no true poses."""

    translation_mm: float
    rotation_deg: float
    motion_mm: float
    pairs: int


class FrameStore:
    """Rectified RGB frames (uint8, 256×256×3) a set of pairs uses: each pair's left frames
    at t and t+1, and the right frame at t when `eyes` has it; with `hints`, the classical
    stereo disparity of each left frame at t (`inference.stereo.sgbm`, float16 px, 0 = none),
    and with `truth`, its true depth (float16 mm, 0 = none) where the session has it and is
    not named in `no_truth`."""

    def __init__(
        self,
        pairs: StereoPairDataset,
        eyes: Sequence[str] = ("left", "right"),
        *,
        hints: bool = False,
        truth: bool = False,
        no_truth: Sequence[str] = (),
    ) -> None:
        from tqdm import tqdm

        from inference.stereo.sgbm import confident_disparity

        self.images: dict[tuple[int, int, str], np.ndarray] = {}
        pairs = pairs.subset(pairs.pairs)
        pairs.with_gt = truth
        starts: set[tuple[int, int]] = set()  # frames read as a pair's t (every eye, hint, truth)
        for i, (k, a, b) in enumerate(tqdm(pairs.pairs, desc="frames", unit="pair", leave=False)):
            if (k, a) in starts and (k, b, "left") in self.images:
                continue
            starts.add((k, a))
            sample = pairs[i]
            self.images[(k, a, "left")] = sample.left_t[..., ::-1].copy()
            self.images[(k, b, "left")] = sample.left_t1[..., ::-1].copy()
            if "right" in eyes:
                self.images[(k, a, "right")] = sample.right_t[..., ::-1].copy()
            if hints:
                disparity = confident_disparity(sample.left_t, sample.right_t)
                self.images[(k, a, "hint")] = disparity.astype(np.float16)
            if (
                truth
                and sample.depth_mm is not None
                and pairs.sessions[k].path.name not in no_truth
            ):
                self.images[(k, a, "depth")] = sample.depth_mm.astype(np.float16)

    def get(self, k: int, row: int, eye: str) -> np.ndarray:
        return self.images[(k, row, eye)]

    def has(self, k: int, row: int, eye: str) -> bool:
        return (k, row, eye) in self.images


def to_tensor(image: np.ndarray) -> torch.Tensor:
    """(H, W, 3) uint8 RGB → (3, H, W) float in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float() / 255.0


class DepthPoseData(torch.utils.data.Dataset):
    """Samples ``(left_t, left_t1, right_t, K, baseline_mm, pose, pose_true)`` for depth+pose
    training; `pose` is the target pose vector from the (smoothed) tracker trajectory and
    `pose_true` the one from the true poses (NaN when the session has none), both ``X_{t→t+1}``
    in the rectified left camera; `pose` is NaN for the pairs of sessions named in `unposed`
    (self-supervised samples) and pairs the tracker did not pose. With `hints`, ``hint_px``
    (1, H, W): the classical stereo disparity of left_t (0 = none); with `truth`,
    ``depth_true`` (1, H, W) mm (0 = none, all 0 where the session has no truth) and
    ``truth_supervises``, whether training may learn from it (not for `unposed` sessions: a
    training set holds no truth of theirs; a `validation` set keeps it, to score them).

    With `reversed_pairs` every pair is also taken backwards, as a second sample: the frames
    swapped, ``(I_{t+1}, I_t)``, and the inverse motion ``X_{t+1→t}`` as its targets (items
    ``n … 2n−1`` of the ``n`` pairs): a pose net sees each motion both ways, at no cost of
    recording. The frame at t+1 has no right image, hint or truth, so it takes a left-only,
    truth-free set (`train_depth_pose`'s pose stage)."""

    def __init__(
        self,
        pairs: StereoPairDataset,
        *,
        pose_filter_s: float,
        stereo: bool,
        hints: bool = False,
        truth: bool = False,
        unposed: Sequence[str] = (),
        validation: bool = False,
        reversed_pairs: bool = False,
    ) -> None:
        if len(pairs) == 0:
            raise InferenceUsageError("no frame pairs with poses at both ends in this split")
        if hints and not stereo:
            raise InferenceUsageError("depth hints come from the stereo pair: train --stereo")
        if reversed_pairs and (stereo or hints or truth):
            raise InferenceUsageError(
                "reversed pairs have no right image, hint or truth at t+1: a left-only set"
            )
        self.pairs = pairs
        self.stereo, self.hints, self.truth = stereo, hints, truth
        self.unposed = frozenset(unposed)
        self.store = FrameStore(
            pairs, ("left", "right") if stereo else ("left",), hints=hints, truth=truth,
            no_truth=() if validation else unposed,
        )  # fmt: skip
        smoothed = [smooth_trajectory(s.t_ns, s.T_world_cam, pose_filter_s) for s in pairs.sessions]
        n = len(pairs)
        rows = 2 * n if reversed_pairs else n  # rows n… are the reversed pairs' targets
        self.poses = np.full((rows, 6), np.nan, np.float32)
        self.poses_true = np.full((rows, 6), np.nan, np.float32)
        self.motion_true = np.full(n, np.nan)
        for i, (k, a, b) in enumerate(pairs.pairs):
            R1 = pairs.rectifier(k).R1
            posed = not np.isnan(smoothed[k][a][0, 0]) and not np.isnan(smoothed[k][b][0, 0])
            if posed and pairs.sessions[k].path.name not in unposed:
                self.poses[i] = pose_vector(relative_motion(smoothed[k][a], smoothed[k][b], R1))
                if reversed_pairs:
                    backwards = relative_motion(smoothed[k][b], smoothed[k][a], R1)
                    self.poses[n + i] = pose_vector(backwards)
            gt = getattr(pairs.sessions[k], "T_world_cam_gt", None)
            if gt is not None and not np.isnan(gt[a, 0, 0]) and not np.isnan(gt[b, 0, 0]):
                T = relative_motion(gt[a], gt[b], R1)
                self.poses_true[i] = pose_vector(T)
                if reversed_pairs:
                    self.poses_true[n + i] = pose_vector(relative_motion(gt[b], gt[a], R1))
                self.motion_true[i] = np.linalg.norm(T[:3, 3])
        rectifier = pairs.rectifier(0)
        self.K = torch.tensor(rectifier.K, dtype=torch.float32)
        self.baseline_mm = float(rectifier.baseline_mm)
        for k in range(len(pairs.sessions)):
            other = pairs.rectifier(k)
            if not np.allclose(other.K, rectifier.K, rtol=0.01) or not math.isclose(
                other.baseline_mm, self.baseline_mm, rel_tol=0.01
            ):
                raise InferenceDataError(
                    f"{pairs.sessions[k].path}: its rectified K/baseline differ by more than 1 % "
                    f"from {pairs.sessions[0].path}'s; train one rig's sessions together"
                )

    def __len__(self) -> int:
        return len(self.poses)

    def target_error(self) -> TargetAccuracy | None:
        """The supervision targets of the forward pairs against the truth (None without true
        poses)."""
        n = len(self.pairs)
        poses, true = self.poses[:n], self.poses_true[:n]
        ok = ~np.isnan(true[:, 0]) & ~np.isnan(poses[:, 0])
        if not ok.any():
            return None
        dt = poses[ok, 3:] - true[ok, 3:]
        dr = [
            (Rotation.from_euler("xyz", p).inv() * Rotation.from_euler("xyz", q)).magnitude()
            for p, q in zip(poses[ok, :3], true[ok, :3], strict=True)
        ]
        return TargetAccuracy(
            float(np.sqrt((dt**2).sum(1).mean())),
            float(np.degrees(np.sqrt(np.mean(np.square(dr))))),
            float(np.nanmean(self.motion_true)),
            int(ok.sum()),
        )

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        k, a, b = self.pairs.pairs[i % len(self.pairs)]
        if i >= len(self.pairs):  # a reversed pair (see the class)
            a, b = b, a
        item = {
            "left_t": to_tensor(self.store.get(k, a, "left")),
            "left_t1": to_tensor(self.store.get(k, b, "left")),
            "K": self.K,
            "baseline_mm": torch.tensor(self.baseline_mm, dtype=torch.float32),
            "pose": torch.from_numpy(self.poses[i]),
            "pose_true": torch.from_numpy(self.poses_true[i]),
            "index": torch.tensor(i),
        }
        if self.stereo:
            item["right_t"] = to_tensor(self.store.get(k, a, "right"))
        if self.hints:
            item["hint_px"] = torch.from_numpy(self.store.get(k, a, "hint").astype(np.float32))[
                None
            ]
        if self.truth:
            depth = (
                self.store.get(k, a, "depth").astype(np.float32)
                if self.store.has(k, a, "depth")
                else np.zeros(item["left_t"].shape[1:], np.float32)
            )
            item["depth_true"] = torch.from_numpy(depth)[None]
            name = self.pairs.sessions[k].path.name
            item["truth_supervises"] = torch.tensor(float(name not in self.unposed))
        return item


class SegData(torch.utils.data.Dataset):
    """Left frames with their true labels, ``(image (3, H, W) float, labels (H, W) int64)``,
    expanded `augment` times: variant 0 is the frame itself; variants 1–5 are rotations by
    90/180/270° and horizontal/vertical flips (the paper's 6×); each variant but the first
    also gets a brightness factor in [0.8, 1.2] drawn from ``(seed, index)``."""

    VARIANTS = 6

    def __init__(self, pairs: StereoPairDataset, *, augment: bool, seed: int) -> None:
        if len(pairs) == 0:
            raise InferenceUsageError("no frames in this split")
        self.images: list[np.ndarray] = []
        self.labels: list[np.ndarray] = []
        for i in range(len(pairs)):
            sample = pairs[i]
            if sample.labels is None:
                k, a, _ = pairs.pairs[i]
                raise InferenceDataError(
                    f"{pairs.sessions[k].path}: frame {pairs.sessions[k].frames[a].index} has "
                    "no ground-truth labels (gt/left/labels); segmentation needs them"
                )
            self.images.append(sample.left_t[..., ::-1].copy())
            self.labels.append(sample.labels.astype(np.int64))
        self.augment, self.seed = augment, seed

    def __len__(self) -> int:
        return len(self.images) * (self.VARIANTS if self.augment else 1)

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        frame, variant = divmod(i, self.VARIANTS) if self.augment else (i, 0)
        image = to_tensor(self.images[frame])
        labels = torch.from_numpy(self.labels[frame])
        if variant in (1, 2, 3):
            image, labels = image.rot90(variant, (1, 2)), labels.rot90(variant, (0, 1))
        elif variant == 4:
            image, labels = image.flip(2), labels.flip(1)
        elif variant == 5:
            image, labels = image.flip(1), labels.flip(0)
        if variant:
            g = torch.Generator().manual_seed(self.seed * 1_000_003 + i)
            image = (image * (0.8 + 0.4 * torch.rand((), generator=g))).clamp(0, 1)
        return image.contiguous(), labels.contiguous()


def sessions_for_training(
    paths: Sequence[str], *, need_poses: bool, need_labels: bool
) -> list[Session]:
    """Open `paths` as sessions, refusing (before any training) one that lacks what the run
    needs: tracker poses for supervised training, ground-truth labels for segmentation."""
    from capture.errors import CaptureError

    sessions = []
    for path in paths:
        try:
            session = Session(path)
        except (CaptureError, OSError) as exc:  # SessionError is a CaptureError
            raise InferenceDataError(f"{path}: cannot open the session ({exc})") from exc
        if need_poses and session.has_pose.sum() < 2:
            raise InferenceDataError(
                f"{path}: {int(session.has_pose.sum())} of {len(session)} frames have a tracker "
                "pose; supervised training needs poses (record with the tracker on)"
            )
        if need_labels and (session.manifest.gt is None or session.gt_labels(0) is None):
            raise InferenceDataError(
                f"{path}: no ground-truth labels (gt/); segmentation "
                "training needs a simulated session"
            )
        sessions.append(session)
    return sessions


def split_pairs(
    sessions: Sequence[Session],
    val_sessions: Sequence[str],
    *,
    stride: int,
    block_s: float,
    every: int,
    with_gt: bool = False,
    smoothing_s: float = 0.0,
    need_poses: bool = True,
    unposed: Sequence[str] = (),
) -> tuple[StereoPairDataset, StereoPairDataset]:
    """(training, validation) pairs: whole sessions named in `val_sessions` for validation, or
    else every `every`-th block of `block_s` seconds of each session (`split_by_time`, with a
    guard gap of the pose smoothing's reach, 3·`smoothing_s`, plus `stride` frames). Without
    `need_poses` (segmentation), every frame pair is taken, posed by the tracker or not; so
    too in the sessions named in `unposed` (self-supervised samples, whose tracker poses are
    not used). Refuses an empty side."""
    from capture.dataset import split_by_session

    def pairs(chosen: Sequence[Session]) -> StereoPairDataset:
        taken = []
        for k, s in enumerate(chosen):
            posed = need_poses and s.path.name not in unposed
            ok = s.has_pose
            taken += [(k, i, i + stride) for i in range(len(s) - stride)
                      if not posed or (ok[i] and ok[i + stride])]  # fmt: skip
        return StereoPairDataset(chosen, stride=stride, with_gt=with_gt, pairs=taken)

    if val_sessions:
        train_paths, _ = split_by_session([s.path for s in sessions], val_sessions)
        names = {p.name for p in train_paths}
        train = pairs([s for s in sessions if s.path.name in names])
        val = pairs([s for s in sessions if s.path.name not in names])
    else:
        train, val = split_by_time(pairs(sessions), block_s, every, reach_s=3 * smoothing_s)
    for name, split in (("training", train), ("validation", val)):
        if len(split) == 0:
            rule = list(val_sessions) or f"every {every}th block of {block_s} s"
            raise InferenceUsageError(
                f"the {name} split is empty (sessions {[s.path.name for s in sessions]}, "
                f"stride {stride}, validation: {rule}); record longer sessions or choose "
                "--val-sessions"
            )
    return train, val


def split_by_time(
    pairs: StereoPairDataset, block_s: float, every: int, *, reach_s: float = 0.0
) -> tuple[StereoPairDataset, StereoPairDataset]:
    """(training, validation): of each session, the pairs inside every `every`-th block of
    `block_s` seconds (the last of each `every`) are validation; a training pair keeps both
    its frames at least the *guard* away from every validation block, the guard being
    `reach_s` (how far in time a training target reads poses: the smoothing's reach) plus the
    pair's own span (`stride` frames). Without the guard, training frames a few frames from a
    validation frame, and targets smoothed over poses inside validation blocks, leak the
    validation data into training."""
    if block_s <= 0 or every < 2:
        raise InferenceUsageError(f"need block_s > 0 and every >= 2, got {block_s}, {every}")
    train, val = [], []
    for k, a, b in pairs.pairs:
        t = pairs.sessions[k].t_ns
        t_a, t_b = (t[a] - t[0]) / 1e9, (t[b] - t[0]) / 1e9
        block = math.floor(t_a / block_s)
        if block == math.floor(t_b / block_s) and block % every == every - 1:
            val.append((k, a, b))
        elif all(_to_validation_s(x, block_s, every) >= reach_s + (t_b - t_a) for x in (t_a, t_b)):
            train.append((k, a, b))
    return pairs.subset(train), pairs.subset(val)


def _to_validation_s(t_s: float, block_s: float, every: int) -> float:
    """Seconds from session time `t_s` to the nearest validation block (0 inside one)."""
    block = math.floor(t_s / block_s)
    below = block - (block + 1) % every  # the validation block at or below this one
    distances = []
    for j in (below, below + every):
        if j >= 0:
            distances.append(max(j * block_s - t_s, t_s - (j + 1) * block_s, 0.0))
    return min(distances)
