"""Where a fusion run takes its depth, labels and poses from, one small class per source.

A *prediction source* turns a `RectifiedFrame` into a `Prediction` (depth, labels, optional
probabilities); a *pose source* gives each frame the rectified camera pose `T_world_cam` to
fuse it with (None: the frame has none and is skipped). A pose source may need later frames
before it can pose one (the pose net's chain resolves the frames between two key frames at the
second; a tracking gap is bridged or given up once its length is known), so it takes frames
with `push` and hands back, in frame order, the `Posed` frames resolved, and the rest at
`flush`; none looks further ahead than its `lag_frames`. Sources keep state across the frames
of a session, so a run makes fresh ones per session from the registries below, which the
command line offers as its choices; a new source is one more class and one more entry.

Each class says whether it reads ground truth (`needs_truth`: a simulated session's gt/) and
whether it runs the networks (`needs_nets`: then its `Context` holds a loaded
`inference.runtime.frame_nets.FrameNets`, see `inference.fusion.network`); a prediction
source, whether the fusion gates its depth (`gated`: `inference.fusion.depth_gate`).

Numpy only at import: the command line reads the registries to build its parser.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from inference.fusion.errors import FusionUsageError
from inference.fusion.pose_chain import StrideChain, pose_net_motion
from inference.fusion.types import Prediction, RectifiedFrame

Posed = tuple[RectifiedFrame, Prediction, np.ndarray | None]
DEFAULT_BRIDGE_FRAMES = 25  # 1 s at 25 fps


@dataclass(frozen=True)
class Context:
    """What sources are built with: `nets` (a `FrameNets`, or None when no source of the run
    needs them) and `bridge_frames`, the longest tracking gap (frames) `hybrid` bridges."""

    nets: Any = None
    bridge_frames: int = DEFAULT_BRIDGE_FRAMES


class PredictionSource(Protocol):
    needs_truth: bool
    needs_nets: bool
    gated: bool
    needs_right: bool
    """Whether `predict` reads the right image (a reader then gives it with every frame)."""

    def __init__(self, context: Context) -> None: ...

    def predict(self, frame: RectifiedFrame) -> Prediction: ...


class PoseSource(Protocol):
    needs_truth: bool
    needs_nets: bool
    bridged: list[int]
    """Indices of the frames posed by bridging a tracking gap (`HybridPose`; else empty)."""

    def __init__(self, context: Context) -> None: ...

    def push(self, frame: RectifiedFrame, prediction: Prediction) -> list[Posed]: ...

    def flush(self) -> list[Posed]: ...


class TrueDepth:
    """``--depth gt``: the simulator's depth and labels, rectified."""

    needs_truth, needs_nets, needs_right, gated = True, False, False, False

    def __init__(self, context: Context | None = None) -> None:
        pass

    def predict(self, frame: RectifiedFrame) -> Prediction:
        if frame.depth_mm is None or frame.labels is None:
            raise FusionUsageError(f"frame {frame.index}: no ground-truth depth and labels "
                                   "(--depth gt needs a simulated session with gt/)")  # fmt: skip
        return Prediction(depth_mm=frame.depth_mm, labels=frame.labels)


class NetworkDepth:
    """``--depth network``: the rectified left frame (and the right one, for a stereo depth
    model or the stereo refinement of a mono one's depth) through the depth and segmentation
    nets (`FrameNets`), with the class probabilities (the chunks then sum log-probabilities).
    The pose net is not run here: the pose sources chain it."""

    needs_truth, needs_nets, gated = False, True, True

    def __init__(self, context: Context) -> None:
        if context.nets is None:
            raise FusionUsageError("--depth network needs the models (Context.nets is None)")
        self.nets = context.nets
        self.needs_right = context.nets.reads_right

    def predict(self, frame: RectifiedFrame) -> Prediction:
        return self.nets(frame.left, frame.right, motion=False)


class _Immediate:
    """A pose source that poses each frame as it comes (`pose`)."""

    needs_truth, needs_nets = False, False

    def __init__(self, context: Context | None = None) -> None:
        self.bridged: list[int] = []

    def pose(self, frame: RectifiedFrame) -> np.ndarray | None:
        raise NotImplementedError

    def push(self, frame: RectifiedFrame, prediction: Prediction) -> list[Posed]:
        return [(frame, prediction, self.pose(frame))]

    def flush(self) -> list[Posed]:
        return []


