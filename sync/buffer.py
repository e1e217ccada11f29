"""Bounded, time-indexed buffers: one per stream, memory fixed however long the run.

`PoseBuffer` keeps the last `capacity` tracker samples of one tool — filtered time, pose, state,
raw receipt and device frame — in preallocated numpy arrays laid out contiguously (a ring of
twice the capacity that is compacted when it reaches the end, amortised O(1) per append), so
that "the pose at t" is a `searchsorted` on a view with no copying. Memory is
``O(capacity)`` whatever happens: when the consumer stalls, the oldest samples are dropped and
counted; the consumer evicts what it no longer needs with `evict_before`.

`BoundedQueue` is the same promise for arbitrary items (frames waiting for their tracker
bracket): a deque of fixed length whose overflow is handed back to the caller, not lost silently.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Generic, TypeVar

import numpy as np

from sync.errors import BufferUsageError
from sync.interpolate import DEFAULT_MAX_GAP_NS, Refusal, SampleState, interpolate_poses

_NAN_POSE = np.full((4, 4), np.nan)


@dataclass(frozen=True)
class BufferStats:
    """`appended`: samples taken; `overflowed`: dropped because the buffer was full;
    `evicted`: removed by `evict_before`; `rejected`: not after the newest (duplicates or out
    of order); `size`: held now."""

    appended: int
    overflowed: int
    evicted: int
    rejected: int
    size: int


class PoseBuffer:
    """The last `capacity` samples of one tool, strictly increasing in `t_ns`."""

    def __init__(self, capacity: int = 256) -> None:
        if int(capacity) < 2:
            raise BufferUsageError(f"PoseBuffer capacity must be ≥ 2, got {capacity}")
        self.capacity = int(capacity)
        size = 2 * self.capacity
        self._t = np.zeros(size, np.int64)
        self._T = np.zeros((size, 4, 4))
        self._state = np.zeros(size, np.int8)
        self._receipt = np.zeros(size, np.int64)
        self._frame = np.zeros(size, np.int64)
        self._lo = 0
        self._hi = 0
        self._counts = dict.fromkeys(("appended", "overflowed", "evicted", "rejected"), 0)

    def __len__(self) -> int:
        return self._hi - self._lo

    def append(
        self,
        t_ns: int,
        T_world_sensor: np.ndarray | None,
        state: SampleState = SampleState.VALID,
        *,
        t_receipt_ns: int = 0,
        frame: int = 0,
    ) -> bool:
        """Add a sample after the newest; False (and counted) if it is not strictly after it.
        A None pose is stored as NaN and must not be VALID."""
        if T_world_sensor is None and state == SampleState.VALID:
            raise BufferUsageError("a VALID sample needs a pose")
        if self._hi > self._lo and t_ns <= self._t[self._hi - 1]:
            self._counts["rejected"] += 1
            return False
        if len(self) >= self.capacity:
            self._lo += 1
            self._counts["overflowed"] += 1
        if self._hi == len(self._t):
            n = len(self)
            for column in (self._t, self._T, self._state, self._receipt, self._frame):
                column[:n] = column[self._lo : self._hi]
            self._lo, self._hi = 0, n
        i = self._hi
        self._t[i] = t_ns
        self._T[i] = _NAN_POSE if T_world_sensor is None else T_world_sensor
        self._state[i] = state
        self._receipt[i] = t_receipt_ns
        self._frame[i] = frame
        self._hi += 1
        self._counts["appended"] += 1
        return True

    def evict_before(self, t_ns: int, keep: int = 1) -> int:
        """Drop samples before `t_ns`, keeping the last `keep` of them (the bracket's lower
        end); returns how many were dropped."""
        t = self.t_ns
        n_before = int(np.searchsorted(t, t_ns, side="left"))
        drop = max(0, n_before - keep)
        self._lo += drop
        self._counts["evicted"] += drop
        return drop

    @property
    def t_ns(self) -> np.ndarray:
        """Filtered sample times (a read-only view)."""
        view = self._t[self._lo : self._hi]
        view.flags.writeable = False
        return view

    @property
    def T_world_sensor(self) -> np.ndarray:
        return self._T[self._lo : self._hi]

    @property
    def state(self) -> np.ndarray:
        return self._state[self._lo : self._hi]

    @property
    def t_receipt_ns(self) -> np.ndarray:
        return self._receipt[self._lo : self._hi]

    @property
    def frame(self) -> np.ndarray:
        return self._frame[self._lo : self._hi]

    @property
    def newest_t_ns(self) -> int | None:
        return int(self._t[self._hi - 1]) if self._hi > self._lo else None

    def pose_at(
        self, t_ns: int, *, max_gap_ns: int = DEFAULT_MAX_GAP_NS
    ) -> tuple[np.ndarray | None, Refusal]:
        """The interpolated pose at `t_ns` (see `sync.interpolate`)."""
        poses, reasons = interpolate_poses(
            np.array([t_ns]), self.t_ns, self.T_world_sensor, self.state, max_gap_ns=max_gap_ns
        )
        reason = Refusal(int(reasons[0]))
        return (poses[0].copy() if reason is Refusal.OK else None), reason

    @property
    def stats(self) -> BufferStats:
        return BufferStats(**self._counts, size=len(self))


T = TypeVar("T")


class BoundedQueue(Generic[T]):
    """A FIFO of at most `capacity` items; `push` returns the item it had to push out, if any."""

    def __init__(self, capacity: int) -> None:
        if int(capacity) < 1:
            raise BufferUsageError(f"BoundedQueue capacity must be ≥ 1, got {capacity}")
        self.capacity = int(capacity)
        self._items: deque[T] = deque()
        self.overflowed = 0

    def push(self, item: T) -> T | None:
        self._items.append(item)
        if len(self._items) > self.capacity:
            self.overflowed += 1
            return self._items.popleft()
        return None

    def peek(self) -> T:
        return self._items[0]

    def pop(self) -> T:
        return self._items.popleft()

    def __len__(self) -> int:
        return len(self._items)

    def __bool__(self) -> bool:
        return bool(self._items)

    def __iter__(self) -> Iterator[T]:
        return iter(self._items)


__all__ = ["BoundedQueue", "BufferStats", "BufferUsageError", "PoseBuffer"]
