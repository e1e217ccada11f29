"""The StereoSource base: drop-oldest queue accounting, error surfacing, lifecycle."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from hw.endoscope import (
    EndoscopeEndOfStream,
    EndoscopeError,
    EndoscopeTimeoutError,
    EndoscopeUsageError,
    StereoFrame,
    StereoSource,
)


class ScriptedSource(StereoSource):
    """A real StereoSource whose device is a list of sequence numbers (gaps = device drops),
    optionally failing after them or blocking (until stopped) at the end."""

    def __init__(self, sequences, *, fail=None, block_at_end=False, queue_size=4):
        super().__init__(queue_size=queue_size, name="scripted")
        self.sequences = list(sequences)
        self.fail = fail
        self.block_at_end = block_at_end
        self.closed_calls = 0
        self._last = None
        self._i = 0

    def _capture(self, stop):
        if self._i == len(self.sequences):
            if self.fail is not None:
                raise self.fail
            if self.block_at_end:
                stop.wait()
            return None
        seq = self.sequences[self._i]
        self._i += 1
        gap = seq if self._last is None else seq - self._last - 1
        self._last = seq
        image = np.full((4, 4, 3), seq % 256, np.uint8)
        return StereoFrame(image, image, t_ns=seq * 40, t_device_ns=seq * 40, sequence=seq,
                           dropped_before=gap)  # fmt: skip

    def _close(self):
        self.closed_calls += 1


def drain(source):
    source.wait_finished(5)
    return list(source)


def test_slow_consumer_loses_the_oldest_frames_and_they_are_counted():
    with ScriptedSource(range(20), queue_size=4) as source:
        frames = drain(source)
        stats = source.stats
    assert [f.sequence for f in frames] == [16, 17, 18, 19]
    assert [f.dropped_before for f in frames] == [16, 0, 0, 0]
    assert (stats.delivered, stats.dropped_by_consumer, stats.dropped_by_device) == (4, 16, 0)


class GatedSource(ScriptedSource):
    """A ScriptedSource whose device delivers its next frame only when the test opens the gate
    (and, as the contract asks, gives up at once when told to stop)."""

    def __init__(self, sequences, **kwargs):
        super().__init__(sequences, **kwargs)
        self.gate = threading.Semaphore(0)

    def _capture(self, stop):
        while not self.gate.acquire(timeout=0.01):
            if stop.is_set():
                return None
        return super()._capture(stop)


def test_stop_capture_keeps_the_queued_frames_and_counts_nothing_after():
    """What a live run does when it stops reading: the device still runs (it would go on
    losing frames), but the source captures and counts no more; what it queued is read out,
    then the stream ends."""
    with GatedSource([0, 1, 2, 9, 10], queue_size=8) as source:
        for _ in range(3):
            source.gate.release()
        while source.stats.queued < 3:
            time.sleep(0.01)
        source.stop_capture()
        for _ in range(2):  # frame 9 comes after a gap of 6: counted, were the source capturing
            source.gate.release()
        assert source.wait_finished(5)
        frames = list(source)
        stats = source.stats
        assert source.is_open  # stopped, not closed: close() releases the device
    assert [f.sequence for f in frames] == [0, 1, 2]
    assert (stats.delivered, stats.dropped_by_device, stats.queued) == (3, 0, 0)


def test_device_gaps_and_queue_drops_add_up_in_dropped_before():
    sequences = [0, 1, 2, 5, 6, 9, 10, 11, 15, 16, 17, 18, 30, 31]
    with ScriptedSource(sequences, queue_size=3) as source:
        frames = drain(source)
        stats = source.stats
    assert [f.sequence for f in frames] == [18, 30, 31]
    # the first delivered frame owes everything before it: 18 frames, of which 11 were queued
    # and dropped and 7 never came from the device (3, 4, 7, 8, 12, 13, 14)
    assert [f.dropped_before for f in frames] == [18, 11, 0]
    assert stats.dropped_by_consumer == len(sequences) - 3
    assert stats.dropped_by_device == 7 + 11
    assert sum(f.dropped_before for f in frames) == (
        stats.dropped_by_device + stats.dropped_by_consumer
    )


def test_a_consumer_that_keeps_up_loses_nothing_and_sees_the_device_gaps():
    sequences = [0, 1, 4, 5, 6, 10]
    with ScriptedSource(sequences, queue_size=len(sequences)) as source:
        frames = drain(source)
    assert [f.sequence for f in frames] == sequences
    assert [f.dropped_before for f in frames] == [0, 0, 2, 0, 0, 3]
    previous = None
    for f in frames:
        if previous is not None:
            assert f.sequence - previous.sequence - 1 == f.dropped_before
        previous = f


def test_capture_error_reaches_the_consumer_after_the_frames_before_it():
    failure = EndoscopeError("device on fire")
    with ScriptedSource([0, 1, 2], fail=failure, queue_size=8) as source:
        source.wait_finished(5)
        assert [source.read(1).sequence for _ in range(3)] == [0, 1, 2]
        with pytest.raises(EndoscopeError) as caught:
            source.read(1)
    assert caught.value is failure


def test_end_of_stream_is_an_eoferror_and_ends_iteration():
    with ScriptedSource([0, 1]) as source:
        assert [f.sequence for f in source] == [0, 1]
        with pytest.raises(EOFError):
            source.read(1)
        assert isinstance(EndoscopeEndOfStream("x"), EndoscopeError)


def test_read_times_out_and_close_stops_a_blocked_capture_promptly():
    source = ScriptedSource([], block_at_end=True).open()
    with pytest.raises(TimeoutError):
        source.read(0.05)
    with pytest.raises(EndoscopeTimeoutError):
        source.read(0.01)
    started = time.monotonic()
    source.close()
    assert time.monotonic() - started < 1.0
    assert source.wait_finished(0)
    assert not any(t.name == "scripted-capture" for t in threading.enumerate())


def test_lifecycle_errors_and_idempotent_close():
    source = ScriptedSource([0])
    source.close()  # never opened: fine, nothing to release
    with pytest.raises(EndoscopeUsageError):
        source.open()  # closed is final
    fresh = ScriptedSource([0])
    with pytest.raises(EndoscopeUsageError, match="created"):
        fresh.read(0.01)
    fresh.open()
    with pytest.raises(EndoscopeUsageError, match="open"):
        fresh.open()
    fresh.close()
    fresh.close()
    assert fresh.closed_calls == 1
    with pytest.raises(EndoscopeUsageError):
        fresh.read(0.01)
    with pytest.raises(ValueError, match="queue_size"):
        ScriptedSource([0], queue_size=0)


def test_failed_open_releases_what_was_acquired():
    class FailingOpen(ScriptedSource):
        def _open(self):
            raise EndoscopeError("no such rig")

    source = FailingOpen([0])
    with pytest.raises(EndoscopeError, match="no such rig"):
        source.open()
    assert source.closed_calls == 1
    assert not source.is_open
