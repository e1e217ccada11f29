"""The sync package's exceptions: one tree under `SyncError`, each member also a `ValueError`
(every one is bad input: a caller's mistake or data that cannot give an answer). Messages name
the argument, file or line and the value."""

from __future__ import annotations


class SyncError(ValueError):
    """Base of every error raised by `sync`."""


class BufferUsageError(SyncError):
    """A buffer was configured or fed wrongly (the caller's mistake)."""


class ClockUsageError(SyncError):
    """A clock model was configured or fed wrongly (the caller's mistake)."""


class InterpolationError(SyncError):
    """Arrays handed to the interpolation do not fit together (the caller's mistake)."""


class SyncUsageError(SyncError):
    """The synchroniser was configured or fed wrongly (the caller's mistake)."""


class TemporalError(SyncError):
    """The signals cannot give an offset (too short, flat, mismatched)."""
