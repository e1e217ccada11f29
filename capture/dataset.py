"""Reading recorded sessions for training: frames, poses, ground truth, pairs and splits.

No torch here (torch wraps it: a `torch.utils.data.Dataset` is a two-line adapter over
`StereoPairDataset`, which has `__len__` and `__getitem__`).

A sample is ``(I_t^l, I_{t+1}^l, I_t^r)`` rectified to 256×256 with the rectified `K` and
baseline, and the ground-truth relative motion ``X_{t→t+1}``:

    T_t_t1 = T_rect_cam · inv(T_world_cam(t)) · T_world_cam(t+1) · T_cam_rect

the pose of the camera at t+1 in the camera frame at t (it maps points from frame t+1 into frame
t), expressed in the rectified left camera the images are in (``motion_frame="cam"``: the raw
left camera). `euler_xyz` are scipy's ``as_euler("xyz")`` angles (radians) of its rotation;
`translation_mm` its translation. The "next" frame is `stride` rows later; pairs need a pose at
both ends. `T_world_cam` is the tracker's (synchronised, hand-eye); for simulated sessions
`T_world_cam_gt` is the truth (gt/poses.tum), and ``with_gt=True`` samples carry the true
``T_t_t1_gt``, the same formula on the true poses (None where a frame has no truth).

Splits never pick random frames (neighbours leak): `split_by_session` puts whole sessions on
one side, `StereoPairDataset.split_by_time` cuts each session into blocks of `block_s` seconds
and sends every `val_every`-th block to validation, dropping pairs that straddle two blocks.
"""

from __future__ import annotations

import hashlib
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from capture import layout
from capture.calib_files import RECT_SIZE, RemapRectifier, StereoRectifier, load_calibration
from capture.check import refuse_links_outside
from capture.manifest import Manifest, read_manifest
from capture.session_errors import SessionFormatError, SessionUsageError


