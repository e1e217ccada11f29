"""Replay of a recorded session (`capture.replay`): the frames the recorder wrote come back
identically, at the recorded pace, and a damaged session is an error naming the file."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from capture.calibration.inputs import read_image_pairs
from capture.layout import read_frames_csv
from capture.replay import ReplaySource
from capture.session import RecorderConfig, SessionRecorder
from capture.session_errors import SessionFormatError, SessionUsageError
from hw.endoscope.source import StereoFrame

PERIOD_NS = 40_000_000


def make_frames(n: int, seed: int = 0, shape: tuple[int, int, int] = (48, 64, 3)) -> list:
    """`n` frames of noise, 40 ms apart (with µs jitter), two frames lost before the fourth."""
    rng = np.random.default_rng(seed)
    frames = []
    sequence = 100
    for i in range(n):
        dropped = 2 if i == 3 else 0
        sequence += 1 + dropped
        frames.append(StereoFrame(
            left=rng.integers(0, 256, shape, dtype=np.uint8),
            right=rng.integers(0, 256, shape, dtype=np.uint8),
            t_ns=5_000_000_000 + i * PERIOD_NS + (i % 3) * 1_000,
            t_device_ns=7_000_000_000 + i * PERIOD_NS, sequence=sequence, dropped_before=dropped,
        ))  # fmt: skip
    return frames


def record_frames(path: Path, frames: list) -> Path:
    """`frames` recorded by the session recorder (no tracker: every frame refused a pose)."""
    with SessionRecorder(path, np.eye(4), config=RecorderConfig(durable=False)) as recorder:
        for frame in frames:
            recorder.add_frame(frame, reason="NO_SAMPLE_BEFORE")
    return path


@pytest.fixture
def session(tmp_path: Path) -> tuple[Path, list]:
    frames = make_frames(8)
    return record_frames(tmp_path / "s1", frames), frames


def test_replay_delivers_the_recorded_frames_identically(session) -> None:
    path, frames = session
    with ReplaySource(path, realtime=False, queue_size=len(frames)) as source:
        replayed = list(source)
    assert len(replayed) == len(frames)
    for got, want in zip(replayed, frames, strict=True):
        assert np.array_equal(got.left, want.left) and np.array_equal(got.right, want.right)
        assert (got.t_ns, got.t_device_ns, got.sequence, got.dropped_before) == (
            want.t_ns, want.t_device_ns, want.sequence, want.dropped_before,
        )  # fmt: skip


@pytest.mark.parametrize("speed", [1.0, 2.0])
def test_real_time_pace_follows_the_recorded_t_ns(tmp_path: Path, speed: float) -> None:
    frames = make_frames(10)
    source = ReplaySource(record_frames(tmp_path / "s", frames), speed=speed, queue_size=16)
    arrivals = []
    start = time.monotonic_ns()  # the source's own schedule starts at or after this
    with source.open():
        for _frame in source:
            arrivals.append(time.monotonic_ns() - start)
    due = [(f.t_ns - frames[0].t_ns) / speed for f in frames]
    # each frame waits for its recorded time (a busy machine makes frames late, never early:
    # how late is bench work), so the schedule is the recording's, sped up by `speed`
    assert all(a >= d for a, d in zip(arrivals, due, strict=True))
    assert arrivals[-1] >= due[-1] > 0


def test_errors_are_the_session_readers_naming_the_file(tmp_path: Path) -> None:
    """Replay reads frames.csv with the session's one reader: its errors (a `SessionFormatError`,
    which the command edge reports in one line) name the file, line and field."""
    with pytest.raises(SessionFormatError, match=r"frames\.csv: missing"):
        ReplaySource(tmp_path).open()
    (tmp_path / "frames.csv").write_text("index,t_ns,t_device_ns,sequence,dropped_before\n"
                                         "0,10,20,1,0\n1,abc,30,2,0\n")  # fmt: skip
    with pytest.raises(SessionFormatError, match=r"frames\.csv: line 3, field t_ns: 'abc'"):
        ReplaySource(tmp_path).open()
    (tmp_path / "frames.csv").write_text("index,t_ns\n0,1\n")
    with pytest.raises(SessionFormatError, match="header must be"):
        ReplaySource(tmp_path).open()
    with pytest.raises(SessionUsageError, match=r"speed must be positive, got -1"):
        ReplaySource(tmp_path, speed=-1)


def test_a_torn_last_row_is_ignored_but_a_missing_image_is_an_error(session) -> None:
    path, frames = session
    with (path / "frames.csv").open("a") as f:
        f.write("8,5320000000,73")  # a crash while appending
    assert len(read_frames_csv(path)) == len(frames)
    (path / "right" / "000005.png").unlink()
    with ReplaySource(path, realtime=False, queue_size=16) as source:
        assert [source.read(2).sequence for _ in range(5)] == [f.sequence for f in frames[:5]]
        with pytest.raises(SessionFormatError, match=r"right/000005\.png: missing"):
            source.read(2)


def test_an_unreadable_image_is_an_error_naming_it(session) -> None:
    path, _ = session
    (path / "left" / "000000.png").write_bytes(b"not a png")
    unreadable = r"left/000000\.png: not a readable image"
    with (
        ReplaySource(path, realtime=False) as source,
        pytest.raises(SessionFormatError, match=unreadable),
    ):
        source.read(2)


def test_a_recorded_session_is_a_calibration_image_folder(session) -> None:
    """`calibrate --images SESSION` reads the pairs and their times through the session's own
    frames.csv reader (a torn last row ignored, as everywhere)."""
    path, frames = session
    with (path / "frames.csv").open("a") as f:
        f.write("8,5320000000,73")
    pairs = read_image_pairs(path)
    assert [p.t_ns for p in pairs] == [f.t_ns for f in frames]
    assert all(np.array_equal(p.left, f.left) for p, f in zip(pairs, frames, strict=True))
