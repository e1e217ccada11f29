"""Replay of a recorded session's frames as a `hw.endoscope.source.StereoSource`.

`ReplaySource` reads frames.csv and the raw ``left/``, ``right/`` PNGs through `capture.layout`
(which owns them) and delivers the frames with their *recorded* times and counters, so that
whatever consumes them sees exactly what the live run saw: at the recorded pace (`t_ns`
differences, scaled by `speed`) or as fast as possible (``realtime=False``). A missing or
unreadable file, or a malformed row, is a `SessionFormatError` naming the file (and the line
and field); a last line torn by a crash is ignored, as by every reader of the session.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

from capture import layout
from capture.session_errors import SessionFormatError, SessionUsageError
from hw.endoscope.source import StereoFrame, StereoSource


class ReplaySource(StereoSource):
    """Plays the session at `session` (see the module docstring). `speed` scales the pace (2 =
    twice as fast); ``realtime=False`` delivers as fast as the consumer and the queue allow.
    Constructing reads nothing; `open()` reads frames.csv."""

    def __init__(
        self,
        session: str | Path,
        *,
        realtime: bool = True,
        speed: float = 1.0,
        queue_size: int = 4,
    ) -> None:
        if speed <= 0:
            raise SessionUsageError(f"ReplaySource: speed must be positive, got {speed!r}")
        super().__init__(queue_size=queue_size, name=f"replay:{session}")
        self.session = Path(session)
        self.realtime = realtime
        self.speed = float(speed)
        self.records: list[layout.FrameRecord] = []
        self._next = 0
        self._start_host_ns = 0

    def _open(self) -> None:
        self.records = layout.read_frames_csv(self.session)
        self._next = 0
        self._start_host_ns = time.monotonic_ns()

    def __len__(self) -> int:
        return len(self.records)

    def _capture(self, stop: threading.Event) -> StereoFrame | None:
        if self._next >= len(self.records):
            return None
        record = self.records[self._next]
        self._next += 1
        left, right = layout.read_frame_pair(self.session, record.index)
        if left.shape != right.shape:
            raise SessionFormatError(
                f"{self.session}: frame {record.index}: left {left.shape} and right "
                f"{right.shape} differ in size"
            )
        if self.realtime:
            offset_ns = (record.t_ns - self.records[0].t_ns) / self.speed
            remaining_s = (self._start_host_ns + offset_ns - time.monotonic_ns()) / 1e9
            if remaining_s > 0 and stop.wait(remaining_s):
                return None
        return StereoFrame(
            left=left,
            right=right,
            t_ns=record.t_ns,
            t_device_ns=record.t_device_ns,
            sequence=record.sequence,
            dropped_before=record.dropped_before,
            eye_skew_ns=0,
        )