def read_image(path: Path, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    image = cv2.imread(str(path), flags)
    if image is None:
        raise SessionFormatError(f"{path}: missing or not a readable image")
    return image


class Session:
    """One recorded session, read strictly: manifest, frame index, synchronised poses.

    By row (frame) of `frames`: `t_ns` the common-clock time (sync.csv), `T_world_cam`
    (n, 4, 4) float64 the synchronised raw-left-camera pose (mm; NaN when refused) and
    `has_pose`; `T_world_cam_gt` the true pose at the frame's exposure (gt/poses.tum; NaN where
    there is none, as in every session recorded before the truth was kept, or from real
    devices) and `has_pose_gt` (bool (n,)). A session holding a symbolic link that leads out
    of it is refused (`SessionFormatError` naming the link).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        refuse_links_outside(self.path, "the dataset reader")
        self.manifest: Manifest = read_manifest(self.path)
        self.frames: list[layout.FrameRecord] = layout.read_frames_csv(self.path)
        sync_rows = layout.read_sync_csv(self.path)
        sync = {row.index: row for row in sync_rows}
        n = len(self.frames)
        self.t_ns = np.array([sync[f.index].t_ns if f.index in sync else f.t_ns
                              for f in self.frames], np.int64)  # fmt: skip
        self.reasons = [sync[f.index].reason if f.index in sync else "NO_SYNC_ROW"
                        for f in self.frames]  # fmt: skip
        self.T_world_cam = np.full((n, 4, 4), np.nan)
        for i, f in enumerate(self.frames):
            row = sync.get(f.index)
            if row is not None and row.T_world_cam is not None:
                self.T_world_cam[i] = row.T_world_cam
        self.has_pose = ~np.isnan(self.T_world_cam[:, 0, 0])
        self.T_world_cam_gt = np.full((n, 4, 4), np.nan)
        if (self.path / layout.GT_POSES_TUM).exists():
            truth = layout.read_gt_poses(self.path, sync_rows)
            for i, f in enumerate(self.frames):
                if f.index in truth:
                    self.T_world_cam_gt[i] = truth[f.index]
        self.has_pose_gt = ~np.isnan(self.T_world_cam_gt[:, 0, 0])

    @property
    def name(self) -> str:
        return self.path.name

    def __len__(self) -> int:
        return len(self.frames)

    def image(self, row: int, eye: str) -> np.ndarray:
        """The raw frame of `row` (uint8 BGR)."""
        return layout.read_frame_image(self.path, eye, self.frames[row].index)

    def images(self, row: int) -> tuple[np.ndarray, np.ndarray]:
        """The raw (left, right) frames of `row` (uint8 BGR; one decode for a packed JPEG)."""
        return layout.read_frame_pair(self.path, self.frames[row].index)

    def gt_depth_mm(self, row: int, eye: str = "left") -> np.ndarray | None:
        path = layout.gt_path(self.path, eye, "depth", self.frames[row].index)
        if self.manifest.gt is None or not path.exists():
            return None
        scale = float(self.manifest.gt.get("depth_units_per_mm", 256))
        return read_image(path).astype(np.float32) / scale

    def gt_labels(self, row: int, eye: str = "left") -> np.ndarray | None:
        path = layout.gt_path(self.path, eye, "labels", self.frames[row].index)
        if self.manifest.gt is None or not path.exists():
            return None
        return read_image(path)

    def calibration(self) -> Any:
        return load_calibration(self.path / layout.CALIBRATION_DIR)

    def cache_key(self, rectifier: StereoRectifier) -> str:
        m = self.manifest
        text = f"{self.path.resolve()}|{m.started_utc}|{m.t_start_ns}|{rectifier.fingerprint}"
        return hashlib.sha256(text.encode()).hexdigest()[:20]


def relative_motion(T_world_a: np.ndarray, T_world_b: np.ndarray,
                    R_rect_cam: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """``inv(T_world_a) @ T_world_b``, conjugated into the rect frame when `R_rect_cam` is
    given (4×4)."""
    T = np.linalg.inv(T_world_a) @ T_world_b
    if R_rect_cam is not None:
        C = np.eye(4)
        C[:3, :3] = R_rect_cam
        T = C @ T @ C.T
    return T


@dataclass(frozen=True, eq=False)
class Sample:
    """One training sample (see the module docstring). Images uint8 BGR (H, W, 3). `T_t_t1`
    (4×4, mm) from the tracker's poses (NaN, as `euler_xyz`, for an explicit pair whose frames
    the tracker did not pose); `T_t_t1_gt` the same motion from the true poses, in the
    same frame (``motion_frame``), when the dataset is ``with_gt`` and both frames have truth."""

    left_t: np.ndarray
    left_t1: np.ndarray
    right_t: np.ndarray
    T_t_t1: np.ndarray
    euler_xyz: np.ndarray
    translation_mm: np.ndarray
    K: np.ndarray
    baseline_mm: float
    depth_mm: np.ndarray | None
    labels: np.ndarray | None
    session: str
    index_t: int
    index_t1: int
    t_ns: int
    T_t_t1_gt: np.ndarray | None = None


class FrameCache:
    """Rectified frames on disk (``<root>/<session key>/<eye>/NNNNNN.npy``, written atomically),
    so that epochs do not redo the remap."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    def get(self, key: str, eye: str, index: int, make: Callable[[], np.ndarray]) -> np.ndarray:
        path = self.root / key / eye / f"{index:06d}.npy"
        try:
            return np.load(path, allow_pickle=False)
        except (FileNotFoundError, ValueError, OSError):
            pass
        image = make()
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        with open(tmp, "wb") as handle:
            np.save(handle, image, allow_pickle=False)
        os.replace(tmp, path)
        return image


RectifierFactory = Callable[[Session], StereoRectifier]


def default_rectifier(session: Session, size: tuple[int, int] = RECT_SIZE) -> StereoRectifier:
    return RemapRectifier(session.calibration(), size)


