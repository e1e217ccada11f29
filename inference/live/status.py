"""The live status line (`status_line`), printed every `status_every_s` while a run goes:
input and fused fps over the latest frames, ms per stage, latency p50/p95, drops by reason,
frames without a pose, a silent tracker, blocks in use and chunk progress."""

from __future__ import annotations

import numpy as np

from inference.live.counters import LiveCounts

STAGES = ("rectify", "depth", "seg", "pose", "fusion")


def status_line(t_s: float, counts: LiveCounts, latest: dict[str, list[float]], *,
                chunk_frames: int, tracker_silent_s: float) -> str:  # fmt: skip
    """One line at `t_s` s into the run: `counts` and the `latest` per-frame times
    (`inference.live.timings.StageTimes.latest`); `chunk_frames`, the frames of a full
    chunk; `tracker_silent_s`, since the camera's tool last delivered (shown past 0.5 s)."""
    c = counts
    fused = latest.get("fused_s", [])
    out_fps = (len(fused) - 1) / (fused[-1] - fused[0]) if len(fused) > 1 else 0.0
    span_s = ((c.last_frame_ns or 0) - (c.first_frame_ns or 0)) / 1e9
    in_fps = (c.frames_received - 1) / span_s if span_s > 0 else 0.0
    stages = " ".join(f"{name} {np.mean(latest[name]):.0f}" for name in STAGES
                      if latest.get(name))  # fmt: skip
    latency = latest.get("latency", [])
    p50, p95 = np.percentile(latency, [50, 95]) if latency else (0.0, 0.0)
    drops = " ".join(f"{k} {v}" for k, v in sorted(c.dropped.items()) if v) or "none"
    refused = sum(c.refused_by_sync.values())
    silent = f" | TRACKER SILENT {tracker_silent_s:.1f} s" if tracker_silent_s > 0.5 else ""
    trouble = (f" | no pose: {refused} frames" if refused else "") + silent
    f = c.fusion
    return (f"live {t_s:5.1f} s | in {in_fps:4.1f} fps | fused {out_fps:4.1f} fps | "
            f"{stages} ms | latency p50 {p50:.0f} p95 {p95:.0f} ms | dropped {drops} | "
            f"blocks {f.blocks}/{f.capacity} | chunk {f.chunk} "
            f"({f.frames_in_chunk}/{chunk_frames}) | {c.chunks} written{trouble}")  # fmt: skip
