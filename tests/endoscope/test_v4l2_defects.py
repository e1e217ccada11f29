"""Regression tests of the V4L2 driver's error, corrupt-frame and close paths, against the fake
kernel with its fault injection (DQBUF errnos, corrupt and empty MJPG payloads, munmap failing).

Leaks are counted in the fake kernel's descriptor table (`FakeV4L2.open_fds`), the fake's
counterpart of /proc/self/fd; the real process table is checked too, to show nothing real leaks.
"""

from __future__ import annotations

import errno
import itertools
import os
import threading
import time

import pytest

from hw.endoscope import (
    EndoscopeDeviceError,
    EndoscopeDisconnectedError,
    EndoscopeUsageError,
)
from hw.endoscope.fake_v4l2 import FakeCamera, FakeFormat, FakeV4L2
from hw.endoscope.v4l2 import CaptureFormat, RawFrame, V4L2Device, V4L2StereoSource
from tests.endoscope.test_v4l2 import eye_camera, eye_pattern, read_n, sbs_camera

SBS_YUYV = CaptureFormat("YUYV", 768, 384)
SBS_MJPG = CaptureFormat("MJPG", 768, 384)
EYE_YUYV = CaptureFormat("YUYV", 384, 384)
EYE_MJPG = CaptureFormat("MJPG", 384, 384)


def mjpg_eye(path: str, **kwargs) -> FakeCamera:
    formats = (FakeFormat("MJPG", ((384, 384),), (25,)),)
    return FakeCamera(path, formats=formats, frame_source=eye_pattern, **kwargs)


def real_fds() -> int:
    return len(os.listdir("/proc/self/fd"))


def next_frame(kernel: FakeV4L2, device: V4L2Device) -> RawFrame:
    """Wait (the fake's select produces the next frame at once) and dequeue one good frame."""
    while True:
        assert kernel.select([device.fileno()], 5.0) == [device.fileno()]
        raw = device.dequeue()
        if raw is not None:
            return raw


# -- 1. a DQBUF error is reported from the first call; EIO is not a disconnect ---------------------
@pytest.mark.parametrize(
    ("code", "disconnect"), [(errno.EIO, False), (errno.ENODEV, True), (errno.ENXIO, True)]
)
def test_a_dqbuf_error_is_raised_from_the_first_call_and_classed_by_errno(code, disconnect):
    kernel = FakeV4L2([sbs_camera(dqbuf_errors={2: code})])
    with V4L2Device("/dev/video0", SBS_YUYV, syscalls=kernel) as device:
        device.start()
        assert [next_frame(kernel, device).sequence for _ in range(2)] == [0, 1]
        assert kernel.select([device.fileno()], 5.0) == [device.fileno()]
        before = kernel.calls.count("VIDIOC_DQBUF")
        with pytest.raises(EndoscopeDeviceError) as caught:
            device.dequeue()
        # one DQBUF: the failed one, not a second one issued to build the exception
        assert kernel.calls.count("VIDIOC_DQBUF") == before + 1
        assert caught.value.errno == code
        assert isinstance(caught.value, EndoscopeDisconnectedError) is disconnect
        message = str(caught.value)
        assert "/dev/video0" in message and "VIDIOC_DQBUF" in message
        assert errno.errorcode[code] in message
        # the kernel kept the buffer it did not hand out: nothing was consumed un-requeued
        assert device.dequeue().sequence == 2
        assert device.frames == 3


def test_eio_ends_the_stream_with_a_device_error_that_is_not_a_disconnect():
    kernel = FakeV4L2([sbs_camera(dqbuf_errors={3: errno.EIO})])
    with V4L2StereoSource("/dev/video0", fmt=SBS_YUYV, syscalls=kernel, queue_size=16) as source:
        assert [f.sequence for f in read_n(source, 3)] == [0, 1, 2]
        with pytest.raises(EndoscopeDeviceError) as caught:
            source.read(5)
    assert not isinstance(caught.value, ConnectionError)
    assert caught.value.errno == errno.EIO


# -- 2. a corrupt or empty MJPG buffer is counted and skipped -------------------------------------
def test_corrupt_and_empty_mjpg_frames_are_counted_and_skipped():
    camera = sbs_camera(
        corrupt_frames=frozenset({2, 3}), empty_frames=frozenset({6}), frame_count=12
    )
    kernel = FakeV4L2([camera])
    with V4L2StereoSource("/dev/video0", fmt=SBS_MJPG, syscalls=kernel, queue_size=32) as source:
        frames = read_n(source, 9)
        stats, eye = source.stats, source.eye_stats[0]
    assert [f.sequence for f in frames] == [0, 1, 4, 5, 7, 8, 9, 10, 11]
    assert [f.dropped_before for f in frames] == [0, 0, 2, 0, 1, 0, 0, 0, 0]
    for previous, frame in itertools.pairwise(frames):
        assert frame.sequence - previous.sequence - 1 == frame.dropped_before
    assert eye.corrupt_frames == 3
    assert eye.sequence_gaps == 0 and eye.error_buffers == 0
    assert stats.dropped_by_device == 3


