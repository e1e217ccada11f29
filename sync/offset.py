"""`arthromap sync offset (SESSION | --sim)`: the camera↔tracker offset from a recording where
the camera moves, with the camera-side signal taken from the *images*.

A `Recording` is what such an estimate needs: each frame's receipt time and sequence number and
its left image (grey), and every raw tracker sample (receipt, frame number, handle, pose or
none). It comes from a recorded session (`read_session`: ``frames.csv``, ``left/*.png``,
``tracker.csv``, DESIGN §6) or from the simulated rig (`record_sim`: the knee phantom rendered
as fast as possible — ``realtime=False``, so rendering speed does not matter — while the real
driver reads the simulated Aurora in real time).

`estimate_recording_offset` filters both streams' times with their clock models (camera by
sequence, tracker by frame number, as the `Synchronizer` does, but refitted over the whole
recording: `sync.clock.refit_offline`), computes the
image-flow features of consecutive frames and the sensor's smoothed body velocity, and runs
`estimate_offset` with the vector score (see `sync.temporal`). The result is the
`Synchronizer.offset_ns` to use.
"""

from __future__ import annotations

import csv
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from sync.clock import camera_clock, ndi_clock, refit_offline
from sync.temporal import OffsetEstimate, TemporalError, body_velocity, estimate_offset
from sync.temporal import image_flow_features as _flow

TRACKER_CSV = "tracker.csv"


class SessionReadError(ValueError):
    """A recorded session cannot be read for an offset estimate (names the file and line)."""


@dataclass(frozen=True, eq=False)
class Recording:
    """Frames (receipt `frame_t_ns`, `sequence`, `grey` images (N, H, W) uint8) and raw
    tracker samples in arrival order (`sample_t_ns`, `sample_frame`, `sample_handle`,
    `sample_valid`, `T_world_sensor` (M, 4, 4), NaN where not valid)."""

    frame_t_ns: np.ndarray
    sequence: np.ndarray
    grey: np.ndarray
    sample_t_ns: np.ndarray
    sample_frame: np.ndarray
    sample_handle: np.ndarray
    sample_valid: np.ndarray
    T_world_sensor: np.ndarray


@dataclass(frozen=True, eq=False)
class RecordingTimes:
    """The filtered times `estimate_recording_offset` used, for plots and scoring."""

    frame_t_ns: np.ndarray
    sample_t_ns: np.ndarray


def estimate_recording_offset(
    rec: Recording,
    *,
    handle: int | None = None,
    smooth_ns: float = 40e6,
    max_offset_ns: float = 200e6,
) -> tuple[OffsetEstimate, RecordingTimes]:
    """The camera↔tracker offset of `rec` from image flow against the sensor's body velocity
    (see the module docstring). `handle`: the sensor's tool (None: the first valid one)."""
    t_frames = refit_offline(rec.sequence, rec.frame_t_ns, camera_clock())
    t_samples = refit_offline(rec.sample_frame, rec.sample_t_ns, ndi_clock())
    if handle is None:
        valid_handles = rec.sample_handle[rec.sample_valid]
        if len(valid_handles) == 0:
            raise TemporalError("no valid tracker sample in the recording")
        handle = int(valid_handles[0])
    chosen = (rec.sample_handle == handle) & rec.sample_valid
    t_trk, T = t_samples[chosen], rec.T_world_sensor[chosen]
    keep = np.concatenate([[True], np.diff(t_trk) > 0])  # a repeated frame number: once
    order = np.argsort(t_frames, kind="stable")
    tc, features = _flow(t_frames[order], rec.grey[order])
    tt, velocity = body_velocity(t_trk[keep], T[keep], smooth_ns=smooth_ns)
    estimate = estimate_offset(tc, features, tt, velocity, max_offset_ns=max_offset_ns)
    return estimate, RecordingTimes(t_frames, t_samples)


# ------------------------------------------------------------------------ recorded sessions


