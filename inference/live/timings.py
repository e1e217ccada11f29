"""The per-frame times of a live run (`StageTimes`), behind one lock: written by the fusion
stage for each frame through it, read by the status line (the latest) and the report (all).

Names: each stage's ms (``sync_wait``, ``slot_wait``, ``rectify``, ``depth``,
``depth_refine``, ``seg``, ``pose``, ``fusion``, ``partial_map``), ``latency`` (ms from the
frame's receipt to the end of its fusion) and ``fused_s`` (host s, `time.monotonic_ns` / 1e9,
when each *fused* frame's fusion ended: frames skipped by fusion are not in it).
"""

from __future__ import annotations

import array
import collections
import threading


class StageTimes:
    """See the module docstring. One float64 per value: an hour at 25 fps is a few MB a name."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._values: dict[str, array.array[float]] = collections.defaultdict(
            lambda: array.array("d")
        )

    def add(self, name: str, value: float) -> None:
        with self._lock:
            self._values[name].append(value)

    def add_frame(self, stage_ms: dict[str, float], latency_ms: float,
                  fused_s: float | None) -> None:  # fmt: skip
        """One frame through fusion: its stages' ms, its latency, and when it was fused (None:
        skipped by fusion)."""
        with self._lock:
            for name, ms in stage_ms.items():
                self._values[name].append(ms)
            self._values["latency"].append(latency_ms)
            if fused_s is not None:
                self._values["fused_s"].append(fused_s)

    def latest(self, n: int) -> dict[str, list[float]]:
        """The last `n` values of each name."""
        with self._lock:
            return {name: list(values[-n:]) for name, values in self._values.items()}

    def all(self) -> dict[str, array.array[float]]:
        """Every value of each name (copies)."""
        with self._lock:
            return {name: array.array("d", values) for name, values in self._values.items()}
