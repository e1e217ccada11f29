"""Stereo endoscope capture: the `StereoSource` interface and its sources — V4L2 devices
(`hw.endoscope.v4l2`), recorded sessions (`hw.endoscope.replay`) and the simulated endoscope
(`hw.endoscope.sim`) — with one exception tree (`hw.endoscope.errors`)."""

from hw.endoscope.errors import (
    EndoscopeDeviceError,
    EndoscopeDisconnectedError,
    EndoscopeEndOfStream,
    EndoscopeError,
    EndoscopeFormatError,
    EndoscopeFrameError,
    EndoscopeReplayError,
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
    "EndoscopeReplayError",
    "EndoscopeTimeoutError",
    "EndoscopeUsageError",
    "SourceStats",
    "StereoFrame",
    "StereoSource",
]
