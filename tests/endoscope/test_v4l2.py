"""V4L2 capture against the fake kernel, at the Syscalls choke point."""

from __future__ import annotations

import ctypes
import errno
import threading
import time

import numpy as np
import pytest

from hw.endoscope import (
    EndoscopeDeviceError,
    EndoscopeDisconnectedError,
    EndoscopeFormatError,
    EndoscopeFrameError,
)
from hw.endoscope import v4l2_abi as abi
from hw.endoscope.fake_v4l2 import FakeCamera, FakeFormat, FakeV4L2
from hw.endoscope.v4l2 import CaptureFormat, V4L2Device, V4L2StereoSource, list_devices

PERIOD_NS = 40_000_000  # 25 fps
T0_NS = 1_000_000_000_000


def grey_level(n: int) -> int:
    return 20 + 4 * (n % 50)


def stereo_pattern(n: int, width: int, height: int) -> np.ndarray:
    """Flat grey eyes (exact through YUYV and nearly so through JPEG): left level encodes n,
    right is its complement; for top-bottom frames the split is horizontal."""
    image = np.empty((height, width, 3), np.uint8)
    if width > height:
        image[:, : width // 2] = grey_level(n)
        image[:, width // 2 :] = 255 - grey_level(n)
    else:
        image[: height // 2] = grey_level(n)
        image[height // 2 :] = 255 - grey_level(n)
    return image


def eye_pattern(n: int, width: int, height: int) -> np.ndarray:
    return np.full((height, width, 3), grey_level(n), np.uint8)


def sbs_camera(**kwargs) -> FakeCamera:
    formats = (
        FakeFormat("MJPG", ((768, 384), (1280, 720)), (25, 30)),
        FakeFormat("YUYV", ((768, 384), (640, 480)), (25,)),
    )
    return FakeCamera("/dev/video0", formats=formats, frame_source=stereo_pattern, **kwargs)


def eye_camera(path: str, **kwargs) -> FakeCamera:
    formats = (FakeFormat("YUYV", ((384, 384),), (25,)),)
    return FakeCamera(path, formats=formats, frame_source=eye_pattern, **kwargs)


def read_n(source, n, timeout=5.0):
    return [source.read(timeout) for _ in range(n)]


# -- negotiation -------------------------------------------------------------------------------
def test_exact_format_is_negotiated_and_kept():
    kernel = FakeV4L2([sbs_camera()])
    with V4L2Device("/dev/video0", CaptureFormat("YUYV", 768, 384, 25), syscalls=kernel) as dev:
        assert dev.format.pixel_format == "YUYV"
        assert (dev.format.width, dev.format.height) == (768, 384)
        assert dev.format.bytesperline == 768 * 2
        assert dev.format.sizeimage == 768 * 384 * 2
        assert dev.format.fps == 25.0
    assert "VIDIOC_S_FMT" in kernel.calls and "VIDIOC_REQBUFS" in kernel.calls


def test_a_size_the_device_lacks_is_an_error_naming_both_sizes():
    kernel = FakeV4L2([sbs_camera()])
    device = V4L2Device("/dev/video0", CaptureFormat("MJPG", 800, 400), syscalls=kernel)
    with pytest.raises(EndoscopeFormatError) as caught:
        device.open()
    message = str(caught.value)
    assert "/dev/video0" in message and "800x400" in message and "768x384" in message
    assert not kernel.device("/dev/video0").buffers  # nothing left allocated


def test_non_strict_accepts_the_negotiated_size_and_rate():
    kernel = FakeV4L2([sbs_camera()])
    fmt = CaptureFormat("MJPG", 1300, 700, 29)
    with V4L2Device("/dev/video0", fmt, syscalls=kernel, strict_format=False) as dev:
        assert (dev.format.width, dev.format.height, dev.format.fps) == (1280, 720, 30.0)


def test_a_rate_the_device_lacks_is_an_error_when_strict():
    kernel = FakeV4L2([sbs_camera()])
    with pytest.raises(EndoscopeFormatError, match=r"asked for 60 fps.*set 25 fps"):
        V4L2Device("/dev/video0", CaptureFormat("YUYV", 768, 384, 60), syscalls=kernel).open()


def test_a_pixel_format_not_offered_is_an_error_listing_the_offered_ones():
    camera = FakeCamera("/dev/video3", formats=(FakeFormat("GREY", ((384, 384),)),))
    kernel = FakeV4L2([camera])
    with pytest.raises(EndoscopeFormatError, match=r"/dev/video3.*MJPG.*\['GREY'\]"):
        V4L2Device("/dev/video3", CaptureFormat("MJPG"), syscalls=kernel).open()


def test_a_device_that_cannot_capture_is_refused():
    kernel = FakeV4L2([FakeCamera("/dev/video1", capture_capable=False)])
    with pytest.raises(EndoscopeDeviceError, match="/dev/video1: not a video capture device"):
        V4L2Device("/dev/video1", syscalls=kernel).open()


def test_a_missing_device_is_a_clear_error():
    with pytest.raises(EndoscopeDeviceError, match="/dev/video9: cannot open") as caught:
        V4L2Device("/dev/video9", syscalls=FakeV4L2()).open()
    assert caught.value.errno == errno.ENOENT


def test_the_fake_rejects_a_struct_of_the_wrong_size_like_the_kernel():
    kernel = FakeV4L2([sbs_camera()])
    fd = kernel.open("/dev/video0")

    class ShortBuffer(ctypes.Structure):  # a v4l2_buffer without its tail
        _fields_ = [("head", ctypes.c_uint8 * 80)]

    request = abi.ioc(abi.IOC_READ | abi.IOC_WRITE, 17, ctypes.sizeof(ShortBuffer))
    with pytest.raises(OSError) as caught:
        kernel.ioctl(fd, request, ShortBuffer())
    assert caught.value.errno == errno.ENOTTY


def test_format_cannot_change_while_buffers_are_allocated():
    kernel = FakeV4L2([sbs_camera()])
    with V4L2Device("/dev/video0", CaptureFormat("MJPG", 768, 384), syscalls=kernel) as dev:
        fmt = abi.v4l2_format(type=abi.BUF_TYPE_VIDEO_CAPTURE)
        with pytest.raises(OSError) as caught:
            kernel.ioctl(dev.fileno(), abi.VIDIOC_S_FMT, fmt)
        assert caught.value.errno == errno.EBUSY


# -- one side-by-side / top-bottom device ---------------------------------------------------------
@pytest.mark.parametrize("pixel_format", ["YUYV", "MJPG"])
def test_side_by_side_frames_keep_driver_timestamps_and_sequences(pixel_format):
    kernel = FakeV4L2([sbs_camera(timestamp_offset_ns=123_456_789, frame_count=12)])
    fmt = CaptureFormat(pixel_format, 768, 384)
    with V4L2StereoSource("/dev/video0", fmt=fmt, syscalls=kernel, queue_size=32) as source:
        frames = read_n(source, 12)
    for n, frame in enumerate(frames):
        assert frame.sequence == n
        assert frame.dropped_before == 0
        # struct timeval: microsecond resolution
        assert frame.t_device_ns == (T0_NS + n * PERIOD_NS + 123_456_789) // 1000 * 1000
        assert frame.left.shape == frame.right.shape == (384, 384, 3)
        assert frame.left.dtype == np.uint8
        assert abs(int(np.median(frame.left)) - grey_level(n)) <= 2
        assert abs(int(np.median(frame.right)) - (255 - grey_level(n))) <= 2
        assert frame.eye_skew_ns == 0
    assert [f.t_ns for f in frames] == sorted(f.t_ns for f in frames)


def test_top_bottom_layout_splits_rows():
    camera = FakeCamera(
        "/dev/video0",
        formats=(FakeFormat("YUYV", ((384, 768),)),),
        frame_source=stereo_pattern,
    )
    kernel = FakeV4L2([camera])
    fmt = CaptureFormat("YUYV", 384, 768)
    with V4L2StereoSource(
        "/dev/video0", fmt=fmt, layout="top-bottom", syscalls=kernel, queue_size=8
    ) as source:
        frame = source.read(5)
    assert frame.left.shape == frame.right.shape == (384, 384, 3)
    n = frame.sequence  # 0, unless a busy machine let the queue drop the first frames
    assert abs(int(np.median(frame.left)) - grey_level(n)) <= 2
    assert abs(int(np.median(frame.right)) - (255 - grey_level(n))) <= 2


def test_sequence_gaps_are_counted_exactly_as_drops():
    lost = frozenset({3, 4, 9, 15, 16, 17})
    errors = frozenset({11})  # delivered by the driver with V4L2_BUF_FLAG_ERROR
    kernel = FakeV4L2([sbs_camera(lost_frames=lost, error_frames=errors, frame_count=20)])
    fmt = CaptureFormat("YUYV", 768, 384)
    with V4L2StereoSource("/dev/video0", fmt=fmt, syscalls=kernel, queue_size=64) as source:
        frames = read_n(source, 20 - len(lost) - len(errors))
        stats, eye = source.stats, source.eye_stats[0]
    expected = [n for n in range(20) if n not in lost | errors]
    assert [f.sequence for f in frames] == expected
    gaps = {f.sequence: f.dropped_before for f in frames if f.dropped_before}
    assert gaps == {5: 2, 10: 1, 12: 1, 18: 3}
    assert stats.dropped_by_device == 7
    assert stats.dropped_by_consumer == 0
    assert eye.error_buffers == 1
    assert eye.sequence_gaps == 7 - 1  # the error buffer is counted once, in error_buffers


def test_device_that_disappears_mid_stream_keeps_what_was_captured():
    kernel = FakeV4L2([sbs_camera(disconnect_after=6)])
    fmt = CaptureFormat("MJPG", 768, 384)
    with V4L2StereoSource("/dev/video0", fmt=fmt, syscalls=kernel, queue_size=16) as source:
        frames = read_n(source, 6)
        with pytest.raises(EndoscopeDisconnectedError) as caught:
            source.read(5)
    assert [f.sequence for f in frames] == list(range(6))
    assert isinstance(caught.value, ConnectionError)
    assert caught.value.errno == errno.ENODEV
    assert "/dev/video0" in str(caught.value) and "VIDIOC_DQBUF" in str(caught.value)


def test_unplug_while_streaming_in_real_time_and_close_cleans_up():
    kernel = FakeV4L2([sbs_camera()], realtime=True)
    fmt = CaptureFormat("YUYV", 768, 384)
    source = V4L2StereoSource("/dev/video0", fmt=fmt, syscalls=kernel, queue_size=16).open()
    try:
        first = source.read(2)
        # real-time fake: the buffer timestamp is CLOCK_MONOTONIC, like time.monotonic_ns()
        assert 0 <= first.t_ns - first.t_device_ns < 500_000_000
        threading.Timer(0.15, kernel.unplug, ["/dev/video0"]).start()
        with pytest.raises(EndoscopeDisconnectedError):
            while True:
                source.read(3)
    finally:
        source.close()
    state = kernel.device("/dev/video0")
    assert not state.streaming and not state.buffers


def test_corrupt_payload_is_a_frame_error_naming_device_and_sequence():
    kernel = FakeV4L2([sbs_camera(corrupt_frames=frozenset({2}))])
    fmt = CaptureFormat("YUYV", 768, 384)
    with V4L2StereoSource("/dev/video0", fmt=fmt, syscalls=kernel, queue_size=16) as source:
        assert [f.sequence for f in read_n(source, 2)] == [0, 1]
        with pytest.raises(EndoscopeFrameError, match=r"/dev/video0: frame sequence 2: .*YUYV"):
            source.read(5)


def test_close_is_prompt_while_waiting_for_a_frame():
    kernel = FakeV4L2([sbs_camera()], realtime=True)
    fmt = CaptureFormat("YUYV", 768, 384, 25)
    source = V4L2StereoSource("/dev/video0", fmt=fmt, syscalls=kernel).open()
    source.read(2)
    started = time.monotonic()
    source.close()
    source.close()
    assert time.monotonic() - started < 0.5
    assert "VIDIOC_STREAMOFF" in kernel.calls


# -- two devices ----------------------------------------------------------------------------------
def test_two_devices_are_paired_by_timestamp_and_the_skew_reported():
    skew_ns = 3_217_000
    left = eye_camera("/dev/video0", lost_frames=frozenset({7}), frame_count=15)
    right = eye_camera(
        "/dev/video2",
        timestamp_offset_ns=skew_ns,
        lost_frames=frozenset({4, 5}),
        frame_count=15,
        seed=1,
    )
    kernel = FakeV4L2([left, right])
    fmt = CaptureFormat("YUYV", 384, 384)
    with V4L2StereoSource(
        "/dev/video0", "/dev/video2", fmt=fmt, syscalls=kernel, queue_size=32
    ) as source:
        frames = read_n(source, 12)
        eyes = source.eye_stats
    expected = [n for n in range(15) if n not in {4, 5, 7}][:12]
    assert [f.sequence for f in frames] == expected
    assert all(f.eye_skew_ns == skew_ns for f in frames)
    assert [f.dropped_before for f in frames if f.dropped_before] == [2, 1]
    for f in frames:
        assert f.t_device_ns == T0_NS + f.sequence * PERIOD_NS
        assert abs(int(np.median(f.left)) - grey_level(f.sequence)) <= 2
        assert abs(int(np.median(f.right)) - grey_level(f.sequence)) <= 2
    assert eyes[0].unpaired == 2  # left 4 and 5 had no right partner
    assert eyes[1].unpaired == 1  # right 7 had no left partner
    assert eyes[1].sequence_gaps == 2 and eyes[0].sequence_gaps == 1


def test_eyes_further_apart_than_the_tolerance_never_pair():
    left = eye_camera("/dev/video0")
    right = eye_camera("/dev/video2", timestamp_offset_ns=3_000_000)
    kernel = FakeV4L2([left, right])
    fmt = CaptureFormat("YUYV", 384, 384)
    with V4L2StereoSource(
        "/dev/video0", "/dev/video2", fmt=fmt, syscalls=kernel, max_skew_ns=2_000_000
    ) as source:
        with pytest.raises(TimeoutError):
            source.read(0.2)
        assert source.eye_stats[0].unpaired > 10
        assert source.stats.delivered == 0


# -- listing --------------------------------------------------------------------------------------
def test_list_devices_describes_formats_sizes_and_rates():
    kernel = FakeV4L2([sbs_camera(), FakeCamera("/dev/video1", capture_capable=False)])
    devices = list_devices(kernel)
    assert [d.path for d in devices] == ["/dev/video0", "/dev/video1"]
    main, meta = devices
    assert main.capture and main.driver == "uvcvideo" and main.card == "Fake stereo endoscope"
    assert main.formats == {
        "MJPG": [(768, 384, (25.0, 30.0)), (1280, 720, (25.0, 30.0))],
        "YUYV": [(768, 384, (25.0,)), (640, 480, (25.0,))],
    }
    assert not meta.capture and meta.formats == {}
    assert list_devices(kernel, "/dev/nothing*") == []
