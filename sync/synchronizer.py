"""The synchroniser: tracker samples and stereo frames in, frames with a pose at their time out.

Pure logic driven by arrival events — no threads, no clock reads — so it runs the same on a
live rig, a replayed session and synthetic arrays. Feed it every `ToolSample` and every
`StereoFrame` in the order they arrived (`on_sample`, `on_frame`; `merge_by_arrival` restores
that order from streams recorded apart); each call returns the `SyncedFrame`s that became
ready, always in frame order.

Times. Each stream has its own `ClockModel`: tracker samples are mapped by the Aurora's frame
number, frames by the V4L2 sequence number (or the buffer timestamp), so both carry filtered
host times. A frame's pose is the tracker's pose at ``t_frame + offset_ns`` — `offset_ns` is the
camera↔tracker latency difference (`sync.temporal` estimates it): positive when the camera's
filtered times run *earlier* than the moments they show on the tracker's timeline. That time is
the frame's `t_ns` in the output, the common clock of everything downstream.

Waiting. A frame is released as soon as a tracker sample at or after its time has arrived (the
bracket is complete), or when the newest arrival on either stream is `max_wait_ns` past the
frame's receipt (the tracker is late or stalled: the frame goes out refused, NO_SAMPLE_AFTER),
or when more than `max_pending` frames wait. `advance(now_ns)` lets an owner with a clock
release frames when nothing arrives at all; `flush()` releases everything at the end of a
stream. So the output depends only on each stream's own order, not on how the two streams
interleave, as long as every tracker sample arrives within `max_wait_ns` of the frames it
brackets.

Memory is bounded: one `PoseBuffer` (the chosen tool's samples, evicted once no pending frame
can need them), at most `max_pending` frames, and clock models with fixed windows.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from hw.endoscope.source import StereoFrame
from hw.ndi.sample import ToolSample
from sync.buffer import BoundedQueue, PoseBuffer
from sync.clock import ClockModel, ClockSample, camera_clock, ndi_clock
from sync.errors import SyncUsageError
from sync.interpolate import DEFAULT_MAX_GAP_NS, Refusal, SampleState


@dataclass(frozen=True, slots=True, eq=False)
class SyncedFrame:
    """A frame with the tool's pose at its time, or None and why not.

    `t_ns`: the frame's time on the common clock (filtered camera time + offset). `frame`: the
    frame as delivered (raw receipt in `frame.t_ns`, device time, sequence). `reason`: OK when
    `T_world_sensor` is given, otherwise the `Refusal`. `clock`: the frame's clock sample
    (raw and filtered times, counter, segment).
    """

    t_ns: int
    frame: StereoFrame
    T_world_sensor: np.ndarray | None
    reason: Refusal
    clock: ClockSample | None = None


@dataclass(frozen=True)
class SyncStats:
    """Counts: samples and frames taken, frames emitted, refused frames by reason, frames
    released by the wait bound, and the pose buffer's state."""

    samples: int
    samples_used: int
    frames: int
    emitted: int
    refused: dict[str, int]
    timed_out: int
    forced: int
    buffered_samples: int
    pending_frames: int


@dataclass
class _Pending:
    frame: StereoFrame
    clock: ClockSample
    t_query_ns: int
    deadline_ns: int


@dataclass
class _Counts:
    samples: int = 0
    samples_used: int = 0
    frames: int = 0
    emitted: int = 0
    timed_out: int = 0
    forced: int = 0
    refused: Counter[str] = field(default_factory=Counter)


