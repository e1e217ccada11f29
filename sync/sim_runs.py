"""The simulated rig driven through the real drivers, for ``arthromap sync check --sim``,
``arthromap sync offset --sim`` and ``bench/sync.py --images``.

This is the one module of `sync` that drives devices: it opens the simulated rig
(`hw.sim.rig`), reads the simulated Aurora with the real driver (`hw.ndi.tracker.Tracker`, its
reader thread) and the camera through its `StereoSource`, and writes plots. Everything it
measures is handed, as arrays and recorded samples, to the pure maths of `sync.check` (the
synchroniser scored against truth) and `sync.offset` (the offset from images). The rule: only
the command layer (`sync.cli`, lazily), the bench and tests import this module; no module of
`sync` that does maths imports it, `hw.sim`, threads or clocks.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from hw.endoscope.errors import EndoscopeEndOfStream
from hw.ndi.sample import ToolSample
from hw.ndi.tracker import Tracker
from hw.sim.rig import RigConfig, SimulatedRig
from sync.check import CheckRun, CheckScore, score_check
from sync.clock import ndi_clock, refit_offline
from sync.diagnostics import plot_diagnostics, residuals
from sync.offset import Recording, RecordingTimes, estimate_recording_offset
from sync.temporal import OffsetEstimate


class _BlankEye:
    def __init__(self) -> None:
        self.bgr = np.zeros((8, 8, 3), np.uint8)
        self.depth_mm = np.zeros((8, 8), np.float32)
        self.labels = np.zeros((8, 8), np.uint8)


class _BlankPair:
    def __init__(self) -> None:
        self.left = _BlankEye()
        self.right = _BlankEye()


class _BlankRenderer:
    def render(self, T_world_cam: np.ndarray) -> _BlankPair:
        return _BlankPair()


# ------------------------------------------------------------------------------ sync check


def record_check_run(seconds: float = 5.0) -> CheckRun:
    """Run the rig in real time for `seconds` of wall time (tracker noise off, the camera
    sweeping, a blank renderer: timing, not images, is checked, and it keeps the camera on time
    on few cores; the Aurora in its own process) and record both streams as they arrived, with
    the rig's truth for each sample and frame."""
    config = RigConfig(
        position_noise_mm=0.0, rotation_noise_deg=0.0, motion="sweep", tracker_process=True
    )
    rig = SimulatedRig(config, renderer=_BlankRenderer())
    received: list[ToolSample] = []
    frames = []
    lock = threading.Lock()

    def on_sample(sample: ToolSample) -> None:
        with lock:
            received.append(sample)

    with rig, Tracker(rig.tracker_path, on_sample=on_sample) as tracker:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                frames.append(rig.camera.read(timeout=0.5))
            except EndoscopeEndOfStream:
                break
            except TimeoutError:
                continue
            while tracker.get(timeout=0) is not None:  # drain the queue (on_sample keeps them)
                pass
        with lock:
            # a copy under another name: the reader thread keeps appending to `received`
            samples = list(received)
        t_measured = np.array(
            [rig.tracker_frame(s.frame, s.handle).t_measured_ns for s in samples], np.int64
        )
        log = rig.camera_clock_log()
        exposure = np.array([int(log.t_exposure_ns[f.sequence]) for f in frames], np.int64)
        truth = rig.truth
        return CheckRun(
            samples=samples,
            t_measured_ns=t_measured,
            handle=rig.sensor_handle,
            frames=frames,
            t_exposure_ns=exposure,
            T_world_cam=rig.T_world_cam(exposure),
            T_sensor_cam=truth.T_sensor_cam,
            camera_latency_ns=truth.camera_latency_ns,
            tracker_latency_ns=truth.tracker_latency_ns,
            t0_ns=rig.t0_ns,
        )


