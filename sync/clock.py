"""Device clock → host clock: a windowed lower-envelope fit, one model per stream.

Every device stamps its samples with its own counter — the Aurora's frame number (u32, 40 Hz),
a V4L2 buffer's sequence number or timestamp — and the host stamps each on receipt with
`time.monotonic_ns()`. The counter is regular (one tick per device frame, give or take the
oscillator's drift); the receipt is not: it comes after the event by a fixed transport latency
plus a delay that is *never negative* and spread over milliseconds (serial polling, USB
scheduling, the GIL). A `ClockModel` fits ::

    host_ns ≈ t_ref_ns + slope_ns · (counter − counter_ref)

over a window of recent samples and returns, for each sample, the host time its counter maps to
(the *filtered* time) beside the raw receipt. It is always fitted against the device's counter,
never a host-side count: a dropped frame then leaves a gap in the counter and costs nothing.

Estimator — why a lower envelope and not least squares. Write the receipt as
``h_i = a + b·c_i + d_i`` with delays ``d_i ≥ 0``. Least squares treats ``d_i`` as zero-mean
noise: it puts the line through the middle of the delays, its error falls only as σ/√N, and one
late read (a stall, a blocked thread: ``d_i`` of tens of ms) drags the line up and tilts it. The
physics says the line lies *below* every point. Minimising ``Σ d_i`` subject to ``d_i ≥ 0`` is
the linear programme of Moon, Skelly & Towsley (1999, clock skew from one-way delays); it is the
maximum-likelihood line when the delays are exponential (``∏ λe^{−λd_i}`` is largest when
``Σ d_i`` is smallest) and close to it for any delay density that is positive near zero
(uniform, half-normal, a poll loop's uniform age). Its solution is the edge of the points' lower
convex hull that spans the mean counter, so it is computed exactly in O(1) amortised per sample
(monotone chain, hull kept incrementally). Only the few fastest receipts — the hull's vertices —
determine the line: a late read sits above the hull and cannot bend it at all, and the error
shrinks like 1/N (the fastest of N delays) rather than 1/√N. What it cannot see is the constant
part of the delay (the minimum latency): that is the `latency_ns` argument when it is known, and
otherwise part of the camera↔tracker offset that `sync.temporal` estimates.

Counter events:

* **wrap** — with `modulus` (2**32 for the Aurora and V4L2 sequences) steps are taken modulo it,
  so 2**32 − 1 → 0 is one step forward;
* **duplicate** — the same counter again (a BX poll faster than the frame rate returns the same
  frame): kept out of the fit (its receipt is later than the first), mapped like the first;
* **late** — a receipt more than `late_ns` after the line: kept out of the fit and the jitter
  statistics, still mapped by its counter (so its filtered time is right);
* **reset** — the counter steps backwards, or a receipt comes *before* the line by more than
  `reset_tolerance_ns` once the segment spans `min_span_ns` (impossible unless the counter
  jumped; in a young segment it only means the first receipts were slow), or `confirm_reset`
  late samples come in a row (the counter restarted a little ahead): a new segment starts,
  anchored on the new samples, keeping the fitted slope (the oscillator did not change) until the
  new segment spans `min_span_ns` and fits its own.

Until a segment spans `min_span_ns` the slope is the previous segment's fit, or the nominal
period; the intercept is still the lower envelope. Outputs never go backwards: a filtered time
that would precede the previous one is clamped to it plus 1 ns and counted (`stats.clamped`;
a refit moves the line by micro-seconds, far less than a frame period, so this is rare).
"""

from __future__ import annotations

import enum
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sync.errors import ClockUsageError


class ClockEvent(enum.Enum):
    """What one sample did to its clock model."""

    FIRST = "first"  # the first sample ever: the model is anchored on it
    FIT = "fit"  # a regular sample, added to the fit
    DUPLICATE = "duplicate"  # same counter as the previous sample
    LATE = "late"  # receipt far above the line: mapped, not fitted
    RESET = "reset"  # the counter restarted: this sample anchors a new segment


