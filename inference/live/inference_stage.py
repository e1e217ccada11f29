"""The live networks' stage (`InferenceStage`), in a thread of its own: each job taken from
the skip point is rectified, given depth and labels and a pose by the run's sources — the
same classes offline fusion uses (`inference.fusion.sources`: depth ``network`` or ``gt``;
pose ``tracker``, ``gt``, ``network``, the pose net chained at its own stride, or ``hybrid``,
tracker gaps bridged by it) — and handed to fusion; the frames it infers are counted
(``frames_inferred``). Frames are fused in the rectified left camera:
``T_world_rect = T_world_sensor · T_sensor_cam · T_cam_rect``.

A pose source may hold frames until a later one resolves them (the chain's key frames, a
tracking gap: at most its `lag_frames`); they go to fusion in frame order as they resolve, and
what is held at the end is flushed.

Failure. A frame this stage raises on, and the one waiting in the slot, are counted
``failed_inference``; a frame fusion refuses (fusion failed) is counted ``failed_fusion``, as
are frames a pose source still holds then. Either way the slot is abandoned (later frames are
counted by the synchroniser's stage) and the fusion queue closed, so that fusion still closes
its last chunk.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from inference.fusion.sources import DEPTH_SOURCES, POSE_SOURCES, Context, Posed
from inference.fusion.types import RectifiedFrame
from inference.live.control import RunControl
from inference.live.counters import FAILED_FUSION, FAILED_INFERENCE, LiveCounters
from inference.live.handoff import Handoff, Inferred, Job, Slot


class InferenceStage:
    """See the module docstring. `rectifier`: a `capture.calib_files.RemapRectifier`;
    `T_sensor_cam`: hand-eye (4×4, mm); `nets`: a `inference.runtime.frame_nets.FrameNets`
    when a source needs the networks."""

    def __init__(self, *, pose: str, depth: str, nets: Any, rectifier: Any,
                 T_sensor_cam: np.ndarray, slot: Slot, to_fusion: Handoff[Inferred],
                 counters: LiveCounters, control: RunControl) -> None:  # fmt: skip
        context = Context(nets=nets)
        self.depth_source = DEPTH_SOURCES[depth](context)
        self.pose_source = POSE_SOURCES[pose](context)
        self.rectifier = rectifier
        self.T_cam_rect = np.asarray(rectifier.T_cam_rect, np.float64)
        self.T_sensor_rect = np.asarray(T_sensor_cam, np.float64) @ self.T_cam_rect
        self.K = np.asarray(rectifier.K, np.float64)
        self.baseline_mm = float(rectifier.baseline_mm)
        self.slot, self.to_fusion = slot, to_fusion
        self.counters, self.control = counters, control
        self._held: dict[int, tuple[int, dict[str, float]]] = {}  # index → receipt ns, ms

    @property
    def bridged(self) -> list[int]:
        """Frames whose pose bridged a tracking gap (``--pose hybrid``)."""
        return self.pose_source.bridged

    def run(self) -> None:
        """Until the slot is closed and empty, or a stage fails (see the module docstring)."""
        fusion_open = True
        try:
            while fusion_open and (job := self.slot.take()) is not None:
                try:
                    posed = self.infer(job)
                except BaseException:
                    self.counters.drop(FAILED_INFERENCE)
                    raise
                self.counters.inferred()
                fusion_open = self._to_fusion(posed)
            if fusion_open:
                self._to_fusion(self.pose_source.flush())
        except BaseException as exc:
            self.control.fail(exc)
        finally:
            self.counters.drop(FAILED_INFERENCE, len(self.slot.abandon()))
            self.counters.drop(FAILED_FUSION, len(self._held))
            self._held.clear()
            self.to_fusion.close()

    def infer(self, job: Job) -> list[Posed]:
        """Rectify, predict and pose one frame; the frames posed now (see the module
        docstring)."""
        frame, truth = job.synced.frame, job.truth
        ms: dict[str, float] = {
            "sync_wait": (job.t_synced_ns - job.t_received_ns) / 1e6,
            "slot_wait": (time.monotonic_ns() - job.t_synced_ns) / 1e6,
        }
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
        prediction = self.depth_source.predict(rect)
        ms.update(prediction.net_ms)
        self._held[rect.index] = (job.t_received_ns, ms)
        start = time.perf_counter()
        try:
            posed = self.pose_source.push(rect, prediction)
        except BaseException:
            del self._held[rect.index]  # counted where it failed, not as held
            raise
        if self.pose_source.needs_nets:
            ms["pose"] = (time.perf_counter() - start) * 1e3
        return posed

    def _to_fusion(self, posed: list[Posed]) -> bool:
        """Hand the posed frames to fusion, in order; False once fusion refuses (it failed):
        that frame and the rest are counted ``failed_fusion``."""
        for k, (frame, prediction, T_world_cam) in enumerate(posed):
            t_received_ns, ms = self._held.pop(frame.index)
            if not self.to_fusion.put(Inferred(frame, prediction, T_world_cam, t_received_ns, ms)):
                self.counters.drop(FAILED_FUSION, len(posed) - k)
                for later, _, _ in posed[k + 1 :]:
                    self._held.pop(later.index, None)
                return False
        return True
