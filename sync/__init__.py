"""Putting the tracker and the camera on one clock: clock models, buffers, interpolation, the
synchroniser and latency estimation (pure maths; `sync.sim_runs` drives the simulated devices
for the command line; recorded sessions are read by capture, which owns their files)."""

from sync.errors import (
    BufferUsageError,
    ClockUsageError,
    InterpolationError,
    SyncError,
    SyncUsageError,
    TemporalError,
)

__all__ = [
    "BufferUsageError",
    "ClockUsageError",
    "InterpolationError",
    "SyncError",
    "SyncUsageError",
    "TemporalError",
]