class StereoPairDataset:
    """Pairs (t, t + stride) with a pose at both ends, over one or more sessions."""

    def __init__(
        self,
        sessions: Sequence[Session | str | Path],
        *,
        stride: int = 1,
        rectifier: RectifierFactory = default_rectifier,
        cache_dir: str | Path | None = None,
        with_gt: bool = False,
        motion_frame: str = "rect",
        pairs: Sequence[tuple[int, int, int]] | None = None,
    ) -> None:
        if stride < 1:
            raise SessionUsageError(f"stride must be >= 1, got {stride}")
        if motion_frame not in ("rect", "cam"):
            raise SessionUsageError(f"motion_frame must be rect or cam, got {motion_frame!r}")
        self.sessions = [s if isinstance(s, Session) else Session(s) for s in sessions]
        self.stride = stride
        self.with_gt = with_gt
        self.motion_frame = motion_frame
        self._rectifier_factory = rectifier
        self._rectifiers: dict[int, StereoRectifier] = {}
        self.cache = None if cache_dir is None else FrameCache(cache_dir)
        if pairs is None:
            pairs = []
            for k, session in enumerate(self.sessions):
                ok = session.has_pose
                pairs += [(k, i, i + stride) for i in range(len(session) - stride)
                          if ok[i] and ok[i + stride]]  # fmt: skip
        self.pairs = list(pairs)

    def __len__(self) -> int:
        return len(self.pairs)

    def rectifier(self, k: int) -> StereoRectifier:
        if k not in self._rectifiers:
            self._rectifiers[k] = self._rectifier_factory(self.sessions[k])
        return self._rectifiers[k]

    def _rectified(self, k: int, row: int) -> tuple[np.ndarray, np.ndarray]:
        session, rectifier = self.sessions[k], self.rectifier(k)

        def make() -> tuple[np.ndarray, np.ndarray]:
            return rectifier.apply(*session.images(row))

        if self.cache is None:
            return make()
        index, key = session.frames[row].index, session.cache_key(rectifier)
        made: dict[str, np.ndarray] = {}

        def eye(i: int) -> Callable[[], np.ndarray]:
            def build() -> np.ndarray:
                if not made:
                    made["left"], made["right"] = make()
                return made[("left", "right")[i]]

            return build

        return (self.cache.get(key, "left", index, eye(0)),
                self.cache.get(key, "right", index, eye(1)))  # fmt: skip

    def __getitem__(self, i: int) -> Sample:
        k, a, b = self.pairs[i]
        session, rectifier = self.sessions[k], self.rectifier(k)
        left_t, right_t = self._rectified(k, a)
        left_t1, _ = self._rectified(k, b)
        R = rectifier.R1 if self.motion_frame == "rect" else None
        T = relative_motion(session.T_world_cam[a], session.T_world_cam[b], R)
        depth = labels = T_gt = None
        if self.with_gt:
            raw_depth, raw_labels = session.gt_depth_mm(a), session.gt_labels(a)
            depth = None if raw_depth is None else rectifier.depth(raw_depth)
            labels = None if raw_labels is None else rectifier.labels(raw_labels)
            if session.has_pose_gt[a] and session.has_pose_gt[b]:
                T_gt = relative_motion(session.T_world_cam_gt[a], session.T_world_cam_gt[b], R)
        return Sample(
            left_t=left_t, left_t1=left_t1, right_t=right_t, T_t_t1=T,
            euler_xyz=(np.full(3, np.nan) if np.isnan(T).any()
                       else Rotation.from_matrix(T[:3, :3]).as_euler("xyz")),
            translation_mm=T[:3, 3].copy(), K=rectifier.K, baseline_mm=rectifier.baseline_mm,
            depth_mm=depth, labels=labels, session=session.name,
            index_t=session.frames[a].index, index_t1=session.frames[b].index,
            t_ns=int(session.t_ns[a]), T_t_t1_gt=T_gt,
        )  # fmt: skip

    def subset(self, pairs: Sequence[tuple[int, int, int]]) -> StereoPairDataset:
        out = StereoPairDataset.__new__(StereoPairDataset)
        out.__dict__.update(self.__dict__)
        out.pairs = list(pairs)
        return out

    def split_by_time(self, block_s: float = 10.0, val_every: int = 5
                      ) -> tuple[StereoPairDataset, StereoPairDataset]:  # fmt: skip
        """(train, validation): every `val_every`-th block of `block_s` seconds of each session
        is validation; pairs straddling two blocks are in neither."""
        if block_s <= 0 or val_every < 2:
            raise SessionUsageError(f"need block_s > 0 and val_every >= 2, got {block_s}, "
                                    f"{val_every}")  # fmt: skip
        train, val = [], []
        for k, a, b in self.pairs:
            t = self.sessions[k].t_ns
            block_a = math.floor((t[a] - t[0]) / (block_s * 1e9))
            block_b = math.floor((t[b] - t[0]) / (block_s * 1e9))
            if block_a != block_b:
                continue
            (val if block_a % val_every == val_every - 1 else train).append((k, a, b))
        return self.subset(train), self.subset(val)


def split_by_session(sessions: Sequence[str | Path], validation: Sequence[str]
                     ) -> tuple[list[Path], list[Path]]:  # fmt: skip
    """(train, validation) session folders; `validation` names sessions (folder names)."""
    names = set(validation)
    paths = [Path(s) for s in sessions]
    unknown = names - {p.name for p in paths}
    if unknown:
        raise SessionUsageError(f"validation sessions not among the sessions: {sorted(unknown)}")
    return [p for p in paths if p.name not in names], [p for p in paths if p.name in names]