def test_a_corrupt_eye_drops_the_pair_and_counts_its_partner_as_unpaired():
    left = mjpg_eye("/dev/video0", frame_count=9)
    right = mjpg_eye("/dev/video2", corrupt_frames=frozenset({4}), frame_count=9, seed=1)
    kernel = FakeV4L2([left, right])
    with V4L2StereoSource(
        "/dev/video0", "/dev/video2", fmt=EYE_MJPG, syscalls=kernel, queue_size=32
    ) as source:
        frames = read_n(source, 8)
        eyes = source.eye_stats
    assert [f.sequence for f in frames] == [0, 1, 2, 3, 5, 6, 7, 8]
    assert [f.dropped_before for f in frames] == [0, 0, 0, 0, 1, 0, 0, 0]
    assert eyes[1].corrupt_frames == 1 and eyes[0].corrupt_frames == 0
    assert eyes[0].unpaired == 1 and eyes[1].unpaired == 0


# -- 3. close paths, re-open, error buffers --------------------------------------------------------
def test_open_on_an_open_device_is_refused_and_leaks_nothing():
    kernel = FakeV4L2([sbs_camera()])
    device = V4L2Device("/dev/video0", SBS_YUYV, syscalls=kernel).open()
    device.start()
    assert [next_frame(kernel, device).sequence for _ in range(3)] == [0, 1, 2]
    fds = kernel.open_fds()
    assert fds == [device.fileno()]
    refused = r"/dev/video0: open\(\) on a device that is already open"
    with pytest.raises(EndoscopeUsageError, match=refused):
        device.open()
    with pytest.raises(EndoscopeUsageError, match=refused):
        device.open_for_query()
    assert kernel.open_fds() == fds
    assert next_frame(kernel, device).sequence == 3  # still streaming, untouched
    device.close()
    assert kernel.open_fds() == []
    assert not kernel.device("/dev/video0").buffers
    with device:  # closed, it opens again and counts from the new stream's start
        device.start()
        assert [next_frame(kernel, device).dropped_before for _ in range(2)] == [0, 0]
    assert kernel.open_fds() == []


def test_munmap_failing_still_closes_both_devices_and_the_wake_pipe():
    kernel = FakeV4L2([eye_camera("/dev/video0"), eye_camera("/dev/video2", seed=1)])
    fds = real_fds()
    source = V4L2StereoSource("/dev/video0", "/dev/video2", fmt=EYE_YUYV, syscalls=kernel)
    source.open()
    source.read(5)
    assert len(kernel.open_fds()) == 4  # two devices, the two ends of the wake pipe
    kernel.munmap_errno = errno.EINVAL
    with pytest.raises(EndoscopeDeviceError, match=r"/dev/video0: munmap of buffer 0 failed"):
        source.close()
    assert kernel.open_fds() == []
    assert not kernel.device("/dev/video0").buffers and not kernel.device("/dev/video2").buffers
    source.close()  # idempotent
    assert real_fds() == fds


def test_error_buffers_are_counted_once_and_apart_from_sequence_gaps():
    lost = frozenset({3, 4, 9, 15, 16, 17})
    errors = frozenset({10, 11})  # 10 right after a lost frame, 11 right after an error buffer
    kernel = FakeV4L2([sbs_camera(lost_frames=lost, error_frames=errors, frame_count=20)])
    with V4L2StereoSource("/dev/video0", fmt=SBS_YUYV, syscalls=kernel, queue_size=64) as source:
        frames = read_n(source, 20 - len(lost) - len(errors))
        stats, eye = source.stats, source.eye_stats[0]
        device = source.devices[0]
    assert [f.sequence for f in frames] == [n for n in range(20) if n not in lost | errors]
    assert eye.sequence_gaps == len(lost) and device.dropped == len(lost)
    assert eye.error_buffers == len(errors)
    assert eye.sequence_gaps + eye.error_buffers == stats.dropped_by_device == 8