def check_sim(
    seconds: float = 5.0, *, offset_ms: float | None = None, plot: str | None = None
) -> dict:
    """Record the rig for `seconds` (`record_check_run`), synchronise with `offset_ms` (None:
    the rig's nominal offset, tracker latency − camera latency) and return the figures of
    `sync.check.score_check` (JSON-ready). `plot`: also write the diagnostics PNG there
    (timestamp residuals of both streams against truth; the offset search, the camera-side
    signal being the body velocity of the *true* camera poses at the frames' filtered times —
    this check renders no images; `arthromap sync offset --sim` uses images)."""
    run = record_check_run(seconds)
    score = score_check(run, None if offset_ms is None else round(offset_ms * 1e6))
    result = {"seconds": seconds, **score.figures}
    if plot is not None:
        result["plot"] = str(_plot_check(plot, run, score))
    return result


def _plot_check(path: str, run: CheckRun, score: CheckScore) -> Path:
    figures = score.figures
    return plot_diagnostics(
        path, score.streams, score.estimate, true_offset_ns=score.effective_offset_ns,
        title=f"arthromap sync check --sim: {figures['frames']} frames, "
        f"{figures['tracker_samples']} tracker samples; offset nominal "
        f"{figures['offset_ms_nominal']:g} ms, effective (the truth below) "
        f"{figures['offset_ms_effective']:.3f} ms",
        signal="body velocity; camera: true poses",
    )  # fmt: skip


# ------------------------------------------------------------------------- sync offset --sim


@dataclass(frozen=True, eq=False)
class SimRecording:
    """A `Recording` from the rig with its truth: `true_offset_ns` is what the synchroniser
    needs (tracker latency − camera latency + the tracker's mean transport delay above its
    measurement, which the clock model cannot see); `nominal_offset_ns` the latency difference
    alone; `t_measured_ns` each tracker sample's true measurement time; `transport_ns` that
    mean delay; `t_frame_true_ns` each frame's exposure + the camera latency (what its
    filtered time should be)."""

    recording: Recording
    true_offset_ns: float
    nominal_offset_ns: int
    t_measured_ns: np.ndarray
    t0_ns: int
    render_s: float
    transport_ns: float
    t_frame_true_ns: np.ndarray


def record_sim(
    seconds: float = 10.0,
    offset_ms: float = 40.0,
    *,
    seed: int = 0,
    speed_mm_s: float = 30.0,
    renderer: object | None = None,
    trajectory: object | None = None,
    config_overrides: dict | None = None,
) -> SimRecording:
    """Run the simulated rig for `seconds` of camera time with the tracker `offset_ms` later
    than the camera (tracker latency = camera latency + offset), the camera sweeping at
    `speed_mm_s`; the tracker keeps its Aurora-like noise. `renderer`: instead of the phantom's
    ray caster (tests pass a cheap one); `trajectory`: ``T_world_cam(t)`` instead of the knee
    sweep; `config_overrides`: other `RigConfig` fields."""
    n = max(2, round(seconds * 25.0))
    camera_latency = 30_000_000
    values = dict(realtime=False, n_frames=n, camera_queue_size=n, truth_history=n,
                  motion="sweep", speed_mm_s=speed_mm_s, seed=seed, drop_probability=0.0,
                  camera_latency_ns=camera_latency,
                  tracker_latency_ns=camera_latency + round(offset_ms * 1e6),
                  tracker_process=True)  # fmt: skip
    values.update(config_overrides or {})
    rig = SimulatedRig(RigConfig(**values), renderer=renderer, trajectory=trajectory)  # type: ignore[arg-type]
    received: list = []
    lock = threading.Lock()

    def on_sample(sample: object) -> None:
        with lock:
            received.append(sample)

    started = time.monotonic()
    frames = []
    with rig, Tracker(rig.tracker_path, on_sample=on_sample) as tracker:
        while len(frames) < n:
            frames.append(rig.camera.read(timeout=60))
            while tracker.get(timeout=0) is not None:  # on_sample keeps them
                pass
        last_due = frames[-1].t_ns + 300_000_000  # the tracker must cover the last frame
        while time.monotonic_ns() < last_due:
            time.sleep(0.05)
            while tracker.get(timeout=0) is not None:
                pass
        with lock:  # a copy under another name: the reader thread keeps appending
            samples = list(received)
        t_measured = np.array(
            [rig.tracker_frame(s.frame, s.handle).t_measured_ns for s in samples], np.int64
        )
        t0 = rig.t0_ns
        log = rig.camera_clock_log()
        exposure = np.array([int(log.t_exposure_ns[f.sequence]) for f in frames], np.int64)
    render_s = time.monotonic() - started
    T = np.full((len(samples), 4, 4), np.nan)
    for i, s in enumerate(samples):
        if s.valid and s.T_world_sensor is not None:
            T[i] = s.T_world_sensor
    rec = Recording(
        frame_t_ns=np.array([f.t_ns for f in frames], np.int64),
        sequence=np.array([f.sequence for f in frames], np.int64),
        grey=np.stack([cv2.cvtColor(f.left, cv2.COLOR_BGR2GRAY) for f in frames]),
        sample_t_ns=np.array([s.t_ns for s in samples], np.int64),
        sample_frame=np.array([s.frame for s in samples], np.int64),
        sample_handle=np.array([s.handle for s in samples], np.int64),
        sample_valid=np.array([bool(s.valid) for s in samples]),
        T_world_sensor=T,
    )
    # the tracker's delay above its measurement that no clock model can see, averaged over the
    # camera's span (it is what the offset must include); the same filter as the estimate's
    t_filtered = refit_offline(rec.sample_frame, rec.sample_t_ns, ndi_clock())
    span = (t_measured >= t0) & (t_measured <= t0 + n * 40_000_000)
    transport = float(np.mean((t_filtered - t_measured)[span]))
    nominal = round(offset_ms * 1e6)
    return SimRecording(rec, nominal + transport, nominal, t_measured, t0, render_s, transport,
                        exposure + camera_latency)  # fmt: skip


