"""The simulator package's exceptions: one tree."""

from __future__ import annotations


class SimError(Exception):
    """Base of every error raised by `hw.sim`."""


class RenderCacheError(SimError):
    """A render cache that cannot be used: unreadable, for another scene, or incomplete."""


class RenderCacheMiss(RenderCacheError, LookupError):
    """A pose the cache holds no frame for: the trajectory, the look or the frame times are
    not those the cache was rendered for, or the run outlasts it."""
