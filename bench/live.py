"""The live pipeline's figures: `--seconds` (60) of simulated input at 25 fps through the whole
pipeline (`arthromap live --sim`: the Aurora through the real driver in its own process, the
camera from its render cache, sync, rectification, the shipped ONNX models, semantic TSDF
fusion) with tracker poses, on the cadaver-like knee.

Prints the status lines and the report folder on stderr and one JSON line on stdout:
  input_fps        camera frames received per second (target >= 24: nothing lost before the
                   skip point)
  processed_fps    frames fused per second (target >= 12); `stages_ms` says what bounds it
  latency_ms_p50, latency_ms_p95   frame receipt to fused (target p95 <= 150)
  dropped          frames not fused, by reason: busy (skipped at the skip point, by design),
                   camera (lost by the device), camera_queue (lost before the skip point),
                   tracker (tracker frames measured and never received)
  tracker_lost     the last (target 0)
  peak_mb, rss_growth_mb   peak resident memory; resident memory at the end minus after the
                   first quarter of the run (flat: a few MB)
  chamfer_mm, fscore, label_acc   the maps against the phantom
  stages_ms        mean ms per frame of each stage
The simulated camera's random drops are switched off here, so that `camera` counts only frames
the serving side lost. The render cache (rendered on the first run, a few minutes) lives in
$XDG_CACHE_HOME/arthromap/render unless --cache says otherwise.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the checkout, before bench/

from hw.sim.rig import RigConfig
from inference.live.pipeline import LiveConfig
from inference.live.run import run_live


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--pose", choices=("tracker", "network", "gt"), default="tracker")
    parser.add_argument("--depth", choices=("network", "gt"), default="network")
    parser.add_argument("--cache", type=Path, default=None, help="render cache root")
    parser.add_argument("--out", type=Path, default=None, help="report folder (default: temp)")
    args = parser.parse_args()
    sim = RigConfig(look="cadaver", motion="sweep", speed_mm_s=10.0, drop_probability=0.0)
    out = args.out or Path(tempfile.mkdtemp(prefix="arthromap-live-bench-")) / "run"
    figures = run_live(out, LiveConfig(pose=args.pose, depth=args.depth), sim=sim,
                       seconds=args.seconds, cache_root=args.cache, force=True)  # fmt: skip
    print(f"report: {out / 'report.md'}", file=sys.stderr)
    s = figures["summary"]
    line = {key: s.get(key) for key in (
        "input_fps", "processed_fps", "latency_ms_p50", "latency_ms_p95", "dropped",
        "tracker_lost", "peak_mb", "rss_growth_mb", "chamfer_mm", "fscore", "label_acc",
    )}  # fmt: skip
    line["stages_ms"] = {name: round(t["mean"], 2) for name, t in figures["timing_ms"].items()
                         if t["n"]}  # fmt: skip
    line["state"], line["seconds"], line["pose"], line["depth"] = (
        figures["state"], args.seconds, args.pose, args.depth)  # fmt: skip
    print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in line.items()}))


if __name__ == "__main__":
    main()
