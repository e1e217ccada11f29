"""Memory stays flat: 3.5 minutes of stream time at full rate (40 Hz tracker, 25 fps camera)
through the clock models, the pose buffer and the synchroniser, offline and accelerated (the
events are synthetic; no clock is read), each stream stalling once for half a minute.

`tracemalloc` slows this code ~7×, so it traces windows of stream time rather than the whole
run: in each window (the steady state after a warm-up of 1.25 minutes, before any stall; near
the end of each stall; and at the end) it counts the memory allocated *by sync/* in the window
that is still alive at its end. In a steady state that is what replaced older state
(clock-window blocks, pending frames: bounded by the structures' sizes, whatever the window's
length); anything kept per event — a leak — grows with the window (20 s: ~1,300 events, so
even 50 B an event is 64 KiB).
"""

from __future__ import annotations

import gc
import tracemalloc
from collections.abc import Iterator

import numpy as np
import pytest

from sync.synchronizer import Synchronizer
from sync.synthetic import counter_stream, fast_sweep, stereo_frames, tool_samples

T0 = 1_000_000_000_000
MINUTE_NS = 60_000_000_000
MOTION = fast_sweep(100.0)
MINUTES = 3.5
# stream: (from minute, for minutes); 30 s is 4.7 times what the pose buffer holds (256 samples)
STALLS = {"tracker": (1.75, 0.5), "camera": (2.5, 0.5)}
_SYNC_ONLY = [
    tracemalloc.Filter(True, "*/sync/*"),
    tracemalloc.Filter(False, "*/sync/synthetic.py"),  # the test's input events
]


def _events(minutes: float, stalls: dict[str, tuple[float, float]]) -> Iterator[tuple[int, object]]:
    """(kind, event) in arrival order, built a chunk at a time (the test holds no long list);
    kind 0: tracker sample, 1: frame. `stalls`: stream → (from minute, minutes) of silence."""
    trk = counter_stream(int(minutes * 60 * 40), 25e6, t0_ns=T0, drift_ppm=50, jitter_ns=3e6,
                         drop_probability=0.02, late_probability=0.005,
                         counter_start=2**32 - 5000, seed=1)  # fmt: skip
    cam = counter_stream(int(minutes * 60 * 25), 40e6, t0_ns=T0 + 7_000_000, drift_ppm=-30,
                         latency_ns=30_000_000, jitter_ns=2e6, drop_probability=0.02,
                         seed=2)  # fmt: skip
    for stall, (start_min, length_min) in stalls.items():
        lo, hi = T0 + start_min * MINUTE_NS, T0 + (start_min + length_min) * MINUTE_NS
        stream = trk if stall == "tracker" else cam
        keep = (stream.t_receipt_ns < lo) | (stream.t_receipt_ns >= hi)
        stream = type(stream)(*(getattr(stream, f)[keep] for f in
                                ("counter", "tick", "t_true_ns", "t_receipt_ns")))  # fmt: skip
        trk, cam = (stream, cam) if stall == "tracker" else (trk, stream)
    chunk_ns = 10_000_000_000
    i = j = 0
    for end in range(T0 + chunk_ns, T0 + int(minutes * MINUTE_NS) + 2 * chunk_ns, chunk_ns):
        i1 = int(np.searchsorted(trk.t_receipt_ns, end))
        j1 = int(np.searchsorted(cam.t_receipt_ns, end))
        part_t = type(trk)(*(a[i:i1] for a in (trk.counter, trk.tick, trk.t_true_ns,
                                               trk.t_receipt_ns)))  # fmt: skip
        part_c = type(cam)(*(a[j:j1] for a in (cam.counter, cam.tick, cam.t_true_ns,
                                               cam.t_receipt_ns)))  # fmt: skip
        samples = tool_samples(part_t, MOTION, t_origin_ns=T0) if len(part_t) else []
        frames = stereo_frames(part_c) if len(part_c) else []
        merged = sorted([(s.t_ns, 0, k, s) for k, s in enumerate(samples)]
                        + [(f.t_ns, 1, k, f) for k, f in enumerate(frames)])  # fmt: skip
        for _, kind, _, event in merged:
            yield kind, event
        i, j = i1, j1


def _windows(stalls: dict[str, tuple[float, float]]) -> list[tuple[int, int]]:
    """20-s windows: after the warm-up, near the end of each stall, just before the end."""
    starts = [1.25] + [a + b - 0.4 for a, b in stalls.values()] + [MINUTES - 0.5]
    return [(T0 + int(m * MINUTE_NS), T0 + int(m * MINUTE_NS) + 20_000_000_000) for m in starts]


def _run(stalls: dict[str, tuple[float, float]]) -> tuple[list[int], Synchronizer, int]:
    """Alive bytes allocated by sync/ in each window, the synchroniser, frames emitted."""
    sync = Synchronizer(offset_ns=-30_000_000)
    windows = _windows(stalls)
    alive: list[int] = []
    emitted = 0
    tracing = False
    for kind, event in _events(MINUTES, stalls):
        t = event.t_ns  # type: ignore[attr-defined]
        if windows and not tracing and t >= windows[0][0]:
            gc.collect()
            tracemalloc.start(1)
            tracing = True
        elif tracing and t >= windows[0][1]:
            gc.collect()
            snapshot = tracemalloc.take_snapshot().filter_traces(_SYNC_ONLY)
            alive.append(sum(stat.size for stat in snapshot.statistics("filename")))
            tracemalloc.stop()
            tracing = False
            windows.pop(0)
        out = sync.on_sample(event) if kind == 0 else sync.on_frame(event)  # type: ignore[arg-type]
        emitted += len(out)  # the consumer keeps nothing
    if tracing:
        tracemalloc.stop()
    return alive, sync, emitted


@pytest.mark.slow
def test_memory_is_flat_over_minutes_of_stream() -> None:
    """One run holds both cases: the first window is the steady state before any stall."""
    alive, sync, emitted = _run(STALLS)
    stats = sync.stats
    assert len(alive) == len(_windows(STALLS))  # every window was traced
    assert stats.frames > 4_200  # 25 fps, 2 % dropped, half a minute stalled
    assert emitted == stats.emitted >= stats.frames - stats.pending_frames
    assert max(alive) < 64 * 1024, f"sync/ kept {alive} B per 20-s window"
    assert stats.buffered_samples <= sync.poses.capacity
    assert stats.pending_frames <= 16
    # the frames of the tracker's stall went out refused, and none was kept
    refused = stats.refused.get("NO_SAMPLE_AFTER", 0) + stats.refused.get("GAP_TOO_LONG", 0)
    assert refused > 0.5 * 60 * 25 * 0.9
    # samples kept coming while the camera stalled: the buffer overflowed, did not grow
    assert sync.poses.stats.overflowed > 0
