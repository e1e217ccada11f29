"""`arthromap sync check --sim`: the simulated rig through the real drivers and the
synchroniser, scored against the rig's ground truth.

Both streams are recorded live for the run (the tracker through `hw.ndi.tracker.Tracker` on the
simulator's pty, the camera through its `StereoSource`), then merged by receipt time and fed to
the `Synchronizer` — the same events, in the order they arrived, that a live consumer sees.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from sync.interpolate import Refusal, pose_error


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


def check_sim(
    seconds: float = 5.0, *, offset_ms: float | None = None, plot: str | None = None
) -> dict:
    """Run the rig for `seconds`, synchronise, and return the figures (JSON-ready): the
    `sync.diagnostics` report under ``"report"``, the errors against truth beside it. `plot`:
    also write the diagnostics PNG there (timestamp residuals of both streams; the offset
    search with the camera-side signal (body velocity) from the *true* camera poses at the
    frames' filtered times — this check renders no images; `arthromap sync offset --sim`
    uses images)."""
    from hw.endoscope.errors import EndoscopeEndOfStream
    from hw.ndi.sample import ToolSample
    from hw.ndi.tracker import Tracker
    from hw.sim.rig import RigConfig, SimulatedRig
    from sync.diagnostics import sync_report
    from sync.synchronizer import Synchronizer
    from sync.synthetic import merge_by_arrival

    config = RigConfig(
        position_noise_mm=0.0, rotation_noise_deg=0.0, motion="sweep", tracker_process=True
    )
    # timing, not images, is checked: a blank renderer keeps the camera on time on few cores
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
        truth = rig.truth
        if offset_ms is None:
            offset_ns = truth.tracker_latency_ns - truth.camera_latency_ns
        else:
            offset_ns = round(offset_ms * 1e6)
        sync = Synchronizer(handle=rig.sensor_handle, offset_ns=offset_ns)
        out = []
        for event in merge_by_arrival(samples, frames):
            if hasattr(event, "sequence"):
                out.extend(sync.on_frame(event))
            else:
                out.extend(sync.on_sample(event))
        out.extend(sync.flush())
        log = rig.camera_clock_log()
        exposure = np.array([int(log.t_exposure_ns[o.frame.sequence]) for o in out])
        t_out = np.array([o.t_ns for o in out])
        # filtered camera time = t_ns − offset; it should be exposure + the camera's latency
        ts_err = (t_out - offset_ns - truth.camera_latency_ns - exposure) / 1e6
        raw_err = (np.array([o.frame.t_ns for o in out]) - truth.camera_latency_ns - exposure) / 1e6
        ok = np.array([o.reason is Refusal.OK for o in out])
        result = {
            "seconds": seconds,
            "frames": len(frames),
            "tracker_samples": len(samples),
            "paired_fraction": round(float(ok.mean()), 4) if len(ok) else 0.0,
            "refused": sync.stats.refused,
            "ts_err_ms_rms": round(float(np.sqrt(np.mean(ts_err**2))), 4),
            "ts_raw_err_ms_rms": round(float(np.sqrt(np.mean(raw_err**2))), 4),
            "camera_jitter_ms": round(sync.camera_clock.stats.jitter_ns / 1e6, 4),
            "tracker_jitter_ms": round(sync.tracker_clock.stats.jitter_ns / 1e6, 4),
            "tracker_drift_ppm": round(sync.tracker_clock.stats.drift_ppm, 2),
            "camera_drift_ppm": round(sync.camera_clock.stats.drift_ppm, 2),
            "offset_ms": offset_ns / 1e6,
            "report": sync_report(sync).as_dict(),
        }
        if ok.any():
            est = np.stack([o.T_world_sensor for o, good in zip(out, ok, strict=True) if good])
            true = rig.T_world_sensor(exposure[ok])
            trans, angle = pose_error(est, true)
            result["pose_err_mm_rms"] = round(float(np.sqrt(np.mean(trans**2))), 4)
            result["pose_err_deg_rms"] = round(float(np.degrees(np.sqrt(np.mean(angle**2)))), 4)
        if plot is not None:
            result["plot"] = str(_plot(plot, rig, samples, out, exposure, offset_ns))
        return result


def _plot(path: str, rig, samples: list, out: list, exposure: np.ndarray, offset_ns: int):
    from sync.clock import filter_timestamps, ndi_clock
    from sync.diagnostics import plot_diagnostics, residuals
    from sync.temporal import TemporalError, body_velocity, estimate_offset

    truth = rig.truth
    t_receipt = np.array([s.t_ns for s in samples], np.int64)
    t_trk = filter_timestamps(np.array([s.frame for s in samples]), t_receipt, ndi_clock())
    t_measured = np.array([rig.tracker_frame(s.frame, s.handle).t_measured_ns for s in samples])
    t_cam = np.array([o.clock.t_ns for o in out], np.int64)
    streams = [
        residuals("tracker", t_receipt, t_trk, t_measured, t_origin_ns=rig.t0_ns),
        residuals(
            "camera",
            np.array([o.frame.t_ns for o in out]),
            t_cam,
            exposure + truth.camera_latency_ns,
            t_origin_ns=rig.t0_ns,
        ),
    ]
    sensor = [i for i, s in enumerate(samples) if s.handle == rig.sensor_handle and s.valid]
    estimate = None
    try:
        order = np.argsort(t_cam, kind="stable")
        tc, sc = body_velocity(t_cam[order], rig.T_world_cam(exposure[order]))
        poses = np.stack([samples[i].T_world_sensor for i in sensor])
        tt, st = body_velocity(t_trk[sensor], poses)
        # camera samples whose ±100 ms lags all stay inside the tracker's span: no edge effects
        inside = (tc > tt[0] + 100e6) & (tc < tt[-1] - 100e6)
        estimate = estimate_offset(tc[inside], sc[inside], tt, st, max_offset_ns=100e6, chunks=4)
    except TemporalError:
        pass  # too short or no motion: the plot shows the timestamps only
    return plot_diagnostics(
        path, streams, estimate, true_offset_ns=offset_ns,
        title=f"arthromap sync check --sim: {len(out)} frames, {len(samples)} tracker samples",
        signal="body velocity; camera: true poses",
    )  # fmt: skip