def read_tracker_csv(path: Path) -> tuple[np.ndarray, ...]:
    """tracker.csv (columns of `hw.ndi.console.CSV_COLUMNS`, as `arthromap tracker --csv` and
    the recorder write them): t_ns, frame, handle, valid, T_world_sensor. A last line torn by
    a crash (no newline) is ignored."""
    from hw.ndi.console import CSV_COLUMNS

    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise SessionReadError(f"{path}: cannot read: {exc}") from exc
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
        lines = lines[:-1]
    rows = list(csv.reader(lines))
    if not rows or tuple(rows[0]) != CSV_COLUMNS:
        raise SessionReadError(f"{path}: header must be {','.join(CSV_COLUMNS)}")
    n = len(rows) - 1
    t_ns, frame, handle = (np.zeros(n, np.int64) for _ in range(3))
    valid = np.zeros(n, bool)
    T = np.full((n, 4, 4), np.nan)
    for i, row in enumerate(rows[1:]):
        line = i + 2
        if len(row) != len(CSV_COLUMNS):
            raise SessionReadError(f"{path}: line {line} has {len(row)} fields, "
                                   f"expected {len(CSV_COLUMNS)}")  # fmt: skip
        try:
            handle[i], t_ns[i], frame[i] = int(row[0], 16), int(row[1]), int(row[2])
            valid[i] = row[3] == "VALID"
            if valid[i]:
                q = [float(v) for v in row[6:10]]
                p = [float(v) for v in row[10:13]]
                T[i] = np.eye(4)
                T[i, :3, :3] = Rotation.from_quat(q).as_matrix()
                T[i, :3, 3] = p
        except ValueError as exc:
            raise SessionReadError(f"{path}: line {line}: {exc}") from exc
    return t_ns, frame, handle, valid, T


def read_session(session: str | Path) -> Recording:
    """A recorded session's frames (frames.csv, left/NNNNNN.png) and tracker.csv."""
    from hw.endoscope.errors import EndoscopeReplayError
    from hw.endoscope.replay import image_path, load_image, read_frames_csv

    session = Path(session)
    try:
        records = read_frames_csv(session)
        grey = np.stack([
            cv2.cvtColor(load_image(image_path(session, "left", r.index)), cv2.COLOR_BGR2GRAY)
            for r in records
        ]) if records else np.zeros((0, 1, 1), np.uint8)  # fmt: skip
    except EndoscopeReplayError as exc:
        raise SessionReadError(str(exc)) from exc
    t_ns, frame, handle, valid, T = read_tracker_csv(session / TRACKER_CSV)
    return Recording(
        frame_t_ns=np.array([r.t_ns for r in records], np.int64),
        sequence=np.array([r.sequence for r in records], np.int64),
        grey=grey,
        sample_t_ns=t_ns,
        sample_frame=frame,
        sample_handle=handle,
        sample_valid=valid,
        T_world_sensor=T,
    )


# ----------------------------------------------------------------------------- the sim rig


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
    from hw.ndi.tracker import Tracker
    from hw.sim.rig import RigConfig, SimulatedRig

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
    """Record the rig, estimate the offset from its images; the figures (JSON-ready)."""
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
        out["plot"] = str(_plot(plot, sim, est, times))
    return out


def offset_session(session: str | Path, *, plot: str | None = None) -> dict:
    rec = read_session(session)
    est, times = estimate_recording_offset(rec)
    out = {
        "session": str(session),
        "frames": len(rec.frame_t_ns),
        "tracker_samples": len(rec.sample_t_ns),
        "offset_ms": round(est.offset_ns / 1e6, 4),
        "uncertainty_ms": round(est.uncertainty_ns / 1e6, 4),
        "correlation": round(est.correlation, 4),
    }
    if plot is not None:
        from sync.diagnostics import plot_diagnostics, residuals

        streams = [
            residuals("tracker", rec.sample_t_ns, times.sample_t_ns),
            residuals("camera", rec.frame_t_ns, times.frame_t_ns),
        ]
        out["plot"] = str(plot_diagnostics(plot, streams, est, title=f"sync offset {session}",
                                           signal="image flow vs body velocity"))  # fmt: skip
    return out


def _plot(path: str, sim: SimRecording, est: OffsetEstimate, times: RecordingTimes) -> Path:
    from sync.diagnostics import plot_diagnostics, residuals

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


__all__ = [
    "Recording",
    "SessionReadError",
    "SimRecording",
    "estimate_recording_offset",
    "offset_session",
    "offset_sim",
    "read_session",
    "read_tracker_csv",
    "record_sim",
]
