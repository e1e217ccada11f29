"""Benchmark: offline fusion of a recorded session with the networks (`arthromap fuse --depth
network --pose tracker`), frames fused per second of wall time.

Records `--seconds` (8: 200 frames) of the simulated cadaver knee without truth, as
``record --sim --no-truth`` does (or takes `--session`), then fuses it with the shipped models
(`--models`) and prints one JSON line, e.g.::

    {"bench": "fuse", "frames": 200, "fused": 200, "network_fps": 21.3, "fusing_fps": 23.9,
     "total_s": 9.4, "threads": 2, "integrate_ms_p50": 31.0, "load_avg": [1.9, 2.1], ...}

- ``network_fps``: frames fused / wall time of the whole `fuse_session` (models loaded,
  rectification, nets, fusion, chunk files and pictures, figures);
- ``fusing_fps``: frames / wall time of the frame loop alone (inference overlapped with
  fusion, chunk files included), the figure `figures.json` keeps as ``timing.frames_per_s``;
- ``load_avg``: the 1-minute load average before and after (read the figures with it on a
  shared machine).

Target (`docs/measurements.md`): network_fps ≥ 20 on 2 cores. Measured on one recorded
196-frame session, alternating with the code before the class-coloured volume and the right eye
read only where compared (2 threads, load 5.7-6.8): 12.7 / 15.2 / 14.8 before, 17.6 / 19.1 /
16.7 after. Of ~11 s, ~1.3 s is importing onnx and loading the models and ~1.5 s the trajectory
and stereo figures (matplotlib), whatever the number of frames.

Run: ``.venv/bin/python bench/fuse.py [--seconds S] [--session DIR] [--threads T]``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

# run as a script, bench/ is sys.path[0], and bench/capture.py would shadow the capture package
sys.path[0] = str(Path(__file__).resolve().parents[1])

from capture.calib_files import write_rig_truth  # noqa: E402
from capture.session import RecorderConfig  # noqa: E402
from capture.sim_record import record_simulated, sim_rig_config  # noqa: E402
from hw.sim.rig import SimulatedRig  # noqa: E402
from inference.fusion.offline import FuseConfig, fuse_session  # noqa: E402
from inference.fusion.volume import VolumeConfig  # noqa: E402


def record(folder: Path, seconds: float) -> Path:
    calib = write_rig_truth(folder / "calib", SimulatedRig().truth)
    config = sim_rig_config(seconds, look="cadaver", render_threads=None)
    record_simulated(folder / "knee", calib, rig_config=config, status=None, truth=False,
                     recorder_config=RecorderConfig(durable=False))  # fmt: skip
    return folder / "knee"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--session", type=Path, default=None)
    parser.add_argument("--models", type=Path, default=None)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        session = args.session or record(Path(folder), args.seconds)
        config = FuseConfig(depth="network", pose="tracker", threads=args.threads,
                            models=None if args.models is None else str(args.models),
                            volume=VolumeConfig(threads=args.threads))  # fmt: skip
        load_before = os.getloadavg()[0]
        start = time.perf_counter()
        figures = fuse_session(session, Path(folder) / "maps", config)
        total_s = time.perf_counter() - start
    timing = figures["timing"]
    print(json.dumps({
        "bench": "fuse", "frames": figures["frames"], "fused": figures["fused"],
        "network_fps": round(figures["fused"] / total_s, 2),
        "fusing_fps": round(timing["frames_per_s"], 2), "total_s": round(total_s, 2),
        "threads": args.threads, "chunks": len(figures["chunks"]),
        "integrate_ms_p50": round(timing["integrate_ms"]["p50"], 2),
        "stereo_abs_rel": figures["stereo_agreement"]["abs_rel"],
        "stereo_share": round(figures["stereo_agreement"]["share"], 3),
        "load_avg": [round(load_before, 2), round(os.getloadavg()[0], 2)],
    }))  # fmt: skip


if __name__ == "__main__":
    main()
