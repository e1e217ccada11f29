"""Synchronisation diagnostics: one report of every figure, and a PNG of the timestamps and the
offset search.

`sync_report(sync)` gathers, from a `Synchronizer` that has run, per stream (tracker, camera):
the device rate (from the fitted period), the delivered rate (device rate × the fraction of
counter ticks that arrived), drift, receipt jitter and delays above the fitted line, drops
(counter ticks that never arrived), duplicates, late receipts, counter resets and wraps; and
for the frames: how many were emitted, the pairing rate (frames with a pose) and the refused
frames by reason. `SyncReport.as_dict()` is what `arthromap sync check` prints.

`plot_diagnostics(path, residuals, offset)` draws, for each stream, the raw receipt minus the
filtered time (the delays the clock model removes: one-sided, with late reads far above) and,
when the truth is known, the filtered time minus the true event time (what is left, summarised
by `error_stats`: its RMS, its bias — the part of the receipt delay that no clock model can
see, which the camera↔tracker offset absorbs — and its RMS about the bias); and the offset
search: NCC against the offset over the whole range, then around the optimum with the
estimate, its ± one standard error band and the true offset when known.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from sync import figure
from sync.clock import ClockStats
from sync.synchronizer import Synchronizer
from sync.temporal import OffsetEstimate


@dataclass(frozen=True)
class StreamReport:
    """One stream's figures (see the module docstring); times in ms, rates in Hz."""

    name: str
    samples: int
    device_rate_hz: float
    delivered_rate_hz: float
    drift_ppm: float
    jitter_ms: float
    delay_p50_ms: float
    delay_p95_ms: float
    drops: int
    duplicates: int
    late: int
    resets: int
    wraps: int
    clamped: int


@dataclass(frozen=True)
class SyncReport:
    """Both streams' figures and the frames' fate. `pairing_rate`: emitted frames with a pose;
    `refused`: frames without one, by `Refusal` name; `timed_out`: released by the wait bound;
    `forced`: released because too many frames were pending."""

    tracker: StreamReport
    camera: StreamReport
    frames: int
    emitted: int
    paired: int
    pairing_rate: float
    refused: dict[str, int]
    timed_out: int
    forced: int

    def as_dict(self) -> dict:
        out = asdict(self)
        for stream in ("tracker", "camera"):
            out[stream] = {k: _round(v) for k, v in out[stream].items()}
        out["pairing_rate"] = round(self.pairing_rate, 4)
        return out


def _round(value: object) -> object:
    return round(value, 4) if isinstance(value, float) else value


def stream_report(name: str, stats: ClockStats) -> StreamReport:
    """A stream's figures from its clock model's statistics."""
    unique = stats.samples - stats.duplicates
    device_rate = 1e9 / stats.period_ns if stats.period_ns > 0 else 0.0
    delivered = device_rate * unique / (unique + stats.lost) if unique + stats.lost else 0.0
    return StreamReport(
        name=name,
        samples=stats.samples,
        device_rate_hz=device_rate,
        delivered_rate_hz=delivered,
        drift_ppm=stats.drift_ppm,
        jitter_ms=stats.jitter_ns / 1e6,
        delay_p50_ms=stats.delay_p50_ns / 1e6,
        delay_p95_ms=stats.delay_p95_ns / 1e6,
        drops=stats.lost,
        duplicates=stats.duplicates,
        late=stats.late,
        resets=stats.resets,
        wraps=stats.wraps,
        clamped=stats.clamped,
    )


def sync_report(sync: Synchronizer) -> SyncReport:
    """The report of a synchroniser that has run (see the module docstring)."""
    stats = sync.stats
    refused = sum(stats.refused.values())
    paired = stats.emitted - refused
    return SyncReport(
        tracker=stream_report("tracker", sync.tracker_clock.stats),
        camera=stream_report("camera", sync.camera_clock.stats),
        frames=stats.frames,
        emitted=stats.emitted,
        paired=paired,
        pairing_rate=paired / stats.emitted if stats.emitted else 0.0,
        refused=dict(stats.refused),
        timed_out=stats.timed_out,
        forced=stats.forced,
    )


