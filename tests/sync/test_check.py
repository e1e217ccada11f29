"""`sync check`'s figures against truth: each device's timestamp error (RMS, bias, RMS about
the bias) and the effective offset — on synthetic streams with known receipt-delay floors, and
(slow) on the simulated rig through the real tracker driver."""

from __future__ import annotations

import numpy as np
import pytest

from sync.check import CheckRun, score_check
from sync.clock import filter_timestamps, ndi_clock
from sync.sim_runs import record_check_run
from sync.synthetic import counter_stream, fast_sweep, stereo_frames, tool_samples

T0 = 1_000_000_000_000
CAM_LATENCY, TRK_LATENCY = 30_000_000, 15_000_000
CAM_FLOOR, TRK_FLOOR = 500_000, 2_000_000  # receipt delay that no clock model can see


def _synthetic_run(seconds: float = 20.0, seed: int = 0) -> CheckRun:
    """A tracker measuring every 25 ms, received 2 ms + U(0, 3 ms) later, its poses 15 ms old;
    a camera exposing every 40 ms, received 30 ms + 0.5 ms + U(0, 1 ms) later; both drifting.
    The sensor is the camera (identity hand-eye), sweeping at ~60 mm/s."""
    motion = fast_sweep(60.0)
    trk = counter_stream(int(seconds * 40), 25e6, t0_ns=T0, drift_ppm=50, jitter_ns=3e6,
                         latency_ns=TRK_FLOOR, seed=seed)  # fmt: skip
    cam = counter_stream(int(seconds * 25), 40e6, t0_ns=T0 + 7_000_000, drift_ppm=-30,
                         jitter_ns=1e6, latency_ns=CAM_LATENCY + CAM_FLOOR,
                         seed=seed + 10)  # fmt: skip
    return CheckRun(
        samples=tool_samples(trk, motion, t_origin_ns=T0 + TRK_LATENCY),
        t_measured_ns=trk.t_true_ns,
        handle=10,
        frames=stereo_frames(cam),
        t_exposure_ns=cam.t_true_ns,
        T_world_cam=motion.poses_at((cam.t_true_ns - T0) / 1e9),
        T_sensor_cam=np.eye(4),
        camera_latency_ns=CAM_LATENCY,
        tracker_latency_ns=TRK_LATENCY,
        t0_ns=T0,
    )


def _consistent(f: dict, device: str) -> None:
    rms, bias = f[f"{device}_ts_err_ms_rms"], f[f"{device}_ts_bias_ms"]
    debiased = f[f"{device}_ts_err_ms_rms_debiased"]
    assert rms**2 == pytest.approx(bias**2 + debiased**2, abs=2e-3)


@pytest.mark.parametrize("seed", [0, 1])
def test_biases_are_the_receipt_floors_and_the_offset_absorbs_them(seed: int) -> None:
    run = _synthetic_run(seed=seed)
    score = score_check(run)
    f = score.figures
    assert f["tracker_delay_floor_ms"] == pytest.approx(TRK_FLOOR / 1e6, abs=0.01)
    assert f["camera_delay_floor_ms"] == pytest.approx(CAM_FLOOR / 1e6, abs=0.01)
    # the lower envelope rests on the fastest receipts: each bias is its floor, a little above
    assert 0 <= f["tracker_ts_bias_ms"] - TRK_FLOOR / 1e6 < 0.1
    assert 0 <= f["camera_ts_bias_ms"] - CAM_FLOOR / 1e6 < 0.05
    assert f["tracker_ts_err_ms_rms_debiased"] < 0.2 and f["camera_ts_err_ms_rms_debiased"] < 0.1
    _consistent(f, "tracker")
    _consistent(f, "camera")
    assert f["offset_ms_nominal"] == f["offset_ms_used"] == -15.0
    # effective = nominal + tracker bias − camera bias: −13.5 ms, not −15
    assert f["offset_ms_effective"] == pytest.approx(
        -15.0 + f["tracker_ts_bias_ms"] - f["camera_ts_bias_ms"], abs=0.02
    )
    assert abs(f["offset_err_ms"]) < 0.05 and f["offset_ms_uncertainty"] < 0.05
    # synchronised at the effective offset, frames get the pose of their exposure instant
    at_effective = score_check(run, round(score.effective_offset_ns)).figures
    assert at_effective["offset_ms_used"] == pytest.approx(f["offset_ms_effective"], abs=1e-3)
    assert at_effective["pose_err_mm_rms"] < 0.3 * f["pose_err_mm_rms"]
    assert at_effective["pose_err_mm_rms"] < 0.02


def test_scoring_needs_both_streams() -> None:
    run = _synthetic_run(seconds=2.0)
    empty = CheckRun([], run.t_measured_ns[:0], run.handle, run.frames, run.t_exposure_ns,
                     run.T_world_cam, run.T_sensor_cam, CAM_LATENCY, TRK_LATENCY, T0)  # fmt: skip
    with pytest.raises(ValueError, match="0 tracker samples"):
        score_check(empty)


@pytest.mark.slow
def test_tracker_figures_against_the_rig_truth() -> None:
    """The rig (Aurora sim in its own process, read by the real driver over a pty): the
    tracker's filtered times sit on the true receipt-delay floor — a pty round trip, never
    zero — and the offset estimate finds the nominal offset plus that floor, within 1 ms."""
    run = record_check_run(3.0)
    f = score_check(run).figures
    receipt = np.array([s.t_ns for s in run.samples], np.int64)
    delay_ms = (receipt - run.t_measured_ns) / 1e6
    floor = float(delay_ms.min())
    assert f["tracker_delay_floor_ms"] == pytest.approx(floor, abs=1e-3)
    assert 0.1 < floor < 5.0
    error_ms = (filter_timestamps(np.array([s.frame for s in run.samples]), receipt,
                                  ndi_clock()) - run.t_measured_ns) / 1e6  # fmt: skip
    assert f["tracker_ts_bias_ms"] == pytest.approx(float(error_ms.mean()), abs=1e-3)
    assert f["tracker_ts_err_ms_rms"] == pytest.approx(float(np.sqrt(np.mean(error_ms**2))),
                                                       abs=1e-3)  # fmt: skip
    _consistent(f, "tracker")
    # once the causal clock model has warmed up, the error is the floor, not the jitter: far
    # nearer the floor than the raw receipt delays are (0.1 against 2 ms on a quiet machine;
    # a loaded one raises both)
    settled = run.t_measured_ns > run.t0_ns + 1_000_000_000
    jitter = float(np.median(delay_ms[settled])) - floor
    assert abs(float(np.median(error_ms[settled])) - floor) < 0.5 * jitter
    assert float(np.median(error_ms[settled])) < float(np.median(delay_ms[settled])) - 1.0
    assert f["tracker_ts_bias_ms"] > floor - 0.3
    assert f["offset_ms_effective"] == pytest.approx(
        f["offset_ms_nominal"] + f["tracker_ts_bias_ms"] - f["camera_ts_bias_ms"], abs=0.5
    )
    assert f["offset_ms_effective"] > f["offset_ms_nominal"] + 0.1  # the floor shows
    assert abs(f["offset_err_ms"]) < 1.0