@dataclass(frozen=True, slots=True)
class ClockSample:
    """One sample through a clock model: raw and filtered times side by side.

    `t_ns`: filtered host time of the device event (the line at this counter, minus
    `latency_ns`). `t_receipt_ns`: the raw host receipt. `counter`: the device's raw counter;
    `counter_unwrapped`: the counter with wraps undone (within `segment`, which counts resets).
    `delay_ns`: receipt minus filtered time.
    """

    t_ns: int
    t_receipt_ns: int
    counter: int
    counter_unwrapped: int
    segment: int
    event: ClockEvent

    @property
    def delay_ns(self) -> int:
        return self.t_receipt_ns - self.t_ns


@dataclass(frozen=True)
class ClockStats:
    """A model's counters and figures. `lost`: counter ticks skipped within segments (frames
    the device made that never arrived: drops). `drift_ppm`: fitted period against the nominal one.
    `jitter_ns`: RMS of the receipt delays above the line over the recent window;
    `delay_p50_ns`, `delay_p95_ns`: their median and 95th percentile (late samples excluded)."""

    samples: int
    fitted: int
    duplicates: int
    late: int
    resets: int
    wraps: int
    clamped: int
    lost: int
    period_ns: float
    drift_ppm: float
    jitter_ns: float
    delay_p50_ns: float
    delay_p95_ns: float


