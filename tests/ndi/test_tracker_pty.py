"""The driver against the simulated Aurora over a real pseudo-terminal (pyserial, termios)."""

from __future__ import annotations

import dataclasses
import os
import threading
import time

import numpy as np
import pytest

from hw.ndi.errors import NdiConnectionError, NdiDeviceError, NdiUsageError
from hw.ndi.replies import HandleStatus
from hw.ndi.sim import FaultRates
from hw.ndi.sim_model import Mode, SimTool
from hw.ndi.tracker import Tracker
from hw.sim.motion import StaticPose, SweepMotion
from tests.ndi.support import FAST, collect, frame_gaps, stop_and_drain


def _check_against_sim(sim, samples, boot: int = -1) -> None:
    """Every delivered measurement is exactly what the simulator sent for that frame, and
    within the simulated noise of the ground truth."""
    errors = []
    for sample in samples:
        truth = sim.truth(sample.handle, sample.frame, boot)
        assert (boot % (sim.boot + 1), sample.handle, sample.frame) in sim.sent
        assert sample.status is truth.record.status
        if sample.valid:
            w, x, y, z = truth.record.rotation_wxyz
            assert sample.rotation_xyzw == (x, y, z, w)
            assert sample.translation_mm == truth.record.translation_mm
            errors.append(
                np.linalg.norm(sample.T_world_sensor[:3, 3] - truth.T_world_sensor[:3, 3])
            )
    rms = float(np.sqrt(np.mean(np.square(errors))))
    assert 0.3 < rms < 0.7, f"position error {rms:.3f} mm RMS, simulated noise 0.5 mm"


@pytest.mark.parametrize("tools", [1, 4])
def test_connect_configure_and_track_100_frames(make_sim, tools: int) -> None:
    sim = make_sim(tools=tools)
    with Tracker(sim.path, FAST) as tracker:
        assert [t.handle for t in tracker.tools] == [0x0A + i for i in range(tools)]
        assert tracker.tools[0].info.serial == "3AC00010"
        assert tracker.api_revision == "D.001.008"
        assert sim.model.baud == 115200 and sim.model.mode is Mode.TRACKING
        samples = stop_and_drain(tracker, collect(tracker, 100))
    # Zero loss at 40 Hz is a bench figure (bench/ndi.py); how many frames a late thread
    # misses is a figure of the machine's load, but every miss must be counted.
    assert tracker.stats.lost == frame_gaps(samples)
    assert tracker.stats.crc_errors == tracker.stats.garbage == 0
    _check_against_sim(sim, samples)
    # Host receipt times follow the device's 40 Hz frame clock.
    first = [s for s in samples if s.handle == 0x0A]
    rate = (first[-1].frame - first[0].frame) / ((first[-1].t_ns - first[0].t_ns) / 1e9)
    assert 38 < rate < 42


def test_close_restores_9600_and_setup_mode(make_sim) -> None:
    sim = make_sim()
    tracker = Tracker(sim.path, FAST)
    tracker.connect()
    tracker.start()
    collect(tracker, 5)
    tracker.close()
    tracker.close()  # idempotent
    assert sim.model.baud == 9600 and sim.model.mode is Mode.SETUP
    with Tracker(sim.path, FAST) as again:  # the next session needs no break
        collect(again, 5)
    assert again.stats.resets == 0


def test_tx_mode(make_sim) -> None:
    sim = make_sim(tools=2)
    with Tracker(sim.path, dataclasses.replace(FAST, mode="tx")) as tracker:
        samples = stop_and_drain(tracker, collect(tracker, 40))
    for sample in samples:
        truth = sim.truth(sample.handle, sample.frame).record
        assert np.allclose(sample.translation_mm, truth.translation_mm, atol=0.005 + 1e-6)
        w, x, y, z = truth.rotation_wxyz
        assert np.allclose(sample.rotation_xyzw, (x, y, z, w), atol=5e-5 + 1e-7)
    assert tracker.stats.lost == frame_gaps(samples)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["crc", "drop", "split", "concat", "error", "stall"])
def test_each_fault_is_recovered_and_losses_counted_exactly(make_sim, kind: str) -> None:
    sim = make_sim(tools=4, faults=FaultRates(stall_s=0.5))
    with Tracker(sim.path, FAST) as tracker:
        samples = collect(tracker, 20)
        for _ in range(3):
            sim.inject(kind)
            samples += collect(tracker, 15)
        samples = stop_and_drain(tracker, samples)
    stats = tracker.stats
    assert sim.stats[f"fault_{kind}"] == 3
    assert stats.lost == frame_gaps(samples)
    _check_against_sim(sim, samples)
    if kind == "crc":
        assert stats.crc_errors == 3
    elif kind == "drop":
        assert stats.crc_errors + stats.timeouts >= 3
    elif kind == "split":  # pieces with gaps are one reply, never an error
        assert stats.crc_errors == 0 and stats.garbage <= stats.timeouts
    elif kind == "concat":
        assert stats.stray_replies >= 3 and stats.crc_errors == stats.garbage == 0
    elif kind == "error":
        assert stats.device_errors["ERROR05"] == 3
    elif kind == "stall":  # 3 × 0.5 s without answers: ~20 frames lost each time
        assert stats.timeouts >= 3 and stats.lost >= 3 * 4 * 15


