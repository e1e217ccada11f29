"""The scoring of `arthromap sync check --sim`: a recorded run of both streams, with the rig's
truth, through the `Synchronizer`, scored against that truth. Pure maths on what was recorded
(no devices, no threads, no files); `sync.sim_runs` records the run from the simulated rig and
writes the plot.

Each device's timestamps: a sample's *filtered* time should be its true event time plus any
fixed latency the clock model is told of — for a frame, exposure + the camera's latency; for a
tracker sample, its measurement. What is left (`sync.diagnostics.error_stats`) has a *bias*, the
constant part of the receipt delay that no clock model can see (the lower envelope sits on the
fastest receipts, not on the events), and a spread about it.

The offsets, in ns on the host clock, with the sign of `Synchronizer.offset_ns`:

- *nominal*: tracker latency − camera latency (what the rig was built with);
- *used*: what the synchroniser was given (the nominal unless the caller says otherwise);
- *effective*: the offset at which each frame is paired with the pose of its own exposure
  instant: nominal + the tracker's timestamp error at the sample that shows that instant −
  the frame's timestamp error, averaged over the frames (`effective_offset_ns`). The biases
  are part of it, so this is what an estimate from the two streams' motion should find;
- *found*: that estimate (`sync.temporal.estimate_offset`, body velocity of the true camera
  poses at the frames' filtered times against the sensor's at the tracker's filtered times).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hw.endoscope.source import StereoFrame
from hw.ndi.sample import ToolSample
from sync.clock import filter_timestamps, ndi_clock
from sync.diagnostics import ErrorStats, Residuals, error_stats, residuals, sync_report
from sync.interpolate import Refusal, pose_error
from sync.synchronizer import Synchronizer, merge_by_arrival
from sync.temporal import OffsetEstimate, TemporalError, body_velocity, estimate_offset


@dataclass(frozen=True, eq=False)
class CheckRun:
    """Both streams as received, with the truth to score them (host clock, ns).

    `samples`: every tracker sample in arrival order, `t_measured_ns` (M,) the true measurement
    time of each; `handle`: the sensor's tool. `frames`: every frame in arrival order,
    `t_exposure_ns` (N,) each one's true exposure and `T_world_cam` (N, 4, 4) the true camera
    pose then. `T_sensor_cam`: the hand-eye truth; the latencies: from the event to the host
    (camera) and from the pose's instant to the measurement (tracker); `t0_ns`: the run's start.
    """

    samples: list[ToolSample]
    t_measured_ns: np.ndarray
    handle: int
    frames: list[StereoFrame]
    t_exposure_ns: np.ndarray
    T_world_cam: np.ndarray
    T_sensor_cam: np.ndarray
    camera_latency_ns: int
    tracker_latency_ns: int
    t0_ns: int

    @property
    def nominal_offset_ns(self) -> int:
        """Tracker latency − camera latency (ns)."""
        return self.tracker_latency_ns - self.camera_latency_ns


@dataclass(frozen=True, eq=False)
class CheckScore:
    """`figures`: JSON-ready (see `score_check`); for the plot: `streams` (tracker, camera
    residuals against truth), `estimate` (None when the run is too short or still) and
    `effective_offset_ns`."""

    figures: dict
    streams: list[Residuals]
    estimate: OffsetEstimate | None
    effective_offset_ns: float


def effective_offset_ns(
    nominal_offset_ns: int,
    tracker_latency_ns: int,
    t_exposure_ns: np.ndarray,
    camera_error_ns: np.ndarray,
    t_measured_ns: np.ndarray,
    tracker_error_ns: np.ndarray,
) -> float:
    """The effective offset (ns; see the module docstring). Frame k (exposed at
    `t_exposure_ns[k]`, filtered time off by `camera_error_ns[k]`) is shown by the tracker
    sample measured at ``t_exposure + tracker_latency_ns``; the tracker's filtered-time error
    there is interpolated between its samples (measured at `t_measured_ns`, off by
    `tracker_error_ns`). Frames outside the tracker's span are left out (ValueError: none left).
    """
    order = np.argsort(t_measured_ns, kind="stable")
    t_meas = np.asarray(t_measured_ns, np.int64)[order]
    trk_err = np.asarray(tracker_error_ns, float)[order]
    t_shown = np.asarray(t_exposure_ns, np.int64) + tracker_latency_ns
    inside = (t_shown >= t_meas[:1]) & (t_shown <= t_meas[-1:])
    if not inside.any():
        raise ValueError(f"none of {len(t_shown)} frames lies inside the span of "
                         f"{len(t_meas)} tracker samples")  # fmt: skip
    at_frames = np.interp(t_shown[inside], t_meas, trk_err)
    return float(nominal_offset_ns + np.mean(at_frames - np.asarray(camera_error_ns)[inside]))


def score_check(run: CheckRun, offset_ns: int | None = None) -> CheckScore:
    """Feed `run` to a `Synchronizer` with `offset_ns` (None: the nominal offset) in arrival
    order, and score it. Figures (ms unless named otherwise): counts, the pairing, per device
    the timestamp error RMS, bias and RMS about the bias (`camera_ts_*`: the frames' filtered
    times against exposure + camera latency; `tracker_ts_*`: the tracker samples' against their
    measurement, every sample, as the synchroniser's tracker clock filtered them), the raw
    receipts' error for scale, the *delay floor* (the smallest true receipt delay after the
    event: what no clock model can see, and where each bias comes from), the clock models'
    jitter and drift, the offsets (`offset_ms_*`: nominal, used, effective, found with its
    uncertainty; `offset_err_ms` = found − effective; None when no estimate), the pose error
    of paired frames, and the `sync_report`."""
    if not run.frames or not run.samples:
        raise ValueError(f"sync check: {len(run.frames)} frames and {len(run.samples)} tracker "
                         "samples: nothing to score")  # fmt: skip
    used = run.nominal_offset_ns if offset_ns is None else int(offset_ns)
    sync = Synchronizer(handle=run.handle, offset_ns=used)
    out = []
    for event in merge_by_arrival(run.samples, run.frames):
        if isinstance(event, StereoFrame):
            out.extend(sync.on_frame(event))
        else:
            out.extend(sync.on_sample(event))
    out.extend(sync.flush())

    index = {f.sequence: i for i, f in enumerate(run.frames)}
    k = np.array([index[o.frame.sequence] for o in out], np.int64)
    exposure = run.t_exposure_ns[k]
    cam_true = exposure + run.camera_latency_ns
    cam_receipt = np.array([o.frame.t_ns for o in out], np.int64)
    t_cam = np.array([o.clock.t_ns for o in out], np.int64)  # the frames' filtered times
    trk_receipt = np.array([s.t_ns for s in run.samples], np.int64)
    # the synchroniser's tracker clock is this model fed these samples in this order
    t_trk = filter_timestamps(np.array([s.frame for s in run.samples]), trk_receipt, ndi_clock())
    streams = [
        residuals("tracker", trk_receipt, t_trk, run.t_measured_ns, t_origin_ns=run.t0_ns),
        residuals("camera", cam_receipt, t_cam, cam_true, t_origin_ns=run.t0_ns),
    ]
    tracker_err, camera_err = (error_stats(s.error_ms) for s in streams)
    raw_err = error_stats((cam_receipt - cam_true) / 1e6)
    effective = effective_offset_ns(
        run.nominal_offset_ns, run.tracker_latency_ns, exposure, t_cam - cam_true,
        run.t_measured_ns, t_trk - run.t_measured_ns,
    )  # fmt: skip
    estimate = _estimate(run, t_cam, run.T_world_cam[k], t_trk)
    found = None if estimate is None else estimate.offset_ns
    ok = np.array([o.reason is Refusal.OK for o in out])
    figures = {
        "frames": len(run.frames),
        "tracker_samples": len(run.samples),
        "paired_fraction": round(float(ok.mean()), 4) if len(ok) else 0.0,
        "refused": sync.stats.refused,
        **_ts_figures("camera", camera_err),
        "camera_ts_raw_err_ms_rms": round(raw_err.rms_ms, 4),
        "camera_delay_floor_ms": round(float(np.min(cam_receipt - cam_true)) / 1e6, 4),
        **_ts_figures("tracker", tracker_err),
        "tracker_delay_floor_ms": round(float(np.min(trk_receipt - run.t_measured_ns)) / 1e6, 4),
        "camera_jitter_ms": round(sync.camera_clock.stats.jitter_ns / 1e6, 4),
        "tracker_jitter_ms": round(sync.tracker_clock.stats.jitter_ns / 1e6, 4),
        "camera_drift_ppm": round(sync.camera_clock.stats.drift_ppm, 2),
        "tracker_drift_ppm": round(sync.tracker_clock.stats.drift_ppm, 2),
        "offset_ms_nominal": run.nominal_offset_ns / 1e6,
        "offset_ms_used": used / 1e6,
        "offset_ms_effective": round(effective / 1e6, 4),
        "offset_ms_found": _ms(found),
        "offset_ms_uncertainty": _ms(None if estimate is None else estimate.uncertainty_ns),
        "offset_err_ms": _ms(None if found is None else found - effective),
    }
    if ok.any():
        est = np.stack([o.T_world_sensor for o, good in zip(out, ok, strict=True) if good])
        true = run.T_world_cam[k[ok]] @ np.linalg.inv(run.T_sensor_cam)
        trans, angle = pose_error(est, true)
        figures["pose_err_mm_rms"] = round(float(np.sqrt(np.mean(trans**2))), 4)
        figures["pose_err_deg_rms"] = round(float(np.degrees(np.sqrt(np.mean(angle**2)))), 4)
    figures["report"] = sync_report(sync).as_dict()
    return CheckScore(figures, streams, estimate, effective)


def _ms(t_ns: float | None) -> float | None:
    return None if t_ns is None else round(t_ns / 1e6, 4)


def _ts_figures(device: str, e: ErrorStats) -> dict:
    return {
        f"{device}_ts_err_ms_rms": round(e.rms_ms, 4),
        f"{device}_ts_bias_ms": round(e.bias_ms, 4),
        f"{device}_ts_err_ms_rms_debiased": round(e.rms_debiased_ms, 4),
    }


def _estimate(
    run: CheckRun, t_cam: np.ndarray, T_world_cam: np.ndarray, t_trk: np.ndarray
) -> OffsetEstimate | None:
    """The offset from the true camera poses at the frames' filtered times `t_cam` against the
    sensor's poses at the tracker's filtered times `t_trk` (None: too short, or no motion)."""
    sensor = [i for i, s in enumerate(run.samples) if s.handle == run.handle and s.valid]
    if len(sensor) < 2:
        return None
    poses = np.stack([run.samples[i].T_world_sensor for i in sensor])
    order = np.argsort(t_cam, kind="stable")
    try:
        tc, sc = body_velocity(t_cam[order], T_world_cam[order])
        tt, st = body_velocity(t_trk[sensor], poses)
        # camera samples whose ±100 ms lags all stay inside the tracker's span: no edge effects
        inside = (tc > tt[0] + 100e6) & (tc < tt[-1] - 100e6)
        return estimate_offset(tc[inside], sc[inside], tt, st, max_offset_ns=100e6, chunks=4)
    except TemporalError:
        return None


__all__ = ["CheckRun", "CheckScore", "effective_offset_ns", "score_check"]
