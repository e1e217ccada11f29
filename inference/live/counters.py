"""The counts of a live run: one typed record behind one lock (`LiveCounters`). Each count has
one writer, the stage that owns it; the status line and the report read a consistent copy
(`snapshot`, a frozen `LiveCounts`).

Every frame received is accounted for where it ended, so that these hold exactly at the end of
any run, failed ones included (`LiveCounts.balanced`)::

    frames_received = frames_synced
    frames_synced   = frames_inferred + dropped.busy + dropped.failed_inference
    frames_inferred = frames_fused + skipped by fusion (by reason) + dropped.failed_fusion

Drops by reason (`dropped`):

- ``busy``: replaced at the skip point in front of the networks (the only skip point);
- ``failed_inference`` / ``failed_fusion``: let go because a stage failed — the frame a stage
  raised on and those still waiting for it (0 unless the run failed);
- before the synchroniser, never received: ``camera`` (lost by the device, sequence gaps),
  ``camera_queue`` (dropped by the camera source's queue), ``arrivals`` (dropped by the
  bounded arrival queue in front of the synchroniser, or left in it when the run stopped);
- ``tracker``: tracker frames measured and never received by the synchroniser (gaps in each
  tool's frame numbers, end to end).
"""

from __future__ import annotations

import collections
import threading
from dataclasses import dataclass, field

# the reasons a frame past the synchroniser can be let go (see the module docstring)
BUSY, FAILED_INFERENCE, FAILED_FUSION = "busy", "failed_inference", "failed_fusion"


@dataclass(frozen=True)
class FusionProgress:
    """The open chunk, for the status line: its index, frames fused into it, blocks in use and
    their capacity."""

    chunk: int = 0
    frames_in_chunk: int = 0
    blocks: int = 0
    capacity: int = 0


@dataclass(frozen=True)
class LiveCounts:
    """A consistent copy of a run's counts (see the module docstring). Times are host
    `time.monotonic_ns()` (a replay maps its recorded times onto it); `first_frame_ns` and
    `last_frame_ns` are None until a frame is received."""

    frames_received: int = 0
    frames_synced: int = 0
    frames_inferred: int = 0
    frames_fused: int = 0
    samples: int = 0
    chunks: int = 0
    dropped: dict[str, int] = field(default_factory=dict)
    refused_by_sync: dict[str, int] = field(default_factory=dict)
    tracker_gaps: int = 0
    longest_tracker_gap_s: float = 0.0
    tracker_lost_at_ns: tuple[int, ...] = ()
    first_frame_ns: int | None = None
    last_frame_ns: int | None = None
    fusion: FusionProgress = field(default_factory=FusionProgress)

    def frames(self) -> dict[str, int]:
        """The four frame counts by name (``frames_received`` ... ``frames_fused``)."""
        names = ("frames_received", "frames_synced", "frames_inferred", "frames_fused")
        return {name: getattr(self, name) for name in names}

    def balanced(self, fusion_skipped: int) -> bool:
        """Whether the identities of the module docstring hold, with `fusion_skipped` frames
        skipped by fusion."""
        d = self.dropped
        return (self.frames_received == self.frames_synced
                and self.frames_synced == self.frames_inferred + d.get(BUSY, 0)
                + d.get(FAILED_INFERENCE, 0)
                and self.frames_inferred == self.frames_fused + fusion_skipped
                + d.get(FAILED_FUSION, 0))  # fmt: skip


class LiveCounters:
    """The mutable record (see the module docstring); every method takes the lock."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._received = self._synced = self._inferred = self._fused = 0
        self._samples = self._chunks = self._tracker_gaps = 0
        self._longest_gap_s = 0.0
        self._dropped: collections.Counter[str] = collections.Counter()
        self._refused: collections.Counter[str] = collections.Counter()
        self._lost_at_ns: list[int] = []
        self._first_frame_ns: int | None = None
        self._last_frame_ns: int | None = None
        self._fusion = FusionProgress()

    # -- the synchroniser's thread ----------------------------------------------------------
    def frame_received(self, t_host_ns: int) -> None:
        """A frame reached the synchroniser, received by its device at `t_host_ns`."""
        with self._lock:
            self._received += 1
            if self._first_frame_ns is None:
                self._first_frame_ns = t_host_ns
            self._last_frame_ns = t_host_ns

    def sample_received(self, lost_before: int, t_ns: int) -> None:
        """A tracker sample reached the synchroniser, `lost_before` of its tool's frames
        missing before it (counted ``tracker``, at `t_ns`)."""
        with self._lock:
            self._samples += 1
            if lost_before:
                self._dropped["tracker"] += lost_before
                self._lost_at_ns.append(t_ns)

    def sensor_gap(self, gap_s: float, counted: bool) -> None:
        """The time between two samples of the camera's tool; `counted`: long enough to count
        as a gap."""
        with self._lock:
            self._tracker_gaps += counted
            self._longest_gap_s = max(self._longest_gap_s, gap_s)

    def synced(self, refusal: str | None) -> None:
        """A frame left the synchroniser, with a pose or refused for `refusal`."""
        with self._lock:
            self._synced += 1
            if refusal is not None:
                self._refused[refusal] += 1

    def drop(self, reason: str, n: int = 1) -> None:
        """`n` frames dropped for `reason` (see the module docstring)."""
        if n:
            with self._lock:
                self._dropped[reason] += n

    def set_drops(self, reason: str, n: int) -> None:
        """The drops of `reason` are `n` (a device's own count, read when it stopped)."""
        with self._lock:
            self._dropped[reason] = n

    # -- the stages -------------------------------------------------------------------------
    def inferred(self) -> None:
        with self._lock:
            self._inferred += 1

    def fused(self, total: int, progress: FusionProgress) -> None:
        """The fusion stage has fused `total` frames; its open chunk is `progress`."""
        with self._lock:
            self._fused, self._fusion = total, progress

    def chunk_done(self) -> None:
        with self._lock:
            self._chunks += 1

    def snapshot(self) -> LiveCounts:
        with self._lock:
            return LiveCounts(
                frames_received=self._received, frames_synced=self._synced,
                frames_inferred=self._inferred, frames_fused=self._fused,
                samples=self._samples, chunks=self._chunks,
                dropped={k: v for k, v in self._dropped.items() if v},
                refused_by_sync=dict(self._refused), tracker_gaps=self._tracker_gaps,
                longest_tracker_gap_s=self._longest_gap_s,
                tracker_lost_at_ns=tuple(self._lost_at_ns),
                first_frame_ns=self._first_frame_ns, last_frame_ns=self._last_frame_ns,
                fusion=self._fusion,
            )  # fmt: skip
