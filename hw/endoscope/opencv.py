"""Fallback capture through OpenCV's `VideoCapture` (backend `CAP_V4L2` by default), for setups
where the ioctl driver in `hw.endoscope.v4l2` cannot be used.

What is lost, and how it is made up for: OpenCV gives the driver's buffer timestamp
(`CAP_PROP_POS_MSEC`, CLOCK_MONOTONIC on V4L2, millisecond float) but never the sequence number,
so drops are *inferred* from timestamp gaps: a gap of g periods counts ``round(g) − 1`` lost
frames, and `sequence` is the inferred sensor frame count since the first frame. Pixel format
negotiation is OpenCV's (it may silently pick another size: the size actually delivered is
checked against the request). Prefer `V4L2StereoSource`; this is the plan B.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from hw.endoscope.errors import EndoscopeDeviceError, EndoscopeFormatError, EndoscopeUsageError
from hw.endoscope.source import LAYOUTS, StereoFrame, StereoSource, split_packed


def inferred_drops(previous_ns: int | None, current_ns: int, period_ns: int) -> int:
    """Frames lost between two timestamps `period_ns` apart nominally (0 for the first)."""
    if previous_ns is None:
        return 0
    return max(round((current_ns - previous_ns) / period_ns) - 1, 0)


class OpenCVStereoSource(StereoSource):
    """One stereo device (`layout` side-by-side or top-bottom) read with OpenCV. `source` is a
    device path or index (or, with another `backend`, a video file)."""

    def __init__(
        self,
        source: str | int,
        *,
        width: int = 768,
        height: int = 384,
        fps: float = 25.0,
        layout: str = "side-by-side",
        backend: int | None = None,
        queue_size: int = 4,
    ) -> None:
        super().__init__(queue_size=queue_size, name=f"opencv:{source}")
        if layout not in LAYOUTS:
            raise EndoscopeUsageError(f"layout must be one of {LAYOUTS}, got {layout!r}")
        self.source = source
        self.width, self.height, self.fps = width, height, fps
        self.layout = layout
        self.backend = backend
        self.period_ns = round(1e9 / fps)
        self._capture_device = None
        self._last_ns: int | None = None
        self._sequence = -1

    def _open(self) -> None:
        import cv2

        backend = cv2.CAP_V4L2 if self.backend is None else self.backend
        cap = cv2.VideoCapture(self.source, backend)
        if not cap.isOpened():
            raise EndoscopeDeviceError(str(self.source), "OpenCV cannot open it")
        self._capture_device = cap
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
        cap.set(cv2.CAP_PROP_FPS, self.fps)

    def _close(self) -> None:
        cap, self._capture_device = self._capture_device, None
        if cap is not None:
            cap.release()

    def _capture(self, stop: threading.Event) -> StereoFrame | None:
        import cv2

        cap = self._capture_device
        assert cap is not None
        ok, image = cap.read()
        if not ok or image is None:
            return None
        t_ns = time.monotonic_ns()
        if image.shape[:2] != (self.height, self.width):
            raise EndoscopeFormatError(
                f"{self.source}: asked for {self.width}x{self.height}, OpenCV delivers "
                f"{image.shape[1]}x{image.shape[0]}"
            )
        t_device_ns = round(cap.get(cv2.CAP_PROP_POS_MSEC) * 1e6)
        gap = inferred_drops(self._last_ns, t_device_ns, self.period_ns)
        self._last_ns = t_device_ns
        self._sequence += gap + 1
        left, right = split_packed(image, self.layout)
        return StereoFrame(
            left=np.ascontiguousarray(left),
            right=np.ascontiguousarray(right),
            t_ns=t_ns,
            t_device_ns=t_device_ns,
            sequence=self._sequence,
            dropped_before=gap,
        )
