"""Replay of a recorded session's frames as a `StereoSource`, and a small writer for such folders.

Layout (DESIGN.md §6, the frame part)::

    <session>/frames.csv        index,t_ns,t_device_ns,sequence,dropped_before
    <session>/left/NNNNNN.png   <session>/right/NNNNNN.png      (6-digit index, lossless)

`ReplaySource` delivers the frames with their *recorded* times and counters (so that whatever
consumes them sees exactly what the live run saw), at the recorded pace (`t_ns` differences,
scaled by `speed`) or as fast as possible (`realtime=False`). A missing or unreadable file, or a
malformed row, is an `EndoscopeReplayError` naming the file (and the line and field). A last
line without its newline is a row torn by a crash and is ignored; a torn row elsewhere is not.

`SessionFramesWriter` writes that layout (append-only, each CSV row flushed after both images
are on disk), refusing to write into a folder that already holds frames.
"""

from __future__ import annotations

import csv
import io
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from hw.endoscope.errors import EndoscopeReplayError, EndoscopeUsageError
from hw.endoscope.source import StereoFrame, StereoSource

FRAMES_CSV = "frames.csv"
COLUMNS = ("index", "t_ns", "t_device_ns", "sequence", "dropped_before")


def image_path(session: Path, eye: str, index: int) -> Path:
    return Path(session) / eye / f"{index:06d}.png"


@dataclass(frozen=True)
class FrameRecord:
    """One row of frames.csv."""

    index: int
    t_ns: int
    t_device_ns: int
    sequence: int
    dropped_before: int


def read_frames_csv(session: Path) -> list[FrameRecord]:
    """The rows of `<session>/frames.csv`, checked (header, integer fields, increasing index)."""
    path = Path(session) / FRAMES_CSV
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError as exc:
        raise EndoscopeReplayError(f"{path}: missing (not a recorded session?)") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise EndoscopeReplayError(f"{path}: cannot read: {exc}") from exc
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
        lines = lines[:-1]  # torn by a crash while appending
    rows = list(csv.reader(io.StringIO("".join(lines))))
    if not rows or tuple(rows[0]) != COLUMNS:
        got = rows[0] if rows else "nothing"
        raise EndoscopeReplayError(f"{path}: header must be {','.join(COLUMNS)}, got {got}")
    records: list[FrameRecord] = []
    for line_no, row in enumerate(rows[1:], start=2):
        if len(row) != len(COLUMNS):
            raise EndoscopeReplayError(
                f"{path}: line {line_no} has {len(row)} fields, expected {len(COLUMNS)}: {row}"
            )
        values = []
        for name, value in zip(COLUMNS, row, strict=True):
            try:
                values.append(int(value))
            except ValueError as exc:
                raise EndoscopeReplayError(
                    f"{path}: line {line_no}, field {name}: {value!r} is not an integer"
                ) from exc
        record = FrameRecord(*values)
        if records and record.index <= records[-1].index:
            raise EndoscopeReplayError(
                f"{path}: line {line_no}, field index: {record.index} does not follow "
                f"{records[-1].index}"
            )
        if record.index < 0 or record.dropped_before < 0:
            raise EndoscopeReplayError(f"{path}: line {line_no}: negative index or drop count")
        records.append(record)
    return records


def load_image(path: Path) -> np.ndarray:
    """A uint8 BGR image from a PNG, or an error naming the file."""
    if not path.is_file():
        raise EndoscopeReplayError(f"{path}: missing")
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise EndoscopeReplayError(f"{path}: not a readable image")
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise EndoscopeReplayError(
            f"{path}: expected uint8 BGR (H, W, 3), got {image.dtype} {image.shape}"
        )
    return image


class ReplaySource(StereoSource):
    """Plays `<session>` (see the module docstring). `speed` scales the pace (2 = twice as
    fast); `realtime=False` delivers as fast as the consumer and the queue allow."""

    def __init__(
        self,
        session: str | Path,
        *,
        realtime: bool = True,
        speed: float = 1.0,
        queue_size: int = 4,
    ) -> None:
        super().__init__(queue_size=queue_size, name=f"replay:{session}")
        if speed <= 0:
            raise EndoscopeUsageError(f"speed must be positive, got {speed!r}")
        self.session = Path(session)
        self.realtime = realtime
        self.speed = float(speed)
        self.records: list[FrameRecord] = []
        self._next = 0
        self._start_host_ns = 0

    def _open(self) -> None:
        self.records = read_frames_csv(self.session)
        self._next = 0
        self._start_host_ns = time.monotonic_ns()

    def __len__(self) -> int:
        return len(self.records)

    def _capture(self, stop: threading.Event) -> StereoFrame | None:
        if self._next >= len(self.records):
            return None
        record = self.records[self._next]
        self._next += 1
        left = load_image(image_path(self.session, "left", record.index))
        right = load_image(image_path(self.session, "right", record.index))
        if left.shape != right.shape:
            raise EndoscopeReplayError(
                f"{self.session}: frame {record.index}: left {left.shape} and right "
                f"{right.shape} differ in size"
            )
        if self.realtime:
            offset_ns = (record.t_ns - self.records[0].t_ns) / self.speed
            due_ns = self._start_host_ns + offset_ns
            remaining_s = (due_ns - time.monotonic_ns()) / 1e9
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


class SessionFramesWriter:
    """Writes frames into `<session>` in the replay layout. Constructing does no I/O; `open()`
    creates the folders (refusing a folder that already has a frames.csv)."""

    def __init__(self, session: str | Path) -> None:
        self.session = Path(session)
        self.count = 0
        self._csv: io.TextIOWrapper | None = None

    def open(self) -> SessionFramesWriter:
        path = self.session / FRAMES_CSV
        if path.exists():
            raise EndoscopeUsageError(f"{path}: exists; a recording is never overwritten")
        for eye in ("left", "right"):
            (self.session / eye).mkdir(parents=True, exist_ok=True)
        self._csv = path.open("x", encoding="utf-8", newline="")
        self._csv.write(",".join(COLUMNS) + "\n")
        self._csv.flush()
        return self

    def write(self, frame: StereoFrame) -> int:
        """Append one frame; its index."""
        if self._csv is None:
            raise EndoscopeUsageError(f"{self.session}: write() before open()")
        index = self.count
        for eye, image in (("left", frame.left), ("right", frame.right)):
            path = image_path(self.session, eye, index)
            if not cv2.imwrite(str(path), image):
                raise EndoscopeReplayError(f"{path}: could not be written")
        row = (index, frame.t_ns, frame.t_device_ns, frame.sequence, frame.dropped_before)
        self._csv.write(",".join(str(int(v)) for v in row) + "\n")
        self._csv.flush()
        self.count += 1
        return index

    def close(self) -> None:
        csv_file, self._csv = self._csv, None
        if csv_file is not None:
            csv_file.close()

    def __enter__(self) -> SessionFramesWriter:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()
