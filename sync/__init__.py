"""Putting the tracker and the camera on one clock: clock models, buffers, interpolation, the
synchroniser and latency estimation (pure maths; `sync.sim_runs` and `sync.sessions` drive
devices and read files for the command line)."""

from sync.errors import (
    BufferUsageError,
    ClockUsageError,
    InterpolationError,
    SessionReadError,
    SyncError,
    SyncUsageError,
    TemporalError,
)

__all__ = [
    "BufferUsageError",
    "ClockUsageError",
    "InterpolationError",
    "SessionReadError",
    "SyncError",
    "SyncUsageError",
    "TemporalError",
]
