"""Replay of a recorded frames folder, and the writer that makes one."""

from __future__ import annotations

import time

import numpy as np
import pytest

from hw.endoscope import EndoscopeReplayError, EndoscopeUsageError, StereoFrame
from hw.endoscope.replay import ReplaySource, SessionFramesWriter, read_frames_csv

PERIOD_NS = 40_000_000


def make_frames(n, seed=0, shape=(48, 64, 3)):
    rng = np.random.default_rng(seed)
    frames = []
    sequence = 100
    for i in range(n):
        dropped = 2 if i == 3 else 0
        sequence += 1 + dropped
        frames.append(
            StereoFrame(
                left=rng.integers(0, 256, shape, dtype=np.uint8),
                right=rng.integers(0, 256, shape, dtype=np.uint8),
                t_ns=5_000_000_000 + i * PERIOD_NS + (i % 3) * 1_000,
                t_device_ns=7_000_000_000 + i * PERIOD_NS,
                sequence=sequence,
                dropped_before=dropped,
            )
        )
    return frames


@pytest.fixture
def session(tmp_path):
    frames = make_frames(8)
    with SessionFramesWriter(tmp_path / "s1") as writer:
        for frame in frames:
            writer.write(frame)
    return tmp_path / "s1", frames


def test_replay_delivers_the_recorded_frames_identically(session):
    path, frames = session
    with ReplaySource(path, realtime=False, queue_size=len(frames)) as source:
        replayed = list(source)
    assert len(replayed) == len(frames)
    for got, want in zip(replayed, frames, strict=True):
        assert np.array_equal(got.left, want.left) and np.array_equal(got.right, want.right)
        assert (got.t_ns, got.t_device_ns, got.sequence, got.dropped_before) == (
            want.t_ns, want.t_device_ns, want.sequence, want.dropped_before,
        )  # fmt: skip
    assert (path / "left" / "000007.png").is_file() and (path / "right" / "000000.png").is_file()


@pytest.mark.parametrize("speed", [1.0, 2.0])
def test_real_time_pace_follows_the_recorded_t_ns(tmp_path, speed):
    frames = make_frames(10)
    with SessionFramesWriter(tmp_path / "s") as writer:
        for frame in frames:
            writer.write(frame)
    arrivals = []
    source = ReplaySource(tmp_path / "s", speed=speed, queue_size=16)
    start = time.monotonic_ns()  # the source's own schedule starts at or after this
    with source.open():
        for _frame in source:
            arrivals.append(time.monotonic_ns() - start)
    due = [(f.t_ns - frames[0].t_ns) / speed for f in frames]
    # never early (a busy machine makes frames late, never early: how late is bench work)
    assert all(a >= d for a, d in zip(arrivals, due, strict=True))
    assert (arrivals[-1] - arrivals[0]) / 1e9 >= due[-1] / 1e9 - 0.005


def test_missing_frames_csv_names_the_file(tmp_path):
    with pytest.raises(EndoscopeReplayError, match=r"frames\.csv: missing"):
        ReplaySource(tmp_path).open()


def test_bad_rows_are_errors_naming_file_line_and_field(tmp_path):
    (tmp_path / "frames.csv").write_text("index,t_ns,t_device_ns,sequence,dropped_before\n"
                                         "0,10,20,1,0\n1,abc,30,2,0\n")  # fmt: skip
    with pytest.raises(EndoscopeReplayError, match=r"frames\.csv: line 3, field t_ns: 'abc'"):
        read_frames_csv(tmp_path)
    (tmp_path / "frames.csv").write_text("index,t_ns\n0,1\n")
    with pytest.raises(EndoscopeReplayError, match="header must be"):
        read_frames_csv(tmp_path)


def test_a_torn_last_row_is_ignored_but_a_missing_image_is_an_error(session):
    path, frames = session
    with (path / "frames.csv").open("a") as f:
        f.write("8,5320000000,73")  # a crash while appending
    assert len(read_frames_csv(path)) == len(frames)
    (path / "right" / "000005.png").unlink()
    with ReplaySource(path, realtime=False, queue_size=16) as source:
        assert [source.read(2).sequence for _ in range(5)] == [f.sequence for f in frames[:5]]
        with pytest.raises(EndoscopeReplayError, match=r"right/000005\.png: missing"):
            source.read(2)


def test_an_unreadable_image_is_an_error_naming_it(session):
    path, _ = session
    (path / "left" / "000000.png").write_bytes(b"not a png")
    unreadable = r"left/000000\.png: not a readable image"
    with (
        ReplaySource(path, realtime=False) as source,
        pytest.raises(EndoscopeReplayError, match=unreadable),
    ):
        source.read(2)


def test_writer_never_overwrites_a_recording(session):
    path, _ = session
    with pytest.raises(EndoscopeUsageError, match="never overwritten"):
        SessionFramesWriter(path).open()