@pytest.mark.slow
def test_random_faults_over_a_longer_run(make_sim) -> None:
    sim = make_sim(tools=4, faults=FaultRates(crc=0.03, drop=0.01, split=0.1, concat=0.03,
                                              error=0.01))  # fmt: skip
    with Tracker(sim.path, FAST) as tracker:
        samples = stop_and_drain(tracker, collect(tracker, 200))
    assert tracker.stats.lost == frame_gaps(samples)
    assert tracker.stats.crc_errors > 0
    _check_against_sim(sim, samples)


def test_device_stall_longer_than_the_failure_budget_recovers(make_sim) -> None:
    sim = make_sim(tools=2)
    with Tracker(sim.path, FAST) as tracker:
        samples = collect(tracker, 10)
        sim.stall(2.0)  # longer than 5 poll time-outs of 0.2 s and their drains
        samples = stop_and_drain(tracker, samples + collect(tracker, 60))
    assert tracker.stats.timeouts >= 5 and tracker.stats.resumes >= 1
    assert tracker.stats.lost == frame_gaps(samples) >= 60


def test_unplug_and_replug_resumes_with_exact_loss(make_sim) -> None:
    sim = make_sim(tools=2)
    with Tracker(sim.path, FAST) as tracker:
        samples = collect(tracker, 20)
        sim.unplug()
        time.sleep(0.5)
        assert not os.path.exists(sim.path)
        sim.replug()
        samples = stop_and_drain(tracker, samples + collect(tracker, 60))
    assert tracker.stats.resumes >= 1 and tracker.stats.reinitialised == 0
    assert tracker.stats.lost == frame_gaps(samples) >= 15  # ~0.5 s at 40 Hz
    _check_against_sim(sim, samples)


def test_device_reset_reinitialises_and_tracks_again(make_sim) -> None:
    sim = make_sim(tools=2)
    with Tracker(sim.path, FAST) as tracker:
        samples = collect(tracker, 20)
        reset_from_ns = time.monotonic_ns()
        sim.reset()
        reset_to_ns = time.monotonic_ns()
        deadline = time.monotonic() + 10
        while sum(s.t_ns > reset_to_ns for s in samples) < 40:
            assert time.monotonic() < deadline, "no samples after the reset"
            if (sample := tracker.get(timeout=0.5)) is not None:
                samples.append(sample)
        stop_and_drain(tracker, samples)
    assert tracker.stats.reinitialised == 1 and tracker.stats.resumes == 0
    assert tracker.stats.lost_in_resets > 0
    assert sim.boot == 1 and sim.model.baud == 9600  # closed cleanly after the reset
    _check_against_sim(sim, [s for s in samples if s.t_ns < reset_from_ns], boot=0)
    _check_against_sim(sim, [s for s in samples if s.t_ns > reset_to_ns], boot=1)


def test_unclean_previous_session_needs_a_serial_break(make_sim) -> None:
    sim = make_sim()
    crashed = Tracker(sim.path, FAST)
    crashed.connect()
    crashed._close_port()  # the process died: device left at 115200 in setup mode
    assert sim.model.baud == 115200
    started = time.monotonic()
    with Tracker(sim.url, FAST) as tracker:  # ndisim:// carries the break to the simulator
        collect(tracker, 10)
    assert tracker.stats.resets == 1 and sim.stats["breaks"] == 1
    assert time.monotonic() - started < 5
    # Without a way to deliver the break, the driver says so within its time-outs.
    stuck = make_sim()
    stale = Tracker(stuck.path, FAST)
    stale.connect()
    stale._close_port()  # leaves it at 115200 too
    with pytest.raises(NdiConnectionError, match="no RESET came within"):
        Tracker(stuck.path, FAST).connect()


def test_bad_port_path_is_a_clear_error() -> None:
    started = time.monotonic()
    with pytest.raises(NdiConnectionError, match="/dev/no-such-tracker"):
        Tracker("/dev/no-such-tracker", FAST).connect()
    assert time.monotonic() - started < 1


def test_silent_port_times_out_with_a_clear_error() -> None:
    master, slave = os.openpty()
    try:
        started = time.monotonic()
        with pytest.raises(NdiConnectionError, match="no answer"):
            Tracker(os.ttyname(slave), FAST).connect()
        assert time.monotonic() - started < 4  # 2 INITs, a break, the RESET wait
    finally:
        os.close(master)
        os.close(slave)


def test_a_loopback_is_not_a_tracker() -> None:
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    stop = threading.Event()

    def echo() -> None:
        while not stop.is_set():
            try:
                import select

                if select.select([master], [], [], 0.05)[0]:
                    os.write(master, os.read(master, 4096))
            except OSError:
                return

    thread = threading.Thread(target=echo)
    thread.start()
    try:
        with pytest.raises(NdiConnectionError, match="echoed"):
            Tracker(os.ttyname(slave), FAST).connect()
    finally:
        stop.set()
        thread.join()
        os.close(master)
        os.close(slave)


