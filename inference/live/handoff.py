"""What passes between the live stages, and the two buffers that pass it.

- `Slot`, in front of the networks: the pipeline's one skip point. It holds one `Job`; a job
  offered while another waits replaces it (the older is counted ``busy`` by the caller).
- `Handoff`, between the later stages: a bounded queue that waits rather than drops.

Both end the same two ways: the producer `close`s (the consumer takes what is left, then gets
None), or a failed consumer `abandon`s (it gets back what was waiting, to count; every later
offer or put is refused, so that the producer counts that frame too and stops). Waiting is on
a condition, woken by the other side, never by polling.
"""

from __future__ import annotations

import collections
import threading
from dataclasses import dataclass
from typing import Any, Generic, Literal, TypeVar

import numpy as np

from inference.fusion.types import Prediction, RectifiedFrame
from sync.synchronizer import SyncedFrame

T = TypeVar("T")


@dataclass
class Job:
    """A synchronised frame on its way to the networks: the frame and its tracker pose, the
    simulator's truth (or None), when its device delivered it and when it left the
    synchroniser (host `time.monotonic_ns`)."""

    synced: SyncedFrame
    truth: Any
    t_received_ns: int
    t_synced_ns: int


@dataclass
class Inferred:
    """A frame past the networks, on its way to fusion: the rectified frame, the prediction,
    the pose to fuse it with (rectified camera, mm; None: none), its receipt time (host ns)
    and each stage's ms so far."""

    frame: RectifiedFrame
    prediction: Prediction
    T_world_cam: np.ndarray | None
    t_received_ns: int
    stage_ms: dict[str, float]


Offer = Literal["waiting", "replaced", "refused"]


class Slot:
    """The skip point (see the module docstring)."""

    def __init__(self) -> None:
        self._job: Job | None = None
        self._closed = self._abandoned = False
        self._cond = threading.Condition()

    def offer(self, job: Job) -> Offer:
        """Put `job` in the slot: ``waiting`` (the slot was empty), ``replaced`` (the job that
        waited is let go: busy) or ``refused`` (the consumer abandoned the slot)."""
        with self._cond:
            if self._abandoned:
                return "refused"
            replaced, self._job = self._job, job
            self._cond.notify_all()
            return "waiting" if replaced is None else "replaced"

    def wait_taken(self) -> None:
        """Until the slot is empty (taken or abandoned)."""
        with self._cond:
            self._cond.wait_for(lambda: self._job is None)

    def take(self) -> Job | None:
        """The waiting job, waiting for one; None once closed and empty, or abandoned."""
        with self._cond:
            self._cond.wait_for(lambda: self._job is not None or self._closed or self._abandoned)
            job, self._job = self._job, None
            self._cond.notify_all()
            return None if self._abandoned else job

    def close(self) -> None:
        """No more jobs will be offered."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def abandon(self) -> list[Job]:
        """The consumer stops: what waited (to be counted), and every later offer refused."""
        with self._cond:
            self._abandoned = True
            job, self._job = self._job, None
            self._cond.notify_all()
            return [] if job is None else [job]


class Handoff(Generic[T]):
    """A bounded queue between two stages (see the module docstring); `capacity` None: no
    bound (the closed chunks, a few per run)."""

    def __init__(self, capacity: int | None = None) -> None:
        self.capacity = capacity
        self._items: collections.deque[T] = collections.deque()
        self._closed = self._abandoned = False
        self._cond = threading.Condition()

    def put(self, item: T) -> bool:
        """Add `item`, waiting for room; False when the consumer abandoned the queue (the
        item is not taken)."""
        with self._cond:
            self._cond.wait_for(lambda: self._abandoned or self.capacity is None
                                or len(self._items) < self.capacity)  # fmt: skip
            if self._abandoned:
                return False
            self._items.append(item)
            self._cond.notify_all()
            return True

    def get(self) -> T | None:
        """The oldest item, waiting for one; None once closed and empty."""
        with self._cond:
            self._cond.wait_for(lambda: bool(self._items) or self._closed)
            if not self._items:
                return None
            item = self._items.popleft()
            self._cond.notify_all()
            return item

    def close(self) -> None:
        """The producer is done."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def abandon(self) -> list[T]:
        """The consumer stops: what waited (to be counted), and every later put refused."""
        with self._cond:
            self._abandoned = True
            items, self._items = list(self._items), collections.deque()
            self._cond.notify_all()
            return items
