"""The capture package's exceptions.

`CalibrationError` is what every bad calibration input turns into: no board found, too few
views, mismatched image sizes, an unreadable file or config. Its message names the file, view or
field and the value, and says what to change; it is also a `ValueError`, as the inputs are bad
values rather than a broken program.
"""

from __future__ import annotations


class CaptureError(Exception):
    """Base of the capture package's errors."""


class CalibrationError(CaptureError, ValueError):
    """A calibration could not be made from the given inputs (the message says what to fix)."""