def test_a_polaris_is_not_an_aurora(make_sim) -> None:
    sim = make_sim(apirev="G.001.004")
    with pytest.raises(NdiConnectionError, match=r"G\.001\.004"):
        Tracker(sim.path, FAST).connect()


def test_tool_without_srom_needs_a_rom_file(make_sim, tmp_path) -> None:
    tools = (SimTool(SweepMotion(), serial="3AC00001"), SimTool(SweepMotion(), has_srom=False))
    sim = make_sim(tools=tools)
    with pytest.raises(NdiDeviceError, match=r"0B.*rom") as error:
        Tracker(sim.path, FAST).connect()
    assert error.value.code == 0x13
    rom = tmp_path / "tool.rom"
    rom.write_bytes(bytes(range(256)) * 3)
    config = dataclasses.replace(FAST, rom_files=(rom,))
    with Tracker(sim.path, config) as tracker:
        assert [t.handle for t in tracker.tools] == [0x0A, 0x0B]
        collect(tracker, 5)
    with pytest.raises(NdiUsageError, match=r"missing\.rom"):
        Tracker(
            sim.path, dataclasses.replace(FAST, rom_files=(tmp_path / "missing.rom",))
        ).connect()


def test_split_port_second_channel_found(make_sim) -> None:
    tools = (SimTool(SweepMotion()), SimTool(SweepMotion(), behind=0))
    sim = make_sim(tools=tools)
    with Tracker(sim.path, FAST) as tracker:
        assert [t.handle for t in tracker.tools] == [0x0A, 0x0B]
        collect(tracker, 5)


def test_missing_and_out_of_volume_tools(make_sim) -> None:
    outside = np.eye(4)
    outside[:3, 3] = (0.0, 0.0, -700.0)  # below the field generator's volume
    tools = (SimTool(SweepMotion(), missing_probability=0.3), SimTool(StaticPose(outside)))
    sim = make_sim(tools=tools)
    with Tracker(sim.path, FAST) as tracker:
        samples = stop_and_drain(tracker, collect(tracker, 60))
    first = [s for s in samples if s.handle == 0x0A]
    assert [s.status for s in first] == [sim.truth(0x0A, s.frame).record.status for s in first]
    missing = [s for s in first if s.status is HandleStatus.MISSING]
    assert 0.05 < len(missing) / len(first) < 0.6  # 30 % of 60 frames: 18 ± 3.5
    assert all(s.T_world_sensor is None for s in missing)
    far = [s for s in samples if s.handle == 0x0B]
    assert all(s.valid and s.out_of_volume for s in far)  # BX:0801 reports them, flagged
    with Tracker(sim.path, dataclasses.replace(FAST, out_of_volume=False)) as tracker:
        far = [s for s in collect(tracker, 10) if s.handle == 0x0B]
    assert all(s.status is HandleStatus.MISSING and s.out_of_volume for s in far)


def test_frame_counter_wraps_without_loss(make_sim) -> None:
    sim = make_sim(frame_start=0xFFFFFFFF - 15)
    with Tracker(sim.path, FAST) as tracker:
        samples = stop_and_drain(tracker, collect(tracker, 40))
    frames = [s.frame for s in samples]
    assert max(frames) > 0xFFFFFF00 and min(frames) < 20
    assert tracker.stats.lost == frame_gaps(samples)


def test_slow_consumer_loses_the_oldest_samples_counted(make_sim) -> None:
    """The counts are read once the reader has stopped: read while it runs, `samples` and
    `queue_dropped` move between two reads (a sample is counted before it is queued or pushes
    the oldest out), and the first `get` leaves room for one more without a drop."""
    sim = make_sim()
    emitted: list = []  # every sample the reader delivered, in order (appended by its thread)
    config = dataclasses.replace(FAST, queue_size=10)
    with Tracker(sim.path, config, on_sample=emitted.append) as tracker:
        time.sleep(1.0)
        newest_first = tracker.get(timeout=1)
        rest = stop_and_drain(tracker, [])
    stats = tracker.stats
    assert newest_first is not None and len(rest) <= 10
    # every sample delivered was taken by the consumer or dropped, and counted
    assert stats.samples == len(emitted) == stats.queue_dropped + 1 + len(rest)
    # the oldest were dropped: everything before the first sample taken, 1 s of 40 Hz less the
    # 10 the queue holds
    assert [s is newest_first for s in emitted].index(True) >= 25
    newest = emitted[len(emitted) - len(rest) :]
    assert all(a is b for a, b in zip(rest, newest, strict=True))  # the last ones delivered


def test_lifecycle_misuse_is_a_usage_error(make_sim) -> None:
    sim = make_sim()
    tracker = Tracker(sim.path, FAST)
    with pytest.raises(NdiUsageError, match="cannot start a tracker that is closed"):
        tracker.start()
    tracker.close()  # safe before connect
