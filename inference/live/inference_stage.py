"""The live networks' stage (`InferenceStage`), in a thread of its own: each job taken from
the skip point is rectified, given depth and labels (the networks, or the simulator's truth)
and a pose, and handed to fusion; the frames it infers are counted (``frames_inferred``).

Poses (`pose`): ``tracker`` — the synchronised tracker pose through hand-eye; ``network`` —
the pose net's relative motions chained from the first frame's tracker (or true) pose;
``gt`` — the simulator's truth. Frames are fused in the rectified left camera:
``T_world_rect = T_world_sensor · T_sensor_cam · T_cam_rect``.

Failure. A frame this stage raises on, and the one waiting in the slot, are counted
``failed_inference``; a frame fusion refuses (fusion failed) is counted ``failed_fusion``.
Either way the slot is abandoned (later frames are counted by the synchroniser's stage) and the
fusion queue closed, so that fusion still closes its last chunk.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from inference.fusion.types import Prediction, RectifiedFrame
from inference.live.control import RunControl
from inference.live.counters import FAILED_FUSION, FAILED_INFERENCE, LiveCounters
from inference.live.handoff import Handoff, Inferred, Job, Slot


class InferenceStage:
    """See the module docstring. `rectifier`: a `capture.calib_files.RemapRectifier`;
    `T_sensor_cam`: hand-eye (4×4, mm); `nets`: a `inference.runtime.frame_nets.FrameNets`
    when `depth` or `pose` is ``network``."""

    def __init__(self, *, pose: str, depth: str, nets: Any, rectifier: Any,
                 T_sensor_cam: np.ndarray, slot: Slot, to_fusion: Handoff[Inferred],
                 counters: LiveCounters, control: RunControl) -> None:  # fmt: skip
        self.pose_source, self.depth_source, self.nets = pose, depth, nets
        self.rectifier = rectifier
        self.T_cam_rect = rectifier.T_cam_rect
        self.T_sensor_rect = np.asarray(T_sensor_cam, np.float64) @ self.T_cam_rect
        self.K = np.asarray(rectifier.K, np.float64)
        self.baseline_mm = float(rectifier.baseline_mm)
        self.slot, self.to_fusion = slot, to_fusion
        self.counters, self.control = counters, control
        self._chain: np.ndarray | None = None  # the network pose chain's current pose

    def run(self) -> None:
        """Until the slot is closed and empty, or a stage fails (see the module docstring)."""
        try:
            while (job := self.slot.take()) is not None:
                try:
                    inferred = self.infer(job)
                except BaseException:
                    self.counters.drop(FAILED_INFERENCE)
                    raise
                self.counters.inferred()
                if not self.to_fusion.put(inferred):
                    self.counters.drop(FAILED_FUSION)
                    break
        except BaseException as exc:
            self.control.fail(exc)
        finally:
            self.counters.drop(FAILED_INFERENCE, len(self.slot.abandon()))
            self.to_fusion.close()

    def infer(self, job: Job) -> Inferred:
        """Rectify, predict and pose one frame."""
        frame, truth = job.synced.frame, job.truth
        ms: dict[str, float] = {"sync_wait": (job.t_synced_ns - job.t_received_ns) / 1e6}
        start = time.perf_counter()
        left_bgr, right_bgr = self.rectifier.apply(frame.left, frame.right)
        depth_true = labels_true = T_true = None
        if truth is not None:
            depth_true = self.rectifier.depth(truth.left_depth_mm)
            labels_true = self.rectifier.labels(truth.left_labels)
            T_true = np.asarray(truth.T_world_cam) @ self.T_cam_rect
        T_tracker = None
        if job.synced.T_world_sensor is not None:
            T_tracker = job.synced.T_world_sensor @ self.T_sensor_rect
        rect = RectifiedFrame(
            t_ns=job.synced.t_ns, index=frame.sequence,
            left=np.ascontiguousarray(left_bgr[..., ::-1]),
            right=np.ascontiguousarray(right_bgr[..., ::-1]), K=self.K,
            baseline_mm=self.baseline_mm, T_world_cam=T_tracker, depth_mm=depth_true,
            labels=labels_true, T_world_cam_true=T_true,
        )  # fmt: skip
        ms["rectify"] = (time.perf_counter() - start) * 1e3
        prediction = self._predict(rect, ms)
        return Inferred(rect, prediction, self._pose(rect, prediction), job.t_received_ns, ms)

    def _predict(self, frame: RectifiedFrame, ms: dict[str, float]) -> Prediction:
        if self.depth_source == "network":
            prediction = self.nets(frame.left)
            ms.update(prediction.net_ms)
            return prediction
        assert frame.depth_mm is not None and frame.labels is not None
        T_prev_cur = None
        if self.pose_source == "network":
            T_prev_cur, net_ms = self.nets.motion(frame.left)
            ms.update(net_ms)
        return Prediction(depth_mm=frame.depth_mm, labels=frame.labels, T_prev_cur=T_prev_cur)

    def _pose(self, frame: RectifiedFrame, prediction: Prediction) -> np.ndarray | None:
        if self.pose_source == "tracker":
            return frame.T_world_cam
        if self.pose_source == "gt":
            return frame.T_world_cam_true
        if self._chain is None or prediction.T_prev_cur is None:  # the chain's anchor
            anchor = frame.T_world_cam if frame.T_world_cam is not None else frame.T_world_cam_true
            self._chain = None if anchor is None else np.asarray(anchor, np.float64)
        else:
            self._chain = self._chain @ prediction.T_prev_cur
        return self._chain
