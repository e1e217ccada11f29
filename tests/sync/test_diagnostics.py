"""The diagnostics report (rates, drops, pairing, refusals) against synthetic truth, the PNG,
and the offline clock refit."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from hw.endoscope.source import StereoFrame
from sync.clock import filter_timestamps, ndi_clock, refit_offline
from sync.diagnostics import plot_diagnostics, residuals, sync_report
from sync.synchronizer import Synchronizer, merge_by_arrival
from sync.synthetic import counter_stream, fast_sweep, stereo_frames, tool_samples
from sync.temporal import estimate_offset, linear_speed

T0 = 1_000_000_000_000


def _run(seconds: float = 40.0):
    trk = counter_stream(int(seconds * 40), 25e6, t0_ns=T0, drift_ppm=50, jitter_ns=3e6,
                         drop_probability=0.05, late_probability=0.01,
                         counter_start=2**32 - 300, seed=1)  # fmt: skip
    cam = counter_stream(int(seconds * 25), 40e6, t0_ns=T0 + 7_000_000, latency_ns=30_000_000,
                         jitter_ns=2e6, drop_probability=0.03, seed=2)  # fmt: skip
    sync = Synchronizer(offset_ns=-30_000_000)
    out = []
    for event in merge_by_arrival(tool_samples(trk, fast_sweep()), stereo_frames(cam)):
        out.extend(
            sync.on_frame(event) if isinstance(event, StereoFrame) else sync.on_sample(event)
        )
    out.extend(sync.flush())
    return trk, cam, sync, out


def test_report_counts_what_happened() -> None:
    trk, cam, sync, out = _run()
    report = sync_report(sync)
    assert report.tracker.drops == int(trk.tick[-1] - trk.tick[0] + 1 - len(trk))
    assert report.camera.drops == int(cam.tick[-1] - cam.tick[0] + 1 - len(cam))
    assert report.tracker.wraps == 1 and report.tracker.resets == 0
    assert report.tracker.device_rate_hz == pytest.approx(40.0 / (1 + 50e-6), rel=1e-4)
    assert report.tracker.delivered_rate_hz == pytest.approx(
        report.tracker.device_rate_hz * len(trk) / (trk.tick[-1] - trk.tick[0] + 1), rel=1e-6
    )
    assert 0.5 < report.tracker.jitter_ms < 10.0 and report.tracker.delay_p95_ms < 3.0
    assert report.emitted == len(out) == len(cam)
    assert report.paired == sum(o.T_world_sensor is not None for o in out)
    assert report.pairing_rate == pytest.approx(report.paired / report.emitted)
    assert sum(report.refused.values()) == report.emitted - report.paired
    d = report.as_dict()
    assert d["tracker"]["drops"] == report.tracker.drops and "refused" in d


def test_plot_writes_a_readable_png(tmp_path: Path) -> None:
    trk, cam, _sync, out = _run(20.0)
    t_filtered = filter_timestamps(trk.counter, trk.t_receipt_ns, ndi_clock())
    streams = [
        residuals("tracker", trk.t_receipt_ns, t_filtered, trk.t_true_ns, t_origin_ns=T0),
        residuals(
            "camera",
            cam.t_receipt_ns,
            np.array([o.t_ns + 30_000_000 for o in out]),
            cam.t_true_ns + 30_000_000,
            t_origin_ns=T0,
        ),
    ]
    motion = fast_sweep()
    t = np.arange(0, 20_000_000_000, 25_000_000)
    tt, st = linear_speed(t, motion.poses_at(t / 1e9))
    tc, sc = linear_speed(t[::2] - 12_000_000, motion.poses_at(t[::2] / 1e9))
    est = estimate_offset(tc, sc, tt, st)
    path = plot_diagnostics(tmp_path / "d.png", streams, est, true_offset_ns=12e6, title="t")
    image = cv2.imread(str(path))
    assert image.shape == (40 + 3 * 300, 1400, 3)
    assert (image < 250).mean() > 0.02  # something was drawn
    with pytest.raises(ValueError, match="tracker"):
        residuals("tracker", trk.t_receipt_ns, t_filtered[:-1])


def test_offline_refit_beats_the_causal_model_at_the_start() -> None:
    trk = counter_stream(800, 25e6, t0_ns=T0, drift_ppm=80, jitter_ns=3e6,
                         drop_probability=0.05, late_probability=0.01, seed=4)  # fmt: skip
    causal = filter_timestamps(trk.counter, trk.t_receipt_ns, ndi_clock())
    offline = refit_offline(trk.counter, trk.t_receipt_ns, ndi_clock())
    first = slice(0, 80)  # the first 2 s: the causal model still leans on its prior
    err_c = np.abs(causal - trk.t_true_ns)[first].max()
    err_o = np.abs(offline - trk.t_true_ns)[first].max()
    assert err_o < 0.2e6 and err_o < err_c
    assert np.all(np.diff(offline) > 0)