@dataclass(frozen=True)
class Residuals:
    """One stream's timestamps for the plot: `t_s` since the run's start, `delay_ms` = raw
    receipt − filtered time, `error_ms` = filtered time − true event time (None: unknown)."""

    name: str
    t_s: np.ndarray
    delay_ms: np.ndarray
    error_ms: np.ndarray | None = None


def residuals(
    name: str,
    t_receipt_ns: np.ndarray,
    t_filtered_ns: np.ndarray,
    t_true_ns: np.ndarray | None = None,
    *,
    t_origin_ns: int | None = None,
) -> Residuals:
    """`Residuals` from arrays of raw receipts, filtered times and (optionally) true times of
    the same events (the true times with any fixed latency already added, so that a perfect
    filter gives zero)."""
    receipt = np.asarray(t_receipt_ns, np.int64)
    filtered = np.asarray(t_filtered_ns, np.int64)
    if receipt.shape != filtered.shape or receipt.ndim != 1:
        raise ValueError(f"{name}: receipts {receipt.shape} and filtered {filtered.shape} differ")
    origin = int(receipt[0]) if t_origin_ns is None and len(receipt) else int(t_origin_ns or 0)
    error = None
    if t_true_ns is not None:
        true = np.asarray(t_true_ns, np.int64)
        if true.shape != receipt.shape:
            raise ValueError(f"{name}: true times {true.shape} and receipts {receipt.shape} differ")
        error = (filtered - true) / 1e6
    return Residuals(name, (filtered - origin) / 1e9, (receipt - filtered) / 1e6, error)


@dataclass(frozen=True)
class ErrorStats:
    """Filtered − true time of one stream's samples, ms: `rms`; `bias`, the mean (a constant
    part of the receipt delay, which the offset absorbs); `rms_debiased`, the RMS about the
    bias (what the offset cannot absorb); `max_abs`; over `n` samples."""

    n: int
    rms_ms: float
    bias_ms: float
    rms_debiased_ms: float
    max_abs_ms: float


def error_stats(error_ms: np.ndarray) -> ErrorStats:
    """`ErrorStats` of timestamp errors `error_ms` (filtered − true, ms; at least one)."""
    error = np.asarray(error_ms, float)
    if error.ndim != 1 or len(error) == 0:
        raise ValueError(f"timestamp errors must be a non-empty 1-D array, got {error.shape}")
    bias = float(np.mean(error))
    return ErrorStats(
        n=len(error),
        rms_ms=float(np.sqrt(np.mean(error**2))),
        bias_ms=bias,
        rms_debiased_ms=float(np.sqrt(np.mean((error - bias) ** 2))),
        max_abs_ms=float(np.max(np.abs(error))),
    )


_W, _ROW = 1400, 300


def plot_diagnostics(
    path: str | Path,
    streams: list[Residuals],
    offset: OffsetEstimate | None = None,
    *,
    true_offset_ns: float | None = None,
    title: str = "",
    signal: str = "",
) -> Path:
    """Write the diagnostics PNG (see the module docstring); returns its path. `signal` names
    the camera-side motion signal of the offset search (for the panel's title)."""
    rows = len(streams) + (1 if offset is not None else 0)
    image = figure.canvas(_W, 40 + _ROW * max(rows, 1))
    if title:
        figure.cv2.putText(image, title, (20, 28), figure._FONT, 0.7, figure.BLACK, 1,
                           figure.cv2.LINE_AA)  # fmt: skip
    half = _W // 2
    for row, stream in enumerate(streams):
        y = 40 + row * _ROW
        _delay_panel(image, (0, y, half, _ROW), stream)
        _error_panel(image, (half, y, half, _ROW), stream)
    if offset is not None:
        y = 40 + len(streams) * _ROW
        _search_panels(image, y, offset, true_offset_ns, signal)
    path = Path(path)
    figure.write_png(str(path), image)
    return path