def test_raw_frames_count_error_buffers_in_their_dropped_before():
    kernel = FakeV4L2([sbs_camera(lost_frames=frozenset({3}), error_frames=frozenset({4, 6}))])
    with V4L2Device("/dev/video0", SBS_YUYV, syscalls=kernel) as device:
        device.start()
        raws = [next_frame(kernel, device) for _ in range(6)]
    assert [r.sequence for r in raws] == [0, 1, 2, 5, 7, 8]
    assert [r.dropped_before for r in raws] == [0, 0, 0, 2, 1, 0]
    assert (device.frames, device.dropped, device.error_buffers) == (6, 1, 2)


# -- 4. frames that arrive together, and frames discarded unpaired -------------------------------
class CountingKernel(FakeV4L2):
    """The fake kernel, counting the application's waits (`select` calls)."""

    waits = 0

    def select(self, fds, timeout_s):
        self.waits += 1
        return super().select(fds, timeout_s)


def test_frames_drained_at_one_wake_up_go_out_before_the_next_wait():
    kernel = CountingKernel([sbs_camera()], realtime=True)
    source = V4L2StereoSource("/dev/video0", fmt=SBS_YUYV, syscalls=kernel, buffers=4)
    source._open()  # the capture hook alone, as the source's thread runs it, late
    try:
        time.sleep(0.3)  # 7 frame periods: the driver's 4 buffers are full when it looks
        frames = [source._capture(threading.Event()) for _ in range(4)]
    finally:
        source._close()
    assert kernel.waits == 1  # one wake-up, four frames out at once (not one per wake-up)
    assert [f.sequence for f in frames] == [0, 1, 2, 3]


def test_a_long_gap_of_one_eye_is_in_the_next_pairs_gap():
    # the right eye sends nothing for 12 frames (480 ms): the left eye's frames pile up past
    # the pending limit (8) and are discarded, then the rest once the right eye is back
    lost = frozenset(range(3, 15))
    kernel = FakeV4L2([eye_camera("/dev/video0"), eye_camera("/dev/video2", lost_frames=lost)],
                      realtime=True)  # fmt: skip
    with V4L2StereoSource("/dev/video0", "/dev/video2", fmt=EYE_YUYV, syscalls=kernel,
                          queue_size=32) as source:  # fmt: skip
        frames = read_n(source, 5)
        left = source.eye_stats[0]
    assert len(lost) > V4L2StereoSource._PENDING_MAX
    k = next(k for k, f in enumerate(frames) if f.sequence >= 15)  # the first pair after it
    assert k > 0
    before, after = frames[k - 1], frames[k]
    assert before.sequence <= 2  # (frames 0-2 pair, unless a loaded machine lost some)
    # every left frame in between counted
    assert after.dropped_before == after.sequence - before.sequence - 1 >= len(lost)
    assert left.unpaired + left.sequence_gaps >= len(lost)  # discarded here or by the driver


def test_frames_discarded_past_the_pending_limit_are_in_the_next_frames_gap():
    kernel = FakeV4L2([sbs_camera()], realtime=True)
    source = V4L2StereoSource("/dev/video0", fmt=SBS_YUYV, syscalls=kernel, buffers=12)
    source._open()
    try:
        time.sleep(0.6)  # 15 frame periods: 12 frames wait in the driver's buffers
        first = source._capture(threading.Event())
    finally:
        source._close()
    drained = V4L2StereoSource._PENDING_MAX + source.eye_stats[0].unpaired
    assert source.eye_stats[0].unpaired >= 4  # 12 drained at once, 8 kept
    assert first.sequence == drained - V4L2StereoSource._PENDING_MAX
    assert first.dropped_before == first.sequence  # the discarded ones, counted


def test_a_stream_faster_than_the_drain_loop_cannot_keep_the_source_from_pairing():
    # the fake charges the sensor's work to the DQBUF a frame falls due in: at 50 ms a frame
    # against a 40 ms period, a frame is always due again by the next DQBUF, and a drain that
    # ran until EAGAIN never ended (a loaded test machine's live run got no frame in 2 s)
    def slow_pattern(n: int, width: int, height: int):
        time.sleep(0.05)
        return eye_pattern(n, width, height)

    camera = FakeCamera("/dev/video0", formats=(FakeFormat("YUYV", ((768, 384),), (25,)),),
                        frame_source=slow_pattern)  # fmt: skip
    kernel = FakeV4L2([camera], realtime=True)
    with V4L2StereoSource("/dev/video0", fmt=SBS_YUYV, syscalls=kernel, queue_size=8) as source:
        frames = read_n(source, 3, timeout=2.0)
    assert [f.sequence for f in frames] == sorted({f.sequence for f in frames})
    assert all(f.dropped_before == f.sequence - p.sequence - 1
               for p, f in itertools.pairwise(frames))  # fmt: skip
