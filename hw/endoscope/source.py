"""The stereo source interface: frames with their provenance, delivered without blocking the
producer.

A `StereoSource` owns one capture thread that calls the subclass's `_capture` hook and pushes
each frame into a bounded queue. The consumer reads with `read(timeout)` or by iterating. When the
consumer falls behind, the *oldest* queued frame is dropped and counted, so the producer never
waits and what the consumer gets is always the freshest the queue holds. Frames missing before a
delivered frame — lost by the device (sequence gaps) or by the queue — are added up in that
frame's `dropped_before`, so that for a single device `sequence - previous.sequence - 1 ==
dropped_before` always holds.

An exception in the capture thread ends it; frames queued before the failure are still delivered
and the exception is then raised to the consumer by `read` (the same object, so its type and
chain are kept). Lifecycle::

    created --open()--> open --close()--> closed      (close() is idempotent, also on a
                 \\--(open fails: resources released)--> closed      half-opened source)

Template method, as in python-can's bus: public `open`/`read`/`close` do the threading,
queueing and accounting; subclasses implement `_open`, `_capture(stop)` and `_close`.
"""

from __future__ import annotations

import collections
import dataclasses
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from types import TracebackType

import numpy as np

from hw.endoscope.errors import (
    EndoscopeEndOfStream,
    EndoscopeTimeoutError,
    EndoscopeUsageError,
)

# How long `close()` waits for a capture thread that does not honour `stop` (a bug if reached).
_JOIN_TIMEOUT_S = 10.0


@dataclass(frozen=True, eq=False)
class StereoFrame:
    """One stereo pair as delivered by a source.

    `left`, `right`: uint8 BGR images (H, W, 3). `t_ns`: host `time.monotonic_ns()` on receipt.
    `t_device_ns`: the device's own timestamp (V4L2: the driver's buffer timestamp, which is
    CLOCK_MONOTONIC; simulator: its drifting device clock). `sequence`: the device's frame
    counter. `dropped_before`: frames missing between the previous delivered frame and this one
    (device drops plus queue drops). `eye_skew_ns`: right eye's timestamp minus left's, for two
    separate devices (0 for a single side-by-side device). `encoded`: the JPEG bytes as an
    MJPG camera sent them, which `left` and `right` decode (the lossless record of such a
    camera, which a recorder keeps as it came): (left, right) from two devices, or (one JPEG,)
    holding both eyes as `layout` says ("side-by-side" or "top-bottom"); None from a raw source.
    """

    left: np.ndarray
    right: np.ndarray
    t_ns: int
    t_device_ns: int
    sequence: int
    dropped_before: int = 0
    eye_skew_ns: int = 0
    encoded: tuple[bytes, ...] | None = None
    layout: str | None = None


@dataclass(frozen=True)
class SourceStats:
    """Counters of a source, a consistent snapshot.

    `delivered`: frames returned by `read`. `dropped_by_consumer`: frames the queue discarded
    because the consumer was slow. `dropped_by_device`: frames missing before the queue
    (sequence gaps, error buffers, frames that could not be paired with the other eye).
    `queued`: frames waiting now.
    """

    delivered: int = 0
    dropped_by_consumer: int = 0
    dropped_by_device: int = 0
    queued: int = 0