def offset_sim(
    seconds: float = 10.0, offset_ms: float = 40.0, *, seed: int = 0, plot: str | None = None,
    renderer: object | None = None, trajectory: object | None = None,
) -> dict:  # fmt: skip
    """Record the rig (`record_sim`), estimate the offset from its images; the figures
    (JSON-ready, ms): the estimate, its uncertainty and correlation, the true offset and the
    error against it. `plot`: also write the diagnostics PNG there."""
    sim = record_sim(seconds, offset_ms, seed=seed, renderer=renderer, trajectory=trajectory)
    est, times = estimate_recording_offset(sim.recording)
    out = {
        "seconds": seconds,
        "frames": len(sim.recording.frame_t_ns),
        "tracker_samples": len(sim.recording.sample_t_ns),
        "signal": "image flow (mean, affine) vs sensor body velocity",
        "offset_ms": round(est.offset_ns / 1e6, 4),
        "uncertainty_ms": round(est.uncertainty_ns / 1e6, 4),
        "correlation": round(est.correlation, 4),
        "true_offset_ms": round(sim.true_offset_ns / 1e6, 4),
        "nominal_offset_ms": sim.nominal_offset_ns / 1e6,
        "tracker_transport_ms": round(sim.transport_ns / 1e6, 4),
        "error_ms": round((est.offset_ns - sim.true_offset_ns) / 1e6, 4),
        "wall_s": round(sim.render_s, 1),
    }
    if plot is not None:
        out["plot"] = str(_plot_offset(plot, sim, est, times))
    return out


def _plot_offset(path: str, sim: SimRecording, est: OffsetEstimate, times: RecordingTimes) -> Path:
    rec = sim.recording
    streams = [
        residuals(
            "tracker", rec.sample_t_ns, times.sample_t_ns, sim.t_measured_ns, t_origin_ns=sim.t0_ns
        ),
        residuals(
            "camera", rec.frame_t_ns, times.frame_t_ns, sim.t_frame_true_ns, t_origin_ns=sim.t0_ns
        ),
    ]
    return plot_diagnostics(
        path, streams, est, true_offset_ns=sim.true_offset_ns,
        title=f"arthromap sync offset --sim: nominal offset {sim.nominal_offset_ns / 1e6:g} ms, "
        f"{len(rec.frame_t_ns)} frames",
        signal="image flow vs body velocity",
    )  # fmt: skip


__all__ = ["SimRecording", "check_sim", "offset_sim", "record_check_run", "record_sim"]