class TruePose(_Immediate):
    """``--pose gt``: the simulator's true camera pose (gt/poses.tum)."""

    needs_truth = True

    def pose(self, frame: RectifiedFrame) -> np.ndarray | None:
        return frame.T_world_cam_true


class TrackerPose(_Immediate):
    """``--pose tracker``: the recorded pose, from the tracker through sync and hand-eye."""

    def pose(self, frame: RectifiedFrame) -> np.ndarray | None:
        return frame.T_world_cam


class NetworkPose:
    """``--pose network``: the pose net chained along the session at its own stride
    (`inference.fusion.pose_chain.StrideChain`), anchored at the first frame's tracker pose
    when it has one, else the identity."""

    needs_truth, needs_nets = False, True

    def __init__(self, context: Context) -> None:
        if context.nets is None:
            raise FusionUsageError("--pose network needs the models (Context.nets is None)")
        self.chain = StrideChain(context.nets.pose_stride_frames, pose_net_motion(context.nets))
        self.bridged: list[int] = []
        self._waiting: dict[int, tuple[RectifiedFrame, Prediction]] = {}

    def push(self, frame: RectifiedFrame, prediction: Prediction) -> list[Posed]:
        self._waiting[frame.index] = (frame, prediction)
        resolved = self.chain.push(frame.index, frame.left, frame.T_world_cam, prediction.depth_mm)
        return self._posed(resolved)

    def flush(self) -> list[Posed]:
        return self._posed(self.chain.flush())

    def _posed(self, resolved: list[tuple[int, np.ndarray]]) -> list[Posed]:
        return [(*self._waiting.pop(i), T) for i, T in resolved]


class HybridPose:
    """``--pose hybrid``: the tracker's poses; a gap of frames without one, of at most
    `Context.bridge_frames` frames between two tracked frames (or at the end), is bridged by
    the pose net chained at its stride from the last tracked frame (`StrideChain` anchored at
    its tracker pose), and its frames are listed in `bridged`. A longer gap, or one before the
    first tracked frame, is given up: its frames get no pose. A gap's frames are held until it
    closes or grows too long (at most `bridge_frames` + 1 frames)."""

    needs_truth, needs_nets = False, True

    def __init__(self, context: Context) -> None:
        if context.nets is None:
            raise FusionUsageError("--pose hybrid needs the models (Context.nets is None)")
        if context.bridge_frames < 0:
            raise FusionUsageError(f"--bridge-frames must be >= 0, got {context.bridge_frames}")
        self.nets, self.limit = context.nets, context.bridge_frames
        self.bridged: list[int] = []
        self._last: tuple[RectifiedFrame, Prediction] | None = None  # the last tracked frame
        self._gap: list[tuple[RectifiedFrame, Prediction]] = []
        self._given_up = False  # the current gap is too long: its frames pass without a pose

    def push(self, frame: RectifiedFrame, prediction: Prediction) -> list[Posed]:
        if frame.T_world_cam is not None:
            out = self.flush()
            self._last, self._given_up = (frame, prediction), False
            return [*out, (frame, prediction, frame.T_world_cam)]
        if self._last is None or self._given_up:
            return [(frame, prediction, None)]
        self._gap.append((frame, prediction))
        if len(self._gap) <= self.limit:
            return []
        self._given_up = True
        gap, self._gap = self._gap, []
        return [(f, p, None) for f, p in gap]

    def flush(self) -> list[Posed]:
        """Bridge the open gap (it is short enough: a longer one was given up)."""
        gap, self._gap = self._gap, []
        if not gap:
            return []
        assert self._last is not None
        last, last_prediction = self._last
        chain = StrideChain(self.nets.pose_stride_frames, pose_net_motion(self.nets))
        chain.push(last.index, last.left, last.T_world_cam, last_prediction.depth_mm)
        poses: dict[int, np.ndarray] = {}
        for frame, prediction in gap:
            poses.update(chain.push(frame.index, frame.left, depth_mm=prediction.depth_mm))
        poses.update(chain.flush())
        self.bridged += [f.index for f, _ in gap]
        return [(f, p, poses[f.index]) for f, p in gap]


DEPTH_SOURCES: dict[str, type[PredictionSource]] = {"gt": TrueDepth, "network": NetworkDepth}
POSE_SOURCES: dict[str, type[PoseSource]] = {
    "gt": TruePose,
    "tracker": TrackerPose,
    "network": NetworkPose,
    "hybrid": HybridPose,
}
