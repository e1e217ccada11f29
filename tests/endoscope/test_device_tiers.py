"""One test class, two tiers: the V4L2 source on the fake kernel (`FakeV4L2`, a side-by-side
MJPG device at 25 fps on the host clock), and a real UVC camera when ``--camera /dev/videoN``
is given (twice for a left and a right device; without it the hardware tier is skipped,
visibly)."""

from __future__ import annotations

import itertools
import os
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pytest

from hw.endoscope.fake_v4l2 import FakeCamera, FakeFormat, FakeV4L2
from hw.endoscope.syscalls import Syscalls
from hw.endoscope.v4l2 import V4L2Device, V4L2StereoSource
from tests.capture.support import image


def _side_by_side(n: int, width: int, height: int) -> np.ndarray:
    left = image(n, height)
    return np.concatenate([left, np.roll(left, 3, axis=1)], axis=1)[:, :width]


@dataclass
class Camera:
    devices: list[str]
    syscalls: Syscalls | None  # None: the real kernel
    kernel: FakeV4L2 | None = None

    def source(self) -> V4L2StereoSource:
        right = self.devices[1] if len(self.devices) == 2 else None
        return V4L2StereoSource(
            self.devices[0], right, syscalls=self.syscalls, queue_size=64, strict_format=False
        )  # whatever size the camera offers

    def open_descriptors(self) -> int:
        if self.kernel is not None:
            return len(self.kernel.open_fds())
        return len(os.listdir("/proc/self/fd"))


@pytest.fixture(params=["fake", pytest.param("hardware", marks=pytest.mark.hardware)])
def camera(request: pytest.FixtureRequest) -> Iterator[Camera]:
    if request.param == "hardware":
        devices = request.config.getoption("--camera")
        if not devices:
            pytest.skip("hardware tier: no --camera given")
        yield Camera(list(devices), None)
        return
    fake = FakeCamera("/dev/video0", formats=(FakeFormat("MJPG", ((768, 384),), (25,)),),
                      frame_source=_side_by_side)  # fmt: skip
    kernel = FakeV4L2([fake], realtime=True)
    yield Camera(["/dev/video0"], kernel, kernel)


class TestAnyCamera:
    def test_describes_a_capture_device_and_its_formats(self, camera: Camera) -> None:
        for path in camera.devices:
            device = V4L2Device(path, syscalls=camera.syscalls).open_for_query()
            try:
                info = device.describe()
            finally:
                device.close()
            assert info.capture, f"{path} is not a capture device"
            assert set(info.formats) & {"MJPG", "YUYV"}, info.formats
            assert all(sizes for sizes in info.formats.values())

    def test_streams_with_device_timestamps_and_exact_drop_accounting(self, camera: Camera):
        with camera.source() as source:
            frames = [source.read(timeout=5.0) for _ in range(30)]
        for frame in frames:
            assert frame.left.dtype == np.uint8 and frame.left.ndim == 3
            assert frame.left.shape == frame.right.shape
            # the buffer timestamp is CLOCK_MONOTONIC, before receipt, on the host's clock
            assert 0 <= frame.t_ns - frame.t_device_ns < 1_000_000_000
        for a, b in itertools.pairwise(frames):
            assert b.sequence - a.sequence - 1 == b.dropped_before  # every gap counted
            assert b.t_device_ns > a.t_device_ns
        period_ns = np.diff([f.t_device_ns for f in frames]) / np.diff([f.sequence for f in frames])
        assert 1e9 / 121 < np.median(period_ns) < 1e9 / 4  # a camera's frame rate, 5-120 fps

    def test_close_releases_every_descriptor(self, camera: Camera) -> None:
        before = camera.open_descriptors()
        with camera.source() as source:
            source.read(timeout=5.0)
            assert camera.open_descriptors() > before
        assert camera.open_descriptors() == before