class Synchronizer:
    """See the module docstring.

    `handle`: the tool whose pose is wanted (None: the first handle seen). `offset_ns`: the
    camera↔tracker offset. `max_wait_ns`: how long past a frame's receipt to wait for its
    tracker bracket. `max_gap_ns`: the widest bracket bridged. `camera_counter`: ``sequence``
    or ``device_ns`` (the frame's `t_device_ns`). `tracker_clock`, `camera_clock`: models to use
    instead of the defaults (`ndi_clock()`, `camera_clock(camera_period_ns)`).
    """

    def __init__(
        self,
        *,
        handle: int | None = None,
        offset_ns: int = 0,
        max_wait_ns: int = 100_000_000,
        max_gap_ns: int = DEFAULT_MAX_GAP_NS,
        max_pending: int = 16,
        buffer_capacity: int = 256,
        camera_period_ns: int = 40_000_000,
        camera_counter: Literal["sequence", "device_ns"] = "sequence",
        tracker_clock: ClockModel | None = None,
        camera_clock_model: ClockModel | None = None,
    ) -> None:
        if max_wait_ns < 0:
            raise SyncUsageError(f"max_wait_ns must be ≥ 0, got {max_wait_ns}")
        if camera_counter not in ("sequence", "device_ns"):
            raise SyncUsageError(
                f"camera_counter must be sequence or device_ns, got {camera_counter!r}"
            )
        self.handle = handle
        self.offset_ns = int(offset_ns)
        self.max_wait_ns = int(max_wait_ns)
        self.max_gap_ns = int(max_gap_ns)
        self.camera_counter = camera_counter
        self.tracker_clock = tracker_clock or ndi_clock()
        if camera_clock_model is None:
            camera_clock_model = (
                camera_clock(camera_period_ns)
                if camera_counter == "sequence"
                else ClockModel(1.0, name="camera-device-ns")
            )
        self.camera_clock = camera_clock_model
        self.poses = PoseBuffer(buffer_capacity)
        self._pending: BoundedQueue[_Pending] = BoundedQueue(max_pending)
        self._now_ns: int | None = None
        self._counts = _Counts()

    # -- events -----------------------------------------------------------------------------
    def on_sample(self, sample: ToolSample) -> list[SyncedFrame]:
        """A tracker sample arrived (any tool: every one feeds the tracker's clock)."""
        self._counts.samples += 1
        self._tick(sample.t_ns)
        clock = self.tracker_clock.update(sample.frame, sample.t_ns)
        if self.handle is None:
            self.handle = sample.handle
        if sample.handle == self.handle:
            if not sample.valid:
                state = SampleState.INVALID
            elif sample.out_of_volume:
                state = SampleState.OUT_OF_VOLUME
            else:
                state = SampleState.VALID
            pose = sample.T_world_sensor
            if pose is None and state is SampleState.VALID:  # pragma: no cover - defensive
                state = SampleState.INVALID
            if self.poses.append(
                clock.t_ns, pose, state, t_receipt_ns=sample.t_ns, frame=sample.frame
            ):
                self._counts.samples_used += 1
        return self._release()

    def on_frame(self, frame: StereoFrame) -> list[SyncedFrame]:
        """A stereo frame arrived."""
        self._counts.frames += 1
        self._tick(frame.t_ns)
        counter = frame.sequence if self.camera_counter == "sequence" else frame.t_device_ns
        clock = self.camera_clock.update(counter, frame.t_ns)
        pending = _Pending(frame, clock, clock.t_ns + self.offset_ns, frame.t_ns + self.max_wait_ns)
        out: list[SyncedFrame] = []
        if len(self._pending) >= self._pending.capacity:
            self._counts.forced += 1
            out.append(self._resolve(self._pending.pop()))
        self._pending.push(pending)
        out.extend(self._release())
        return out

    def advance(self, now_ns: int) -> list[SyncedFrame]:
        """Time passed with nothing arriving (an owner with a clock calls this)."""
        self._tick(now_ns)
        return self._release()

    def flush(self) -> list[SyncedFrame]:
        """End of the streams: release every pending frame with what there is."""
        out = []
        while self._pending:
            out.append(self._resolve(self._pending.pop()))
        return out

    @property
    def stats(self) -> SyncStats:
        c = self._counts
        return SyncStats(
            samples=c.samples,
            samples_used=c.samples_used,
            frames=c.frames,
            emitted=c.emitted,
            refused=dict(c.refused),
            timed_out=c.timed_out,
            forced=c.forced,
            buffered_samples=len(self.poses),
            pending_frames=len(self._pending),
        )

    # -- internals --------------------------------------------------------------------------
    def _tick(self, t_ns: int) -> None:
        if self._now_ns is None or t_ns > self._now_ns:
            self._now_ns = int(t_ns)

    def _release(self) -> list[SyncedFrame]:
        out = []
        newest = self.poses.newest_t_ns
        while self._pending:
            head = self._pending.peek()
            if newest is not None and newest >= head.t_query_ns:
                out.append(self._resolve(self._pending.pop()))
            elif self._now_ns is not None and self._now_ns >= head.deadline_ns:
                self._counts.timed_out += 1
                out.append(self._resolve(self._pending.pop()))
            else:
                break
        return out

    def _resolve(self, pending: _Pending) -> SyncedFrame:
        pose, reason = self.poses.pose_at(pending.t_query_ns, max_gap_ns=self.max_gap_ns)
        self._counts.emitted += 1
        if reason is not Refusal.OK:
            self._counts.refused[reason.name] += 1
        # samples before this frame's bracket are needed by no later frame
        self.poses.evict_before(pending.t_query_ns, keep=1)
        return SyncedFrame(pending.t_query_ns, pending.frame, pose, reason, pending.clock)


def merge_by_arrival(*streams: list) -> list:
    """Events of several recorded streams (each in its own arrival order, with receipt times
    `t_ns`) in receipt order, as a live consumer saw them (stable: ties keep stream order)."""
    keyed = [(item.t_ns, k, i, item) for k, s in enumerate(streams) for i, item in enumerate(s)]
    keyed.sort(key=lambda e: (e[0], e[1], e[2]))
    return [e[3] for e in keyed]


__all__ = ["SyncStats", "SyncUsageError", "SyncedFrame", "Synchronizer", "merge_by_arrival"]
