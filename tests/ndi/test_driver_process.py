"""The tracker driver in its own process (`hw.ndi.driver_process.TrackerProcess`) against the
simulated Aurora on a real pseudo-terminal: every frame delivered, the driver's failures
raised in the parent, nothing left running."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from hw.ndi.driver_process import TrackerProcess, raise_priority
from hw.ndi.errors import NdiConnectionError, NdiUsageError
from hw.ndi.tracker import TrackerConfig


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_samples_arrive_in_order_with_every_frame_and_the_child_ends(make_sim):
    sim = make_sim(tools=2)
    with TrackerProcess(sim.path) as tracker:
        assert [tool.handle for tool in tracker.tools] == [0x0A, 0x0B]
        assert tracker.firmware and tracker.priority
        pid = tracker.pid
        frames: dict[int, list[int]] = {}
        deadline = time.monotonic() + 1.5
        while time.monotonic() < deadline:
            sample = tracker.get(timeout=0.2)
            if sample is not None:
                frames.setdefault(sample.handle, []).append(sample.frame)
                truth = sim.truth(sample.handle, sample.frame)
                assert sample.T_world_sensor is not None
                np.testing.assert_allclose(sample.translation_mm, truth.record.translation_mm,
                                           atol=1e-2)  # fmt: skip
    # what came after the last read: a loss is counted when the frame after it arrives
    while (sample := tracker.get(timeout=0)) is not None:
        frames.setdefault(sample.handle, []).append(sample.frame)
    gaps = 0
    for handle, numbers in frames.items():
        assert len(numbers) >= 30, handle  # 1.5 s at 40 Hz, on a busy machine too
        steps = np.diff(numbers)
        assert np.all(steps >= 1), f"handle {handle}: frames repeated or out of order"
        gaps += int(np.sum(steps - 1))
    stats = tracker.stats  # every frame the device measured is delivered or counted as lost
    assert stats.lost == gaps and stats.samples >= sum(len(v) for v in frames.values())
    assert tracker.state == "closed" and not _alive(pid)
    assert sim.model.baud == 9600  # closed in order: COMM back to 9600 before the child ended


def test_a_child_spawned_ahead_connects_to_the_port_named_later_or_ends_unconnected(make_sim):
    """`spawn()` starts the driver's interpreter before the device is there (a recording
    spawns it before the simulated Aurora powers up); `connect()` then runs the device's flow
    alone, and a child never connected ends on `close()`."""
    sim = make_sim(tools=1)
    tracker = TrackerProcess("not yet known")
    tracker.spawn()
    pid = tracker.pid
    assert tracker.state == "spawned" and _alive(pid)
    tracker.port = sim.path
    with tracker:
        assert tracker.pid == pid and [tool.handle for tool in tracker.tools] == [0x0A]
        assert tracker.get(timeout=2.0) is not None
    assert tracker.state == "closed" and not _alive(pid)
    unconnected = TrackerProcess("never named")
    unconnected.spawn()
    pid = unconnected.pid
    unconnected.close()
    assert unconnected.state == "closed" and unconnected.pid is None and not _alive(pid)


def test_a_port_that_is_not_there_fails_connect_naming_it(tmp_path):
    port = str(tmp_path / "no-such-tty")
    tracker = TrackerProcess(port, TrackerConfig(reconnect_timeout_s=1.0))
    with pytest.raises(NdiConnectionError, match="no-such-tty"):
        tracker.connect()
    assert tracker.state == "closed" and tracker.pid is None


def test_a_tracker_that_goes_away_is_raised_in_the_parent_after_the_samples(make_sim):
    sim = make_sim(tools=1)
    config = TrackerConfig(reconnect_timeout_s=1.0)
    with TrackerProcess(sim.path, config) as tracker:
        assert tracker.get(timeout=2.0) is not None
        sim.unplug()
        with pytest.raises(NdiConnectionError, match="could not get it back"):
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                tracker.get(timeout=0.2)
        with pytest.raises(NdiUsageError, match="start\\(\\) on a tracker that is tracking"):
            tracker.start()


def test_raise_priority_says_what_it_did():
    pid = os.fork()
    if pid == 0:  # a child to change, not this test process
        time.sleep(5)
        os._exit(0)
    try:
        done = raise_priority(pid)
        assert done.startswith(("real-time (SCHED_RR", "raised (nice", "normal ("))
        if done.startswith("real-time"):
            assert os.sched_getscheduler(pid) == os.SCHED_RR
    finally:
        os.kill(pid, 9)
        os.waitpid(pid, 0)
