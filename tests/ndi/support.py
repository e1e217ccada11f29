"""Helpers for the driver tests: fast settings, collecting samples, exact loss accounting."""

from __future__ import annotations

import collections
import itertools
import time

from hw.ndi.sample import ToolSample
from hw.ndi.tracker import Tracker, TrackerConfig

# Short time-outs so that failure paths finish quickly; the logic is the same as the defaults.
FAST = TrackerConfig(reply_timeout_s=0.3, reset_timeout_s=1.0, reconnect_timeout_s=5.0)


def collect(tracker: Tracker, frames_per_tool: int, timeout_s: float = 20.0,
            handles: int | None = None) -> list[ToolSample]:  # fmt: skip
    """Samples until every tool has `frames_per_tool` of them."""
    wanted = handles or len(tracker.tools)
    counts: collections.Counter[int] = collections.Counter()
    samples = []
    deadline = time.monotonic() + timeout_s
    while len(counts) < wanted or min(counts.values()) < frames_per_tool:
        assert time.monotonic() < deadline, f"only {dict(counts)} frames in {timeout_s} s"
        sample = tracker.get(timeout=0.5)
        if sample is not None:
            samples.append(sample)
            counts[sample.handle] += 1
    return samples


def frame_gaps(samples: list[ToolSample]) -> int:
    """Frames missing between the first and last delivered frame of each tool."""
    by_handle: dict[int, list[int]] = collections.defaultdict(list)
    for sample in samples:
        by_handle[sample.handle].append(sample.frame)
    missing = 0
    for frames in by_handle.values():
        steps = [(b - a) & 0xFFFFFFFF for a, b in itertools.pairwise(frames)]
        assert all(0 < step < 1 << 31 for step in steps), "frames out of order or repeated"
        missing += sum(step - 1 for step in steps)
    return missing


def stop_and_drain(tracker: Tracker, samples: list[ToolSample]) -> list[ToolSample]:
    """Stop the reader and take what is still queued: then `samples` is every sample the driver
    delivered, so its counters can be checked against them exactly."""
    tracker.stop()
    while (sample := tracker.get(timeout=0)) is not None:
        samples.append(sample)
    return samples
