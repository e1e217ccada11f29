"""Where a fusion run takes its depth, labels and poses from, one small class per source.

A *prediction source* turns a `RectifiedFrame` into a `Prediction` (depth, labels, optional
probabilities); a *pose source* gives the rectified camera pose `T_world_cam` to fuse a frame
with (None: the frame has none and is skipped). Sources may keep state across the frames of a
session (a pose net chaining `Prediction.T_prev_cur` would), so a run makes fresh ones per
session from the registries below, which the command line offers as its choices; a new source
(the networks, once the runtime exists) is one more class and one more registry entry.

Numpy only: the command line reads the registries to build its parser.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from inference.fusion.errors import FusionUsageError
from inference.fusion.types import Prediction, RectifiedFrame


class PredictionSource(Protocol):
    needs_truth: bool
    """Whether the source reads the frames' ground truth (a simulated session's gt/)."""

    def predict(self, frame: RectifiedFrame) -> Prediction: ...


class PoseSource(Protocol):
    needs_truth: bool

    def pose(self, frame: RectifiedFrame, prediction: Prediction) -> np.ndarray | None: ...


class TrueDepth:
    """``--depth gt``: the simulator's depth and labels, rectified."""

    needs_truth = True

    def predict(self, frame: RectifiedFrame) -> Prediction:
        if frame.depth_mm is None or frame.labels is None:
            raise FusionUsageError(f"frame {frame.index}: no ground-truth depth and labels "
                                   "(--depth gt needs a simulated session with gt/)")  # fmt: skip
        return Prediction(depth_mm=frame.depth_mm, labels=frame.labels)


class TruePose:
    """``--pose gt``: the simulator's true camera pose (gt/poses.tum)."""

    needs_truth = True

    def pose(self, frame: RectifiedFrame, prediction: Prediction) -> np.ndarray | None:
        return frame.T_world_cam_true


class TrackerPose:
    """``--pose tracker``: the recorded pose, from the tracker through sync and hand-eye."""

    needs_truth = False

    def pose(self, frame: RectifiedFrame, prediction: Prediction) -> np.ndarray | None:
        return frame.T_world_cam


DEPTH_SOURCES: dict[str, type[PredictionSource]] = {"gt": TrueDepth}
POSE_SOURCES: dict[str, type[PoseSource]] = {"gt": TruePose, "tracker": TrackerPose}
