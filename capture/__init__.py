"""Calibration (stereo, rectification, hand-eye) and recording of lab sessions.

The package's errors form one tree under `CaptureError` (`capture.errors`, and the session
branch in `capture.session_errors`); a rig file's `RigFileError` and the calibration files'
`CalibrationFileError` are of it too, defined beside the formats they read."""

from capture.errors import CalibrationError, CaptureError
from capture.session_errors import (
    DiskWriteError,
    RecorderBehindError,
    SessionError,
    SessionExistsError,
    SessionFormatError,
    SessionUsageError,
    WriterStuckError,
)

__all__ = [
    "CalibrationError",
    "CaptureError",
    "DiskWriteError",
    "RecorderBehindError",
    "SessionError",
    "SessionExistsError",
    "SessionFormatError",
    "SessionUsageError",
    "WriterStuckError",
]
