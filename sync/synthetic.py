"""Synthetic streams with known truth, for tests and the bench.

A device counter ticking at a (drifting) period, each tick received by the host after a fixed
latency plus a one-sided delay; some ticks lost, some received very late; optionally wrapped.
And the same as `ToolSample`s and `StereoFrame`s following a ground-truth motion.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

from hw.endoscope.source import StereoFrame
from hw.ndi.replies import HandleStatus, PortStatus
from hw.ndi.sample import ToolSample
from hw.sim.motion import Motion, SweepMotion

_TINY = np.zeros((1, 1, 3), np.uint8)
_PORT_OK = int(PortStatus.OCCUPIED | PortStatus.INITIALISED | PortStatus.ENABLED)


@dataclass(frozen=True)
class CounterStream:
    """`counter`: raw device counter (wrapped); `tick`: unwrapped tick index; `t_true_ns`: the
    event's host time; `t_receipt_ns`: its receipt (true + latency + delay). Arrival order."""

    counter: np.ndarray
    tick: np.ndarray
    t_true_ns: np.ndarray
    t_receipt_ns: np.ndarray

    def __len__(self) -> int:
        return len(self.counter)


def counter_stream(
    n: int,
    period_ns: float,
    *,
    t0_ns: int = 1_000_000_000_000,
    drift_ppm: float = 0.0,
    jitter_ns: float = 0.0,
    jitter: Literal["uniform", "exponential"] = "uniform",
    latency_ns: int = 0,
    drop_probability: float = 0.0,
    late_probability: float = 0.0,
    late_ns: tuple[float, float] = (10e6, 80e6),
    counter_start: int = 0,
    modulus: int | None = 1 << 32,
    seed: int = 0,
) -> CounterStream:
    """`n` ticks (before drops). Delays: uniform in [0, jitter_ns] or exponential of mean
    jitter_ns/3; late receipts add uniform(late_ns)."""
    rng = np.random.default_rng(seed)
    tick = np.arange(n, dtype=np.int64)
    tick = tick[rng.random(n) >= drop_probability]
    t_true = t0_ns + np.round(tick * period_ns * (1.0 + drift_ppm * 1e-6)).astype(np.int64)
    if jitter == "uniform":
        delay = rng.uniform(0.0, jitter_ns, len(tick))
    else:
        delay = np.minimum(rng.exponential(jitter_ns / 3.0, len(tick)), 4 * jitter_ns)
    late = rng.random(len(tick)) < late_probability
    delay[late] += rng.uniform(*late_ns, int(late.sum()))
    receipt = t_true + latency_ns + np.round(delay).astype(np.int64)
    # a late receipt cannot overtake the next one on one serial line / USB pipe
    receipt = np.maximum.accumulate(receipt)
    counter = counter_start + tick
    if modulus is not None:
        counter %= modulus
    return CounterStream(counter, tick, t_true, receipt)


def fast_sweep(speed_mm_s: float = 100.0) -> SweepMotion:
    """A smooth sweep whose peak speed is about `speed_mm_s` (x and y), with tens of degrees of
    rotation: the interpolation's test trajectory."""
    scale = speed_mm_s / 100.0
    return SweepMotion(
        amplitude_mm=(30.0 * scale, 20.0 * scale, 5.0 * scale),
        period_s=(2.0, 2.5, 4.0),
        rotation_amplitude_rad=(0.3, 0.2, 0.4),
        rotation_period_s=(3.0, 4.0, 5.0),
    )


def tool_samples(
    stream: CounterStream,
    motion: Motion,
    *,
    handle: int = 10,
    t_origin_ns: int | None = None,
    missing: np.ndarray | None = None,
) -> list[ToolSample]:
    """The stream as `ToolSample`s of `handle` posed by `motion` at each tick's true time
    (seconds since `t_origin_ns`, default the first true time); `missing`: a boolean mask of
    samples reported MISSING."""
    origin = stream.t_true_ns[0] if t_origin_ns is None else t_origin_ns
    poses = motion.poses_at((stream.t_true_ns - origin) / 1e9)
    quats = Rotation.from_matrix(poses[:, :3, :3]).as_quat()
    out = []
    for i in range(len(stream)):
        if missing is not None and missing[i]:
            out.append(ToolSample(handle, int(stream.t_receipt_ns[i]), int(stream.counter[i]),
                                  HandleStatus.MISSING, _PORT_OK, 0, None, None, None))  # fmt: skip
            continue
        out.append(
            ToolSample(
                handle=handle,
                t_ns=int(stream.t_receipt_ns[i]),
                frame=int(stream.counter[i]),
                status=HandleStatus.VALID,
                port_status=_PORT_OK,
                system_status=0,
                rotation_xyzw=tuple(float(q) for q in quats[i]),  # type: ignore[arg-type]
                translation_mm=tuple(float(p) for p in poses[i, :3, 3]),  # type: ignore[arg-type]
                error_mm=0.1,
            )
        )
    return out


def stereo_frames(stream: CounterStream, *, device_offset_ns: int = 0) -> list[StereoFrame]:
    """The stream as 1×1 `StereoFrame`s (sequence = counter, device time = true time + offset)."""
    frames = []
    previous = None
    for i in range(len(stream)):
        tick = int(stream.tick[i])
        dropped = 0 if previous is None else tick - previous - 1
        previous = tick
        frames.append(
            StereoFrame(
                left=_TINY,
                right=_TINY,
                t_ns=int(stream.t_receipt_ns[i]),
                t_device_ns=int(stream.t_true_ns[i]) + device_offset_ns,
                sequence=int(stream.counter[i]),
                dropped_before=dropped,
            )
        )
    return frames


__all__ = [
    "CounterStream",
    "counter_stream",
    "fast_sweep",
    "stereo_frames",
    "tool_samples",
]
