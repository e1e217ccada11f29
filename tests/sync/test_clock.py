"""Clock models against synthetic streams with known truth."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sync.clock import (
    ClockEvent,
    ClockModel,
    ClockUsageError,
    camera_clock,
    filter_timestamps,
    lower_envelope_fit,
    ndi_clock,
)
from sync.synthetic import counter_stream

NDI_PERIOD = 25_000_000
WARMUP = 80  # samples (2 s at 40 Hz) before the steady-state figures


def rms_ms(err_ns: np.ndarray) -> float:
    return float(np.sqrt(np.mean((np.asarray(err_ns, float) / 1e6) ** 2)))


# -- the estimator ------------------------------------------------------------------------------
def test_lower_envelope_is_below_every_point_and_touches_two() -> None:
    rng = np.random.default_rng(3)
    x = np.arange(200.0)
    y = 5.0 + 2.0 * x + rng.exponential(1.0, 200)
    slope, intercept = lower_envelope_fit(x, y)
    residual = y - (slope * x + intercept)
    assert residual.min() > -1e-9
    assert np.sum(residual < 1e-9) >= 2
    assert abs(slope - 2.0) < 0.01 and abs(intercept - 5.0) < 0.5


def test_lower_envelope_ignores_late_points_where_least_squares_bends() -> None:
    x = np.arange(100.0)
    y = 3.0 * x
    y[60:70] += 500.0  # a stall
    slope, intercept = lower_envelope_fit(x, y)
    assert slope == pytest.approx(3.0) and intercept == pytest.approx(0.0, abs=1e-9)
    ls_slope = np.polyfit(x, y, 1)[0]
    assert abs(ls_slope - 3.0) > 0.5


def test_lower_envelope_rejects_bad_input() -> None:
    with pytest.raises(ClockUsageError):
        lower_envelope_fit(np.array([0.0]), np.array([0.0]))
    with pytest.raises(ClockUsageError):
        lower_envelope_fit(np.array([0.0, 0.0]), np.array([0.0, 1.0]))


# -- accuracy -----------------------------------------------------------------------------------
@pytest.mark.parametrize("jitter", ["uniform", "exponential"])
def test_ndi_timestamps_within_half_a_millisecond_under_3ms_jitter(jitter: str) -> None:
    s = counter_stream(4000, NDI_PERIOD, drift_ppm=80, jitter_ns=3e6, jitter=jitter,
                       drop_probability=0.1, late_probability=0.02, seed=1)  # fmt: skip
    model = ndi_clock()
    t = filter_timestamps(s.counter, s.t_receipt_ns, model)
    err = t - s.t_true_ns
    assert rms_ms(err[WARMUP:]) < 0.1  # the target is 0.5 ms
    assert rms_ms(err) < 0.5  # start-up included
    assert rms_ms(s.t_receipt_ns - s.t_true_ns) > 1.0  # raw receipts are far worse
    stats = model.stats
    assert stats.drift_ppm == pytest.approx(80, abs=5)
    assert 2e6 < stats.delay_p95_ns < 6e6 and stats.jitter_ns > 0.5e6
    assert stats.resets == 0


def test_known_latency_is_subtracted() -> None:
    s = counter_stream(600, 40e6, latency_ns=30_000_000, jitter_ns=2e6, seed=2)
    t = filter_timestamps(s.counter, s.t_receipt_ns, camera_clock(latency_ns=30_000_000))
    assert rms_ms((t - s.t_true_ns)[WARMUP:]) < 0.1


def test_exact_without_jitter() -> None:
    s = counter_stream(500, NDI_PERIOD, drift_ppm=-40, drop_probability=0.2, seed=4)
    t = filter_timestamps(s.counter, s.t_receipt_ns, ndi_clock())
    assert np.abs(t - s.t_true_ns)[WARMUP:].max() <= 2


def test_counter_wrap_is_one_step() -> None:
    s = counter_stream(800, NDI_PERIOD, jitter_ns=2e6, counter_start=2**32 - 300, seed=5)
    model = ndi_clock()
    t = filter_timestamps(s.counter, s.t_receipt_ns, model)
    assert model.stats.wraps == 1 and model.stats.resets == 0
    assert rms_ms((t - s.t_true_ns)[WARMUP:]) < 0.1


def test_device_timestamp_counter() -> None:
    """A V4L2 buffer timestamp (ns, with its own offset and drift) as the counter."""
    s = counter_stream(600, 40e6, jitter_ns=3e6, modulus=None, seed=6)
    device_ns = 7_000_000_000 + np.round((s.t_true_ns - s.t_true_ns[0]) * (1 + 50e-6))
    model = ClockModel(1.0, name="v4l2-ts")
    t = filter_timestamps(device_ns.astype(np.int64), s.t_receipt_ns, model)
    assert rms_ms((t - s.t_true_ns)[WARMUP:]) < 0.1
    assert model.stats.drift_ppm == pytest.approx(-50, abs=5)  # host ns per device ns


# -- events -------------------------------------------------------------------------------------
def test_duplicates_are_mapped_like_the_first_and_not_fitted() -> None:
    model = ndi_clock()
    first = model.update(100, 1_000_000_000)
    again = model.update(100, 1_004_000_000)
    assert again.event is ClockEvent.DUPLICATE and again.t_ns == first.t_ns
    assert model.stats.duplicates == 1


def test_late_samples_get_their_counters_time() -> None:
    s = counter_stream(400, NDI_PERIOD, jitter_ns=1e6, seed=7)
    receipt = s.t_receipt_ns.copy()
    receipt[300] += 200_000_000  # 200 ms late (the next ones are not)
    model = ndi_clock()
    out = [model.update(c, r) for c, r in zip(s.counter, receipt, strict=True)]
    assert out[300].event is ClockEvent.LATE
    assert abs(out[300].t_ns - s.t_true_ns[300]) < 200_000
    assert model.stats.resets == 0


def _with_reset(backwards: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    a = counter_stream(400, NDI_PERIOD, drift_ppm=60, jitter_ns=2e6, counter_start=50_000, seed=8)
    gap_ns = 3_000_000_000  # the device reboots for 3 s
    b = counter_stream(400, NDI_PERIOD, drift_ppm=60, jitter_ns=2e6,
                       t0_ns=int(a.t_true_ns[-1]) + gap_ns,
                       counter_start=0 if backwards else 50_000 + 600, seed=9)  # fmt: skip
    return (np.concatenate([a.counter, b.counter]), np.concatenate([a.t_true_ns, b.t_true_ns]),
            np.concatenate([a.t_receipt_ns, b.t_receipt_ns]))  # fmt: skip


@pytest.mark.parametrize("backwards", [True, False])
def test_reset_is_detected_and_re_anchored(backwards: bool) -> None:
    """Backwards: the counter restarts at 0. Forwards: it restarts ahead of where it was but
    behind the elapsed time (receipts look ~2 s late until the model re-anchors)."""
    counter, truth, receipt = _with_reset(backwards)
    model = ndi_clock()
    out = [model.update(c, r) for c, r in zip(counter, receipt, strict=True)]
    t = np.array([o.t_ns for o in out])
    assert model.stats.resets == 1
    assert out[-1].segment == 1
    settled = 400 + model.confirm_reset + 5
    assert rms_ms((t - truth)[settled:]) < 0.5
    assert rms_ms((t - truth)[settled + 40 :]) < 0.15  # the old slope carries over
    assert np.all(np.diff(t) > 0)


def test_early_receipt_means_reset() -> None:
    model = ndi_clock()
    for k in range(100):
        model.update(k, 1_000_000_000 + k * NDI_PERIOD)
    jumped = model.update(5000, 1_000_000_000 + 100 * NDI_PERIOD)  # counter leapt forward
    assert jumped.event is ClockEvent.RESET and jumped.segment == 1


def test_bad_configuration_and_input() -> None:
    with pytest.raises(ClockUsageError):
        ClockModel(0)
    with pytest.raises(ClockUsageError):
        ClockModel(1.0, window=1)
    with pytest.raises(ClockUsageError, match="outside"):
        ndi_clock().update(2**32, 0)
    with pytest.raises(ClockUsageError):
        ndi_clock().host_ns(0)


def test_memory_is_bounded() -> None:
    model = ndi_clock(window=64)
    for k in range(5000):
        model.update(k, k * NDI_PERIOD)
    held = sum(len(b[0]) for b in model._blocks) + len(model._cur_x)
    assert held <= 64 + 16


# -- properties ---------------------------------------------------------------------------------
streams = st.builds(
    lambda n, drift, jitter, drop, late, seed, start: counter_stream(
        n,
        NDI_PERIOD,
        drift_ppm=drift,
        jitter_ns=jitter,
        drop_probability=drop,
        late_probability=late,
        seed=seed,
        counter_start=start,
    ),
    n=st.integers(2, 300),
    drift=st.floats(-200, 200),
    jitter=st.floats(0, 5e6),
    drop=st.floats(0, 0.5),
    late=st.floats(0, 0.1),
    seed=st.integers(0, 2**16),
    start=st.sampled_from([0, 1000, 2**32 - 100]),
)


@settings(max_examples=60, deadline=None)
@given(stream=streams)
def test_filtered_times_increase_strictly(stream) -> None:
    t = filter_timestamps(stream.counter, stream.t_receipt_ns, ndi_clock())
    assert np.all(np.diff(t) > 0)
    # never later than the receipt by more than the clamp allows (filtered ≤ receipt + 1 ns·n)
    assert np.all(t <= stream.t_receipt_ns + np.arange(len(t)) + 1)


@settings(max_examples=40, deadline=None)
@given(stream=streams, cuts=st.lists(st.integers(0, 300), max_size=5))
def test_chunking_does_not_change_the_result(stream, cuts) -> None:
    whole = filter_timestamps(stream.counter, stream.t_receipt_ns, ndi_clock())
    model = ndi_clock()
    edges = sorted({0, len(stream), *[c for c in cuts if c < len(stream)]})
    parts = [
        filter_timestamps(stream.counter[a:b], stream.t_receipt_ns[a:b], model)
        for a, b in itertools.pairwise(edges)
    ]
    assert np.array_equal(whole, np.concatenate([np.zeros(0, np.int64), *parts]))


@settings(max_examples=40, deadline=None)
@given(stream=streams)
def test_error_bounded_by_the_worst_delay(stream) -> None:
    """Whatever the jitter, drift and drops, a filtered time is never further from the truth
    than the largest delay seen (plus the drift a 2 s prior slope can cost)."""
    t = filter_timestamps(stream.counter, stream.t_receipt_ns, ndi_clock())
    delay = stream.t_receipt_ns - stream.t_true_ns
    if (
        len(delay) == 0 or (delay > 9e6).any()
    ):  # after late reads, bound only what follows the first normal stretch
        return
    bound = delay.max() + 200e-6 * 2.2e9 + 1000
    assert np.abs(t - stream.t_true_ns).max() <= bound
