"""The arrival queue in front of the live synchroniser (`ArrivalQueue`): both devices'
forwarder threads (`capture.arrivals`) put their arrivals on it in arrival order, the
synchroniser's thread takes them.

Bounded, never blocking the forwarders. When `max_frames` frames wait (the synchroniser's
thread fell behind: a starved or slow thread), the oldest waiting frame is let go and counted
(`frames_dropped`, the report's ``dropped.arrivals``); when `max_samples` tracker samples wait,
the oldest sample is let go (`samples_dropped`; the synchroniser then sees a gap in that tool's
frame numbers and counts it as ``dropped.tracker`` too). ``end`` and ``error`` are never let
go. Order is kept: what is let go is taken out, nothing is reordered. Frames still waiting when
the run stops reading are counted by the owner (`leftover_frames`).
"""

from __future__ import annotations

import collections
import queue
import threading

from capture.arrivals import Arrival

MAX_FRAMES = 16  # as the camera source's queue (`inference.live.devices.SOURCE_QUEUE`)
MAX_SAMPLES = 1024  # ~6 s of 4 tools at 40 Hz


class ArrivalQueue:
    """See the module docstring. `put` and `get` as a `queue.Queue`'s (`get` raises
    `queue.Empty` after `timeout` s)."""

    def __init__(self, max_frames: int = MAX_FRAMES, max_samples: int = MAX_SAMPLES) -> None:
        if max_frames < 1 or max_samples < 1:
            raise ValueError(f"ArrivalQueue: max_frames and max_samples must be >= 1, got "
                             f"{max_frames} and {max_samples}")  # fmt: skip
        self.limits = {"frame": max_frames, "sample": max_samples}
        self._items: collections.deque[Arrival] = collections.deque()
        self._waiting = collections.Counter[str]()
        self._dropped = collections.Counter[str]()
        self.peak_frames = 0
        self._cond = threading.Condition()

    def put(self, arrival: Arrival) -> None:
        kind = arrival[0]
        with self._cond:
            limit = self.limits.get(kind)
            if limit is not None and self._waiting[kind] >= limit:
                oldest = next(i for i, item in enumerate(self._items) if item[0] == kind)
                del self._items[oldest]
                self._waiting[kind] -= 1
                self._dropped[kind] += 1
            self._items.append(arrival)
            self._waiting[kind] += 1
            self.peak_frames = max(self.peak_frames, self._waiting["frame"])
            self._cond.notify()

    def get(self, timeout: float) -> Arrival:
        with self._cond:
            if not self._cond.wait_for(lambda: bool(self._items), timeout):
                raise queue.Empty
            arrival = self._items.popleft()
            self._waiting[arrival[0]] -= 1
            return arrival

    def leftover_frames(self) -> int:
        """Empty the queue; the frames that were still waiting."""
        with self._cond:
            frames = self._waiting["frame"]
            self._items.clear()
            self._waiting.clear()
            return frames

    @property
    def frames_dropped(self) -> int:
        with self._cond:
            return self._dropped["frame"]

    @property
    def samples_dropped(self) -> int:
        with self._cond:
            return self._dropped["sample"]
