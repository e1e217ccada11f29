"""Stereo endoscope capture: the `StereoSource` interface and its device sources — V4L2 devices
(`hw.endoscope.v4l2`) and the simulated endoscope (`hw.endoscope.sim`) — with one exception
tree (`hw.endoscope.errors`). Replaying a recorded session is capture's (`capture.replay`),
as the session's files are."""

from hw.endoscope.errors import (
    EndoscopeDeviceError,
    EndoscopeDisconnectedError,
    EndoscopeEndOfStream,
    EndoscopeError,
    EndoscopeFormatError,
    EndoscopeFrameError,
    EndoscopeTimeoutError,
    EndoscopeUsageError,
)
from hw.endoscope.source import SourceStats, StereoFrame, StereoSource

__all__ = [
    "EndoscopeDeviceError",
    "EndoscopeDisconnectedError",
    "EndoscopeEndOfStream",
    "EndoscopeError",
    "EndoscopeFormatError",
    "EndoscopeFrameError",
    "EndoscopeTimeoutError",
    "EndoscopeUsageError",
    "SourceStats",
    "StereoFrame",
    "StereoSource",
]