def lower_envelope_fit(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """The line ``y ≈ slope·x + intercept`` below every point minimising the sum of residuals.

    `x` strictly increasing (N ≥ 2). Returns (slope, intercept): the lower convex hull's edge
    that spans ``mean(x)`` (the LP solution, see the module docstring).

    >>> lower_envelope_fit(np.array([0.0, 1.0, 2.0, 3.0]), np.array([0.0, 5.0, 2.0, 3.0]))
    (1.0, 0.0)
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    if x.ndim != 1 or x.shape != y.shape or len(x) < 2:
        raise ClockUsageError(
            f"lower_envelope_fit needs two equal 1-D arrays of ≥ 2, got {x.shape}"
        )
    if np.any(np.diff(x) <= 0):
        raise ClockUsageError("lower_envelope_fit needs strictly increasing x")
    hull: list[int] = []
    for i in range(len(x)):
        while len(hull) >= 2 and _cross(x, y, hull[-2], hull[-1], i) <= 0:
            hull.pop()
        hull.append(i)
    slope, intercept = _edge_at(x, y, hull, float(x.mean()))
    return float(slope), float(intercept)


def _cross(x: Sequence[float], y: Sequence[float], o: int, a: int, b: int) -> float:
    return (x[a] - x[o]) * (y[b] - y[o]) - (y[a] - y[o]) * (x[b] - x[o])


def _edge_at(
    x: Sequence[float], y: Sequence[float], hull: Sequence[int], x_mean: float
) -> tuple[float, float]:
    j = 0
    while j < len(hull) - 2 and x[hull[j + 1]] <= x_mean:
        j += 1
    a, b = hull[j], hull[j + 1]
    slope = (y[b] - y[a]) / (x[b] - x[a])
    return slope, y[a] - slope * x[a]


class ClockModel:
    """Maps one device counter to host time (see the module docstring).

    `nominal_period_ns`: host ns per counter tick as specified (25e6 for an Aurora at 40 Hz,
    1.0 for a device timestamp in ns). `modulus`: the counter's wrap (None: it never wraps).
    `window`: fitted samples kept (memory is O(window)). `min_span_ns`: the span a segment needs
    before its own slope is trusted. `latency_ns`: a known fixed transport latency, subtracted.
    `late_ns`: delay above the line beyond which a sample is late. `reset_tolerance_ns`: how far
    *before* the line a receipt may come before the counter is declared reset (plus 200 ppm of
    the time since the previous sample). `max_drift_ppm`: a fitted slope further than this from
    the nominal one is not believed (the prior is kept).

    >>> clock = ClockModel(25_000_000, modulus=2**32)
    >>> [clock.update(f, 1_000_000_000 + 25_000_000 * i + d).t_ns - 1_000_000_000
    ...  for i, (f, d) in enumerate([(7, 0), (8, 2_000_000), (9, 0)])]
    [0, 25000000, 50000000]
    """

    def __init__(
        self,
        nominal_period_ns: float,
        *,
        modulus: int | None = None,
        window: int = 400,
        min_span_ns: int = 2_000_000_000,
        latency_ns: int = 0,
        late_ns: int = 100_000_000,
        reset_tolerance_ns: int = 5_000_000,
        confirm_reset: int = 5,
        max_drift_ppm: float = 2000.0,
        name: str = "clock",
    ) -> None:
        if not nominal_period_ns > 0:
            raise ClockUsageError(f"{name}: nominal_period_ns must be > 0, got {nominal_period_ns}")
        if modulus is not None and int(modulus) < 4:
            raise ClockUsageError(f"{name}: modulus must be ≥ 4 or None, got {modulus}")
        if int(window) < 2:
            raise ClockUsageError(f"{name}: window must be ≥ 2, got {window}")
        if int(confirm_reset) < 1:
            raise ClockUsageError(f"{name}: confirm_reset must be ≥ 1, got {confirm_reset}")
        for key, value in (("min_span_ns", min_span_ns), ("late_ns", late_ns),
                           ("reset_tolerance_ns", reset_tolerance_ns)):  # fmt: skip
            if value < 0:
                raise ClockUsageError(f"{name}: {key} must be ≥ 0, got {value}")
        self.name = name
        self.nominal_period_ns = float(nominal_period_ns)
        self.modulus = None if modulus is None else int(modulus)
        self.window = int(window)
        self.min_span = float(min_span_ns) / self.nominal_period_ns  # in counter ticks
        self.latency_ns = int(latency_ns)
        self.late_ns = float(late_ns)
        self.reset_tolerance_ns = float(reset_tolerance_ns)
        self.confirm_reset = int(confirm_reset)
        self.max_drift_ppm = float(max_drift_ppm)

        self._prior_slope = self.nominal_period_ns
        self._segment = -1
        self._last_raw = 0
        self._last_unwrapped = 0
        self._last_receipt = 0
        self._last_t: int | None = None
        self._late_run: list[tuple[int, int]] = []
        self._delays: deque[float] = deque(maxlen=self.window)
        self._counts = dict.fromkeys(
            ("samples", "fitted", "duplicates", "late", "resets", "wraps", "clamped", "lost"), 0
        )
        self._reset_points()

    # -- public ---------------------------------------------------------------------------
    def update(self, counter: int, t_receipt_ns: int) -> ClockSample:
        """Add one sample (in arrival order) and return its filtered time."""
        counter, t_receipt_ns = int(counter), int(t_receipt_ns)
        if counter < 0 or (self.modulus is not None and counter >= self.modulus):
            raise ClockUsageError(f"{self.name}: counter {counter} outside [0, {self.modulus})")
        self._counts["samples"] += 1
        if self._segment < 0:
            return self._start_segment([(counter, t_receipt_ns)], ClockEvent.FIRST)
        step = self._step(counter)
        if step == 0:
            self._counts["duplicates"] += 1
            return self._emit(counter, self._last_unwrapped, t_receipt_ns, ClockEvent.DUPLICATE)
        if step < 0:
            return self._start_segment([(counter, t_receipt_ns)], ClockEvent.RESET)
        unwrapped = self._last_unwrapped + step
        excess = (t_receipt_ns - self._y0) - self._line(unwrapped - self._x0)
        gap_ns = t_receipt_ns - self._last_receipt
        established = self._span() >= self.min_span
        if established and excess < -(self.reset_tolerance_ns + 2e-4 * abs(gap_ns)):
            return self._start_segment([(counter, t_receipt_ns)], ClockEvent.RESET)
        if excess > self.late_ns:
            self._late_run.append((counter, t_receipt_ns))
            if len(self._late_run) >= self.confirm_reset:
                run, self._late_run = self._late_run, []
                return self._start_segment(run, ClockEvent.RESET)
            self._counts["late"] += 1
            self._advance(counter, unwrapped, t_receipt_ns)
            return self._emit(counter, unwrapped, t_receipt_ns, ClockEvent.LATE)
        self._late_run.clear()
        self._advance(counter, unwrapped, t_receipt_ns)
        self._add_point(float(unwrapped - self._x0), float(t_receipt_ns - self._y0))
        self._refit()
        self._delays.append(max(0.0, (t_receipt_ns - self._y0) - self._line(unwrapped - self._x0)))
        self._counts["fitted"] += 1
        return self._emit(counter, unwrapped, t_receipt_ns, ClockEvent.FIT)

    def host_ns(self, counter_unwrapped: int) -> int:
        """Host time (ns, latency subtracted) of a counter value of the current segment."""
        if self._segment < 0:
            raise ClockUsageError(f"{self.name}: host_ns() before the first sample")
        return self._y0 + round(self._line(int(counter_unwrapped) - self._x0)) - self.latency_ns

    @property
    def period_ns(self) -> float:
        """The fitted (or prior) host ns per counter tick."""
        return self._slope

    @property
    def stats(self) -> ClockStats:
        delays = np.fromiter(self._delays, float) if self._delays else np.zeros(1)
        return ClockStats(
            **self._counts,
            period_ns=self._slope,
            drift_ppm=(self._slope / self.nominal_period_ns - 1.0) * 1e6,
            jitter_ns=float(np.sqrt(np.mean(delays**2))),
            delay_p50_ns=float(np.percentile(delays, 50)),
            delay_p95_ns=float(np.percentile(delays, 95)),
        )

    # -- counter bookkeeping --------------------------------------------------------------
    def _step(self, counter: int) -> int:
        step = counter - self._last_raw
        if self.modulus is not None:
            step %= self.modulus
            if step >= self.modulus // 2:
                step -= self.modulus
        return step

    def _advance(self, counter: int, unwrapped: int, t_receipt_ns: int) -> None:
        self._counts["lost"] += max(0, unwrapped - self._last_unwrapped - 1)
        if self.modulus is not None and counter < self._last_raw:
            self._counts["wraps"] += 1
        self._last_raw, self._last_unwrapped, self._last_receipt = counter, unwrapped, t_receipt_ns

    def _start_segment(self, run: list[tuple[int, int]], event: ClockEvent) -> ClockSample:
        if event is ClockEvent.RESET:
            self._counts["resets"] += 1
        self._segment += 1
        self._reset_points()
        first_counter, first_receipt = run[0]
        self._x0, self._y0 = first_counter, first_receipt
        self._last_raw = self._last_unwrapped = first_counter
        self._last_receipt = first_receipt
        self._add_point(0.0, 0.0)
        self._counts["fitted"] += 1
        for counter, receipt in run[1:]:
            step = self._step(counter)
            if step <= 0:
                continue
            unwrapped = self._last_unwrapped + step
            self._advance(counter, unwrapped, receipt)
            self._add_point(float(unwrapped - self._x0), float(receipt - self._y0))
            self._counts["fitted"] += 1
        self._refit()
        return self._emit(run[-1][0], self._last_unwrapped, run[-1][1], event)

    def _emit(
        self, counter: int, unwrapped: int, t_receipt_ns: int, event: ClockEvent
    ) -> ClockSample:
        t_ns = self.host_ns(unwrapped)
        if self._last_t is not None:
            if event is ClockEvent.DUPLICATE:
                t_ns = max(t_ns, self._last_t)
            elif t_ns <= self._last_t:
                t_ns = self._last_t + 1
                self._counts["clamped"] += 1
        self._last_t = t_ns
        return ClockSample(t_ns, t_receipt_ns, counter, unwrapped, self._segment, event)

    # -- the fit --------------------------------------------------------------------------
    def _reset_points(self) -> None:
        # The window is a queue of blocks of `_BLOCK` points; a full block keeps only its lower
        # hull's vertices (a few), the block being filled keeps its hull incrementally. The
        # window's hull is the hull of those vertices: ~window/_BLOCK·5 points per refit instead
        # of the whole window, and eviction drops a whole block.
        self._blocks: deque[tuple[list[float], list[float], float, int]] = deque()
        self._block_sum_x = 0.0  # over the full blocks
        self._block_count = 0
        self._cur_x: list[float] = []
        self._cur_y: list[float] = []
        self._cur_hull: list[int] = []
        self._blocks_hull: tuple[list[float], list[float]] | None = None
        self._x0 = 0
        self._y0 = 0
        self._slope = self._prior_slope
        self._ref_x = 0.0
        self._ref_y = 0.0

    def _line(self, x: float) -> float:
        return self._ref_y + self._slope * (x - self._ref_x)

    def _add_point(self, x: float, y: float) -> None:
        xs, ys, hull = self._cur_x, self._cur_y, self._cur_hull
        xs.append(x)
        ys.append(y)
        i = len(xs) - 1
        while len(hull) >= 2 and _cross(xs, ys, hull[-2], hull[-1], i) <= 0:
            hull.pop()
        hull.append(i)
        if len(xs) >= _BLOCK:
            block = ([xs[h] for h in hull], [ys[h] for h in hull], sum(xs), len(xs))
            self._blocks.append(block)
            self._block_sum_x += block[2]
            self._block_count += block[3]
            self._cur_x, self._cur_y, self._cur_hull = [], [], []
            self._blocks_hull = None
        while self._blocks and self._block_count - self._blocks[0][3] >= self.window:
            old = self._blocks.popleft()
            self._block_sum_x -= old[2]
            self._block_count -= old[3]
            self._blocks_hull = None

    def _span(self) -> float:
        """Counter ticks from the window's first point to its last."""
        first = self._blocks[0][0][0] if self._blocks else self._cur_x[0]
        last = self._cur_x[-1] if self._cur_x else self._blocks[-1][0][-1]
        return last - first

    def _window_hull(self) -> tuple[list[float], list[float], float]:
        """The window's lower-hull vertices (x, y) and its mean x."""
        if self._blocks_hull is None:  # the full blocks' hull changes once per block
            bx: list[float] = []
            by: list[float] = []
            for block_x, block_y, _, _ in self._blocks:
                bx.extend(block_x)
                by.extend(block_y)
            self._blocks_hull = _chain(bx, by, [], [])
        hx, hy = self._blocks_hull
        hx, hy = _chain(
            [self._cur_x[h] for h in self._cur_hull],
            [self._cur_y[h] for h in self._cur_hull],
            list(hx),
            list(hy),
        )
        mean = (self._block_sum_x + sum(self._cur_x)) / (self._block_count + len(self._cur_x))
        return hx, hy, mean

    def _refit(self) -> None:
        hx, hy, mean = self._window_hull()
        span = hx[-1] - hx[0]
        slope = self._prior_slope
        ref = None
        if len(hx) >= 2 and span >= self.min_span:
            j = 0
            while j < len(hx) - 2 and hx[j + 1] <= mean:
                j += 1
            candidate = (hy[j + 1] - hy[j]) / (hx[j + 1] - hx[j])
            if abs(candidate / self.nominal_period_ns - 1.0) * 1e6 <= self.max_drift_ppm:
                slope, ref = candidate, j  # the vertex the LP line rests on
                self._prior_slope = slope
        self._slope = slope
        if ref is None:  # the lowest vertex under the prior slope
            ref = min(range(len(hx)), key=lambda i: hy[i] - slope * hx[i])
        self._ref_x, self._ref_y = hx[ref], hy[ref]


_BLOCK = 16


def _chain(
    xs: list[float], ys: list[float], hx: list[float], hy: list[float]
) -> tuple[list[float], list[float]]:
    """Extend the lower hull (hx, hy) by points (xs, ys) to its right, x increasing (monotone
    chain); returns the hull, modified in place."""
    for x, y in zip(xs, ys, strict=True):
        while len(hx) >= 2 and (
            (hx[-1] - hx[-2]) * (y - hy[-2]) - (hy[-1] - hy[-2]) * (x - hx[-2]) <= 0
        ):
            hx.pop()
            hy.pop()
        hx.append(x)
        hy.append(y)
    return hx, hy


def ndi_clock(**kwargs: object) -> ClockModel:
    """A clock model for an Aurora's frame number: 40 Hz, u32."""
    kwargs.setdefault("name", "ndi")
    return ClockModel(25_000_000, modulus=1 << 32, **kwargs)  # type: ignore[arg-type]


def camera_clock(period_ns: float = 40_000_000, **kwargs: object) -> ClockModel:
    """A clock model for a V4L2 sequence number (u32) at `period_ns` (25 fps by default)."""
    kwargs.setdefault("name", "camera")
    return ClockModel(period_ns, modulus=1 << 32, **kwargs)  # type: ignore[arg-type]


def filter_timestamps(
    counters: np.ndarray, t_receipt_ns: np.ndarray, model: ClockModel
) -> np.ndarray:
    """Run `model` over arrays of counters and receipts (arrival order); filtered times (int64).

    The same as feeding the samples one by one, so the result does not depend on how a
    stream is cut into chunks."""
    counters = np.asarray(counters)
    t_receipt_ns = np.asarray(t_receipt_ns)
    if counters.shape != t_receipt_ns.shape or counters.ndim != 1:
        raise ClockUsageError(
            f"counters {counters.shape} and t_receipt_ns {t_receipt_ns.shape} must be equal 1-D"
        )
    out = np.empty(len(counters), dtype=np.int64)
    update = model.update
    for i, (c, t) in enumerate(zip(counters.tolist(), t_receipt_ns.tolist(), strict=True)):
        out[i] = update(c, t).t_ns
    return out


def refit_offline(counters: np.ndarray, t_receipt_ns: np.ndarray, model: ClockModel) -> np.ndarray:
    """Filtered times for a whole recording at once (int64): `model` finds the segments, the
    unwrapped counters and which samples are fit (not late, not duplicates); then each segment
    gets one lower-envelope line over all of its fitted samples, and every sample is mapped by
    it (minus ``model.latency_ns``).

    Offline only (it looks ahead): a constant drift is then fitted over the whole segment, so
    the first seconds — where a causal model still leans on its prior — are as good as the
    rest. The result stays strictly increasing within a segment."""
    counters = np.asarray(counters)
    t_receipt_ns = np.asarray(t_receipt_ns, dtype=np.int64)
    if counters.shape != t_receipt_ns.shape or counters.ndim != 1:
        raise ClockUsageError(
            f"counters {counters.shape} and t_receipt_ns {t_receipt_ns.shape} must be equal 1-D"
        )
    n = len(counters)
    segment = np.empty(n, np.int64)
    unwrapped = np.empty(n, np.int64)
    fitted = np.zeros(n, bool)
    causal = np.empty(n, np.int64)
    for i, (c, t) in enumerate(zip(counters.tolist(), t_receipt_ns.tolist(), strict=True)):
        sample = model.update(c, t)
        segment[i], unwrapped[i], causal[i] = sample.segment, sample.counter_unwrapped, sample.t_ns
        fitted[i] = sample.event in (ClockEvent.FIT, ClockEvent.FIRST, ClockEvent.RESET)
    out = causal.copy()
    for seg in np.unique(segment):
        rows = segment == seg
        fit = rows & fitted
        x, first = np.unique(unwrapped[fit], return_index=True)
        if len(x) < 2:
            continue
        y = t_receipt_ns[fit][first]
        x0, y0 = int(x[0]), int(y[0])
        slope, intercept = lower_envelope_fit((x - x0).astype(float), (y - y0).astype(float))
        line = y0 + np.round(intercept + slope * (unwrapped[rows] - x0)).astype(np.int64)
        out[rows] = line - model.latency_ns
    return out


__all__ = [
    "ClockEvent",
    "ClockModel",
    "ClockSample",
    "ClockStats",
    "ClockUsageError",
    "camera_clock",
    "filter_timestamps",
    "lower_envelope_fit",
    "ndi_clock",
    "refit_offline",
]
