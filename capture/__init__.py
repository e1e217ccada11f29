"""Calibration (stereo, rectification, hand-eye) and recording of lab sessions."""

from capture.errors import CalibrationError, CaptureError

__all__ = ["CalibrationError", "CaptureError"]