# -- exports and summaries ----------------------------------------------------------------------
def export_tum(session: Session | str | Path, out: str | Path, *, gt: bool = False,
               force: bool = False) -> int:  # fmt: skip
    """T_world_cam of every frame with a pose as a TUM file (t_s tx ty tz qx qy qz qw, mm, at
    the frames' common-clock times, as `evo` reads it); the number of poses. `gt`: the true
    poses instead (`Session.T_world_cam_gt`, at the same stamps, so that `evo` associates the
    two files exactly); a `SessionUsageError` when the session has none. `out` is written
    atomically; an existing file is replaced only with `force`, and never a file of the
    session."""
    session = session if isinstance(session, Session) else Session(session)
    out = Path(out)
    if out.is_dir():
        raise SessionUsageError(f"{out}: is a folder")
    if out.exists() and out.resolve().is_relative_to(session.path.resolve()):
        raise SessionUsageError(f"{out}: a file of the session {session.path}; never replaced")
    if out.exists() and not force:
        raise SessionUsageError(f"{out}: exists; pass --force to replace it")
    if gt:
        has, poses = session.has_pose_gt, session.T_world_cam_gt
    else:
        has, poses = session.has_pose, session.T_world_cam
    if gt and not has.any():
        why = ("has no ground-truth poses" if (session.path / layout.GT_POSES_TUM).exists()
               else f"has no {layout.GT_POSES_TUM} (not simulated, or recorded before the true "
               "poses were kept)")  # fmt: skip
        raise SessionUsageError(f"{session.path}: {why}")
    rows = np.flatnonzero(has)
    lines = [layout.tum_line(int(session.t_ns[i]), poses[i]) for i in rows]
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text("".join(lines), encoding="utf-8")
        os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return len(lines)


def motion_steps(session: Session) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t_s, translation step mm, rotation step deg) between consecutive frames with poses."""
    rows = np.flatnonzero(session.has_pose)
    if len(rows) < 2:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    T = session.T_world_cam[rows]
    rel = np.linalg.inv(T[:-1]) @ T[1:]
    trans = np.linalg.norm(T[1:, :3, 3] - T[:-1, :3, 3], axis=1)
    rot = np.degrees(Rotation.from_matrix(rel[:, :3, :3]).magnitude())
    t_s = (session.t_ns[rows[1:]] - session.t_ns[0]) / 1e9
    return t_s, trans, rot


def session_info(session: Session | str | Path) -> dict[str, Any]:
    """Duration, frames, drops, pose coverage, refusals, tracker rate and motion statistics."""
    session = session if isinstance(session, Session) else Session(session)
    m, n = session.manifest, len(session)
    duration = float((session.t_ns[-1] - session.t_ns[0]) / 1e9) if n > 1 else 0.0
    dropped = sum(f.dropped_before for f in session.frames)
    refused: dict[str, int] = {}
    for reason in session.reasons:
        if reason != "OK":
            refused[reason] = refused.get(reason, 0) + 1
    try:
        tracker = layout.read_tracker_csv(session.path)
        span = (tracker.t_ns.max() - tracker.t_ns.min()) / 1e9 if len(tracker) > 1 else 0.0
        handles = sorted({int(h) for h in tracker.handle})
        tracker_info = {"samples": len(tracker), "handles": handles,
                        "rate_hz": float(len(tracker) / len(handles) / span) if span else 0.0,
                        "valid_fraction": float(tracker.valid.mean()) if len(tracker) else 0.0,
                        }  # fmt: skip
    except SessionFormatError as exc:
        tracker_info = {"error": str(exc)}
    _, trans, rot = motion_steps(session)

    def stats(x: np.ndarray) -> dict[str, float]:
        if not len(x):
            return {"mean": 0.0, "p95": 0.0, "max": 0.0}
        return {"mean": float(x.mean()), "p95": float(np.percentile(x, 95)), "max": float(x.max())}

    pose_rows = np.flatnonzero(session.has_pose)
    path_mm = float(trans.sum())
    span_s = (
        (session.t_ns[pose_rows[-1]] - session.t_ns[pose_rows[0]]) / 1e9
        if len(pose_rows) > 1
        else 0
    )
    return {
        "session": str(session.path), "state": m.state, "reason": m.reason,
        "duration_s": duration, "frames": n,
        "fps": (n - 1) / duration if duration else 0.0,
        "dropped_frames": dropped, "drop_rate": dropped / (n + dropped) if n + dropped else 0.0,
        "pose_coverage": float(session.has_pose.mean()) if n else 0.0,
        "refused_poses": refused, "tracker": tracker_info,
        "gt_frames": m.counts.gt_frames,
        "motion": {"path_mm": path_mm, "mean_speed_mm_s": path_mm / span_s if span_s else 0.0,
                   "step_mm": stats(trans), "step_deg": stats(rot)},
    }  # fmt: skip