class StereoSource:
    """Base of every stereo source (V4L2, replay, simulator). See the module docstring.

    Subclasses implement:
      - `_open()`: acquire resources (may raise; `_close` is then called);
      - `_capture(stop) -> StereoFrame | None`: block until the next frame and return it with
        `dropped_before` set to the frames the device lost before it; return None at the end of
        the stream; return promptly (None or a frame) once `stop` is set;
      - `_close()`: release everything, safe after a partial `_open`;
      - `_wake_capture()` (optional): wake a `_capture` blocked in a system call.
    """

    def __init__(self, *, queue_size: int = 4, name: str | None = None) -> None:
        if int(queue_size) < 1:
            raise EndoscopeUsageError(f"queue_size must be at least 1, got {queue_size!r}")
        self.queue_size = int(queue_size)
        self.name = name or type(self).__name__
        self._cond = threading.Condition()
        self._queue: collections.deque[StereoFrame] = collections.deque()
        self._carry = 0  # frames dropped by the queue, owed to the next delivered frame
        self._delivered = 0
        self._dropped_by_consumer = 0
        self._dropped_by_device = 0
        self._error: BaseException | None = None
        self._finished = False  # capture thread has ended (end of stream, error or stop)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._state = "created"

    # -- lifecycle ----------------------------------------------------------------------------
    def open(self) -> StereoSource:
        if self._state != "created":
            raise EndoscopeUsageError(f"{self.name}: open() on a source that is {self._state}")
        self._state = "opening"
        try:
            self._open()
        except BaseException:
            self._state = "closed"
            self._close()
            raise
        self._thread = threading.Thread(target=self._run, name=f"{self.name}-capture", daemon=False)
        self._state = "open"
        self._thread.start()
        return self

    def close(self) -> None:
        if self._state == "closed":
            return
        self._state = "closed"
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None:
            self._wake_capture()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(_JOIN_TIMEOUT_S)
        self._close()

    def stop_capture(self) -> None:
        """Capture no more frames, from now: the frames already queued stay readable, then
        `read` says end of stream, and the counts (`stats`) stop at what was captured until
        now (frames the device drops later are not this source's to count). `close()` still
        releases the device. Idempotent; nothing to do before `open()`."""
        self._stop.set()
        if self._thread is not None:
            self._wake_capture()

    @property
    def is_open(self) -> bool:
        return self._state == "open"

    def __enter__(self) -> StereoSource:
        # `with source:` opens it; `with source.open():` finds it open already
        return self if self._state == "open" else self.open()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -- consumer side ------------------------------------------------------------------------
    def read(self, timeout: float | None = None) -> StereoFrame:
        """The oldest queued frame, waiting up to `timeout` seconds (None: forever).

        Raises `EndoscopeTimeoutError` when none came in time, `EndoscopeEndOfStream` after the
        last frame, and the capture thread's own exception once the frames queued before it
        have been delivered.
        """
        if self._state != "open":
            raise EndoscopeUsageError(f"{self.name}: read() on a source that is {self._state}")
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while not self._queue:
                if self._error is not None:
                    raise self._error
                if self._finished:
                    raise EndoscopeEndOfStream(f"{self.name}: end of stream")
                if self._state != "open":
                    raise EndoscopeUsageError(f"{self.name}: closed while reading")
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    raise EndoscopeTimeoutError(f"{self.name}: no frame within {timeout} s")
                self._cond.wait(remaining)
            frame = self._queue.popleft()
            if self._carry:
                frame = dataclasses.replace(
                    frame, dropped_before=frame.dropped_before + self._carry
                )
                self._carry = 0
            self._delivered += 1
            return frame

    def __iter__(self) -> Iterator[StereoFrame]:
        while True:
            try:
                yield self.read()
            except EndoscopeEndOfStream:
                return

    @property
    def stats(self) -> SourceStats:
        with self._cond:
            return SourceStats(
                delivered=self._delivered,
                dropped_by_consumer=self._dropped_by_consumer,
                dropped_by_device=self._dropped_by_device,
                queued=len(self._queue),
            )

    def wait_finished(self, timeout: float | None = None) -> bool:
        """Wait until the capture thread has ended (end of stream, error or close); True if it
        has. Frames it queued are still readable."""
        if self._thread is None:
            return self._state != "open"
        self._thread.join(timeout)
        return not self._thread.is_alive()

    # -- producer side ------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                frame = self._capture(self._stop)
                if frame is None or self._stop.is_set():  # one in flight at the stop: not kept
                    break
                self._push(frame)
        except BaseException as exc:  # surfaced to the consumer by read()
            with self._cond:
                self._error = exc
        finally:
            with self._cond:
                self._finished = True
                self._cond.notify_all()

    def _push(self, frame: StereoFrame) -> None:
        with self._cond:
            self._dropped_by_device += frame.dropped_before
            if len(self._queue) >= self.queue_size:
                oldest = self._queue.popleft()
                self._dropped_by_consumer += 1
                self._carry += oldest.dropped_before + 1
            self._queue.append(frame)
            self._cond.notify_all()

    # -- hooks ----------------------------------------------------------------------------------
    def _open(self) -> None:  # pragma: no cover - trivial default
        pass

    def _capture(self, stop: threading.Event) -> StereoFrame | None:
        raise NotImplementedError

    def _wake_capture(self) -> None:
        """Wake a `_capture` blocked in a system call so that it sees `stop` (default: none)."""

    def _close(self) -> None:  # pragma: no cover - trivial default
        pass


LAYOUTS = ("side-by-side", "top-bottom")
"""How one device's frame can pack both eyes (`split_packed`)."""


def split_packed(image: np.ndarray, layout: str) -> tuple[np.ndarray, np.ndarray]:
    """The two eyes of one packed stereo image: ``side-by-side`` (left half, right half) or
    ``top-bottom`` (top half, bottom half)."""
    if layout == "side-by-side":
        half = image.shape[1] // 2
        return image[:, :half], image[:, half:]
    half = image.shape[0] // 2
    return image[:half], image[half:]