def _delay_panel(image: np.ndarray, box: tuple[int, int, int, int], s: Residuals) -> None:
    lo, hi = figure.limits(s.delay_ms, min_span=0.2)
    lo = min(lo, -0.05 * max(hi, 1e-3))
    p = figure.Panel(image, box, figure.limits(s.t_s, pad=0.0), (lo, hi),
                     title=f"{s.name}: raw receipt - filtered time", xlabel="time (s)",
                     ylabel="ms")  # fmt: skip
    p.hline(0.0, figure.GREY)
    p.points(s.t_s, np.clip(s.delay_ms, lo, hi), figure.BLUE, radius=1)
    above = int(np.sum(s.delay_ms > hi))
    lines = [f"median {np.median(s.delay_ms):.3f} ms, p95 {np.percentile(s.delay_ms, 95):.3f} "
             f"ms, n = {len(s.delay_ms)}"]  # fmt: skip
    if above:
        lines.append(f"{above} late receipts above the plot (max {np.max(s.delay_ms):.1f} ms)")
    p.text(lines, corner="top-left")


def _error_panel(image: np.ndarray, box: tuple[int, int, int, int], s: Residuals) -> None:
    if s.error_ms is None:
        p = figure.Panel(image, box, (0, 1), (-1, 1), title=f"{s.name}: filtered - truth")
        p.text(["truth unknown"], corner="top-left")
        return
    lo, hi = figure.limits(s.error_ms, symmetric=True, min_span=0.2)
    p = figure.Panel(image, box, figure.limits(s.t_s, pad=0.0), (lo, hi),
                     title=f"{s.name}: filtered time - true time", xlabel="time (s)",
                     ylabel="ms")  # fmt: skip
    p.hline(0.0, figure.GREY)
    p.points(s.t_s, s.error_ms, figure.GREEN, radius=1)
    e = error_stats(s.error_ms)
    p.text([f"RMS {e.rms_ms:.3f} ms, bias {e.bias_ms:+.3f} ms, max |.| {e.max_abs_ms:.3f} ms",
            f"RMS about the bias {e.rms_debiased_ms:.3f} ms, n = {e.n}"],
           corner="bottom-left")  # fmt: skip


def _search_panels(
    image: np.ndarray, y: int, est: OffsetEstimate, true_ns: float | None, signal: str
) -> None:
    half = _W // 2
    lags = est.lags_ns / 1e6
    what = f" ({signal})" if signal else ""
    p = figure.Panel(image, (0, y, half, _ROW), (lags.min(), lags.max()),
                     figure.limits(est.scores[np.isfinite(est.scores)]),
                     title=f"offset search: NCC vs offset{what}", xlabel="offset (ms)",
                     ylabel="NCC")  # fmt: skip
    p.line(lags, est.scores, figure.BLUE, "NCC (coarse)", thickness=2)
    p.vline(est.offset_ns / 1e6, figure.RED, "estimate")
    if true_ns is not None:
        p.vline(true_ns / 1e6, figure.GREEN, "truth")
    p.legend()

    sigma = est.uncertainty_ns / 1e6
    centre = est.offset_ns / 1e6
    if len(est.fine_lags_ns):
        fine_x, fine_y = est.fine_lags_ns / 1e6, est.fine_scores
    else:
        keep = np.abs(lags - centre) <= 3 * (lags[1] - lags[0])
        fine_x, fine_y = lags[keep], est.scores[keep]
    xs = [fine_x.min(), fine_x.max(), centre - 2 * sigma, centre + 2 * sigma]
    if true_ns is not None:
        xs += [true_ns / 1e6]
    q = figure.Panel(image, (half, y, half, _ROW), (min(xs), max(xs)), figure.limits(fine_y),
                     title="around the optimum: estimate +- 1 standard error",
                     xlabel="offset (ms)", ylabel="NCC")  # fmt: skip
    q.band(centre - sigma, centre + sigma, figure.ORANGE, "+- 1 s.e.")
    q.line(fine_x, fine_y, figure.BLUE, "NCC (fine)", thickness=2)
    q.vline(centre, figure.RED, "estimate")
    lines = [f"estimate {centre:.3f} +- {sigma:.3f} ms, NCC {est.correlation:.4f}"]
    if true_ns is not None:
        q.vline(true_ns / 1e6, figure.GREEN, "truth")
        lines.append(f"truth {true_ns / 1e6:.3f} ms, error {centre - true_ns / 1e6:+.3f} ms")
    q.text(lines)
    q.legend()


__all__ = [
    "ErrorStats",
    "Residuals",
    "StreamReport",
    "SyncReport",
    "error_stats",
    "plot_diagnostics",
    "residuals",
    "stream_report",
    "sync_report",
]
