"""Synchronisation figures against synthetic truth; prints one JSON line.

Streams (see `sync.synthetic`): an Aurora at 40 Hz (50 ppm drift, receipts 0–3 ms late
uniformly, 5 % lost, 1 % 10–80 ms late, the counter wrapping) and a 25 fps camera (−30 ppm,
30 ms latency, 0–2 ms receipt jitter, 3 % dropped, 1 % late), the sensor sweeping at ~100 mm/s
(`fast_sweep`). Figures:

- `camera_ts_err_ms_rms` / `tracker_ts_err_ms_rms`: filtered frame / tracker times against
  truth (after 2 s of warm-up), with `camera_ts_bias_ms` / `tracker_ts_bias_ms` their mean
  (receipts here have no delay floor, so the biases are the lower envelope's own) and
  `camera_ts_err_ms_max`; `camera_ts_raw_err_ms_rms`: the raw camera receipts' error, for
  scale;
- `pose_err_mm_rms`, `pose_err_deg_rms`: the synchroniser's pose at each frame against the
  true pose at the frame's exposure (tracker noise off), over frames it did not refuse;
  `paired_fraction`: frames with a pose;
- `offset_err_ms`: |estimated − true| camera↔tracker offset, worst over offsets 0–80 ms, from
  30 s of linear speed with Aurora-like noise (0.5 mm) smoothed by 80 ms;
- `frames_per_s`: offline synchroniser throughput (frames, with their tracker samples, per
  second of wall time on one core).
- with ``--images``: `offset_err_ms_images`, the worst |estimated − true| offset over offsets
  0–80 ms when the camera-side signal comes from the *rendered images* of the simulated rig
  (knee phantom, camera sweeping at 30 mm/s, rendered as fast as possible; the Aurora sim read
  by the real driver, its noise on): image flow against the sensor's body velocity
  (`sync.offset`, recorded by `sync.sim_runs`); `offset_sigma_ms_images` the mean reported
  uncertainty. Slow: rendering
  runs at a few frames per second on 2 cores (``--image-seconds`` of camera time per offset).

Usage: ``python bench/sync.py [--seconds 120] [--images [--image-seconds 20]]``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hw.endoscope.source import StereoFrame
from sync.clock import filter_timestamps, ndi_clock
from sync.diagnostics import error_stats
from sync.interpolate import Refusal, pose_error
from sync.synchronizer import Synchronizer, merge_by_arrival
from sync.synthetic import counter_stream, fast_sweep, stereo_frames, tool_samples
from sync.temporal import estimate_offset, linear_speed

T0 = 1_000_000_000_000
CAM_LATENCY = 30_000_000


def sync_figures(seconds: float) -> dict:
    motion = fast_sweep(100.0)
    trk = counter_stream(int(seconds * 40), 25e6, t0_ns=T0, drift_ppm=50, jitter_ns=3e6,
                         drop_probability=0.05, late_probability=0.01,
                         counter_start=2**32 - 2000, seed=1)  # fmt: skip
    cam = counter_stream(int(seconds * 25), 40e6, t0_ns=T0 + 7_000_000, drift_ppm=-30,
                         latency_ns=CAM_LATENCY, jitter_ns=2e6, drop_probability=0.03,
                         late_probability=0.01, seed=2)  # fmt: skip
    samples = tool_samples(trk, motion, t_origin_ns=T0)
    frames = stereo_frames(cam)
    events = merge_by_arrival(samples, frames)
    sync = Synchronizer(offset_ns=-CAM_LATENCY)
    out = []
    start = time.perf_counter()
    for event in events:
        out.extend(
            sync.on_frame(event) if isinstance(event, StereoFrame) else sync.on_sample(event)
        )
    out.extend(sync.flush())
    wall = time.perf_counter() - start

    warm = cam.t_true_ns > T0 + 2_000_000_000
    t_out = np.array([o.t_ns for o in out])
    cam_err = error_stats((t_out - cam.t_true_ns)[warm] / 1e6)
    raw_err = error_stats((cam.t_receipt_ns - CAM_LATENCY - cam.t_true_ns)[warm] / 1e6)
    trk_t = filter_timestamps(trk.counter, trk.t_receipt_ns, ndi_clock())
    trk_warm = trk.t_true_ns > T0 + 2_000_000_000
    trk_err = error_stats((trk_t - trk.t_true_ns)[trk_warm] / 1e6)

    ok = np.array([o.reason is Refusal.OK for o in out])
    est = np.stack([o.T_world_sensor for o, good in zip(out, ok, strict=True) if good])
    true = motion.poses_at((cam.t_true_ns[ok] - T0) / 1e9)
    trans, angle = pose_error(est, true)
    return {
        "camera_ts_err_ms_rms": round(cam_err.rms_ms, 4),
        "camera_ts_bias_ms": round(cam_err.bias_ms, 4),
        "camera_ts_err_ms_max": round(cam_err.max_abs_ms, 4),
        "camera_ts_raw_err_ms_rms": round(raw_err.rms_ms, 4),
        "tracker_ts_err_ms_rms": round(trk_err.rms_ms, 4),
        "tracker_ts_bias_ms": round(trk_err.bias_ms, 4),
        "pose_err_mm_rms": round(float(np.sqrt(np.mean(trans**2))), 4),
        "pose_err_deg_rms": round(float(np.degrees(np.sqrt(np.mean(angle**2)))), 4),
        "paired_fraction": round(float(ok.mean()), 4),
        "refused": sync.stats.refused,
        "frames_per_s": round(len(frames) / wall, 1),
        "events_per_s": round(len(events) / wall, 1),
        "frames": len(frames),
        "tracker_samples": len(samples),
        "drift_ppm_tracker": round(sync.tracker_clock.stats.drift_ppm, 2),
        "drift_ppm_camera": round(sync.camera_clock.stats.drift_ppm, 2),
    }


def offset_figures(offsets_ms=(0.0, 20.0, 40.0, 60.0, 80.0)) -> dict:
    motion = fast_sweep(100.0)
    rng = np.random.default_rng(3)
    errors, sigmas = [], []
    for offset_ms in offsets_ms:
        t_trk = np.arange(0, 30_000_000_000, 25_000_000, dtype=np.int64)
        T = motion.poses_at(t_trk / 1e9)
        T[:, :3, 3] += rng.normal(0, 0.5 / np.sqrt(3), (len(T), 3))
        t_true = np.arange(0, 30_000_000_000, 40_000_000, dtype=np.int64) + 3_000_000
        Tc = motion.poses_at(t_true / 1e9)
        Tc[:, :3, 3] += rng.normal(0, 0.2, (len(Tc), 3))
        tc, sc = linear_speed(t_true - int(offset_ms * 1e6), Tc, smooth_ns=80e6)
        tt, st = linear_speed(t_trk, T, smooth_ns=80e6)
        est = estimate_offset(tc, sc, tt, st)
        errors.append(abs(est.offset_ns / 1e6 - offset_ms))
        sigmas.append(est.uncertainty_ns / 1e6)
    return {
        "offset_err_ms": round(float(max(errors)), 4),
        "offset_err_ms_mean": round(float(np.mean(errors)), 4),
        "offset_sigma_ms_mean": round(float(np.mean(sigmas)), 4),
    }


def image_offset_figures(seconds: float, offsets_ms=(0.0, 20.0, 40.0, 60.0, 80.0)) -> dict:
    from sync.offset import estimate_recording_offset
    from sync.sim_runs import record_sim

    errors, sigmas = [], []
    for offset_ms in offsets_ms:
        sim = record_sim(seconds, offset_ms)
        est, _ = estimate_recording_offset(sim.recording)
        errors.append(abs(est.offset_ns - sim.true_offset_ns) / 1e6)
        sigmas.append(est.uncertainty_ns / 1e6)
        print(json.dumps({"offset_ms": offset_ms, "error_ms": round(errors[-1], 4),
                          "sigma_ms": round(sigmas[-1], 4)}), file=sys.stderr)  # fmt: skip
    return {
        "offset_err_ms_images": round(float(max(errors)), 4),
        "offset_err_ms_images_mean": round(float(np.mean(errors)), 4),
        "offset_sigma_ms_images": round(float(np.mean(sigmas)), 4),
        "image_seconds": seconds,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=120.0, help="simulated run length")
    parser.add_argument(
        "--images",
        action="store_true",
        help="also the image-based offset on the rendered rig (minutes)",
    )
    parser.add_argument(
        "--image-seconds",
        type=float,
        default=20.0,
        help="camera time recorded per offset with --images (default 20)",
    )
    args = parser.parse_args()
    result = {"bench": "sync", "seconds": args.seconds}
    result.update(sync_figures(args.seconds))
    result.update(offset_figures())
    if args.images:
        result.update(image_offset_figures(args.image_seconds))
    print(json.dumps(result))


if __name__ == "__main__":
    main()
