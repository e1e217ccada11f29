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
With outputs (`docs/measurements.md`: a client or a viewer costs <= 5 % of processed_fps):
  --igtl PORT      an OpenIGTLink server on 127.0.0.1:PORT, watched by examples/igtl_client.py
                   (pyigtl's client, the side 3D Slicer plays) in a process of its own; it
                   stands for Slicer on another machine, so it runs at the lowest priority
                   (--client-nice, default 19) and what is measured is what serving costs the
                   pipeline (igtl_client_cpu_s: what the client itself took)
  --view FILE      the live view into the rerun recording FILE (replaced if it exists)
  --no-partial-maps   OpenIGTLink without the open chunk's maps: the pipeline extracts those
                   in its fusion thread every 5 s when an output wants them (the viewer takes
                   them only when they are made anyway)
  --compare-outputs   first the same run without outputs, then with them (default: both
                   --igtl 18944 and --view in the report folder), back to back; with
                   --rounds N, N such pairs (the machine's load drifts: pairs show by how much)
and in the JSON line:
  igtl_clients     clients that connected; igtl_dropped: messages a client never got (skipped
                   for newer ones of the same device: a client slower than the stream)
  igtl_cpu_s       the server thread's CPU time
  view_ms          the viewer thread's CPU ms per frame (mean)
  baseline_processed_fps, processed_fps_ratio   --compare-outputs: the runs without outputs
                   (mean), and processed_fps with them (mean) over it (target >= 0.95);
                   pairs: each pair's (baseline, with outputs) processed_fps; processed_fps
                   is then the mean of the runs with outputs, the rest from the last one
  cpu_ms_per_frame, baseline_cpu_ms_per_frame, cpu_per_frame_ratio   --compare-outputs: this
                   process's CPU time (every thread: the pipeline's and the outputs') per
                   fused frame, and their ratio: what the outputs cost, steadier than the fps
                   on a machine whose load drifts
The simulated camera's random drops are switched off here, so that `camera` counts only frames
the serving side lost. The render cache (rendered on the first run, a few minutes) lives in
$XDG_CACHE_HOME/arthromap/render unless --cache says otherwise.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the checkout, before bench/

from hw.sim.rig import RigConfig
from inference.live.pipeline import LiveConfig
from inference.live.run import live_outputs, run_live, yield_to_devices

CLIENT = Path(__file__).resolve().parents[1] / "examples" / "igtl_client.py"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--pose", choices=("tracker", "network", "gt"), default="tracker")
    parser.add_argument("--depth", choices=("network", "gt"), default="network")
    parser.add_argument("--cache", type=Path, default=None, help="render cache root")
    parser.add_argument("--out", type=Path, default=None, help="report folder (default: temp)")
    parser.add_argument("--igtl", type=int, default=None, metavar="PORT",
                        help="an OpenIGTLink server on 127.0.0.1:PORT, with a client")  # fmt: skip
    parser.add_argument("--view", type=Path, default=None, metavar="FILE",
                        help="the live view into this rerun recording")  # fmt: skip
    parser.add_argument("--compare-outputs", action="store_true",
                        help="a run without outputs first, then one with them")  # fmt: skip
    parser.add_argument("--rounds", type=int, default=1,
                        help="--compare-outputs: pairs of runs (default 1)")  # fmt: skip
    parser.add_argument("--no-partial-maps", action="store_true",
                        help="OpenIGTLink without the open chunk's maps")  # fmt: skip
    parser.add_argument("--client-nice", type=int, default=19,
                        help="the OpenIGTLink client's nice value (default 19)")  # fmt: skip
    args = parser.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="arthromap-live-bench-")) / "run"
    igtl, view = args.igtl, args.view
    if args.compare_outputs and igtl is None and view is None:
        igtl, view = 18944, out.parent / "live.rrd"
    yield_to_devices()  # now: the client process starts from the pipeline's priority
    pairs, cpu_pairs = [], []
    for k in range(args.rounds if args.compare_outputs else 0):
        baseline = run(args, out.parent / f"baseline{k}", None, None)
        figures = run(args, out if k == args.rounds - 1 else out.parent / f"outputs{k}", igtl,
                      view)  # fmt: skip
        pairs.append((baseline["summary"]["processed_fps"], figures["summary"]["processed_fps"]))
        cpu_pairs.append((baseline["cpu_ms_per_frame"], figures["cpu_ms_per_frame"]))
    if not pairs:
        figures = run(args, out, igtl, view)
    print(f"report: {out / 'report.md'}", file=sys.stderr)
    s = figures["summary"]
    line = {key: s.get(key) for key in (
        "input_fps", "processed_fps", "latency_ms_p50", "latency_ms_p95", "dropped",
        "tracker_lost", "peak_mb", "rss_growth_mb", "chamfer_mm", "fscore", "label_acc",
    )}  # fmt: skip
    line["stages_ms"] = {name: round(t["mean"], 2) for name, t in figures["timing_ms"].items()
                         if t["n"]}  # fmt: skip
    outputs = figures["outputs"]
    if "igtl" in outputs:
        line["igtl_clients"], line["igtl_dropped"] = (outputs["igtl"]["clients"],
                                                      outputs["igtl"]["dropped"])  # fmt: skip
        line["igtl_cpu_s"] = outputs["igtl"]["cpu_s"]
        line["igtl_client_cpu_s"] = figures["client_cpu_s"]
    if "viewer" in outputs:
        line["view_ms"] = outputs["viewer"]["view_ms"]["mean"]
        line["view_frames_skipped"] = outputs["viewer"]["frames_skipped"]
    if pairs:
        base, with_outputs = (sum(fps) / len(pairs) for fps in zip(*pairs, strict=True))
        line["processed_fps"] = with_outputs
        line["baseline_processed_fps"] = base
        line["processed_fps_ratio"] = with_outputs / base if base else None
        line["pairs"] = [[round(a, 2), round(b, 2)] for a, b in pairs]
        base_cpu, with_cpu = (sum(ms) / len(cpu_pairs) for ms in zip(*cpu_pairs, strict=True))
        line["cpu_ms_per_frame"], line["baseline_cpu_ms_per_frame"] = with_cpu, base_cpu
        line["cpu_per_frame_ratio"] = with_cpu / base_cpu
    line["partial_maps"] = igtl is not None and not args.no_partial_maps
    line["state"], line["seconds"], line["pose"], line["depth"] = (
        figures["state"], args.seconds, args.pose, args.depth)  # fmt: skip
    print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in line.items()}))


def run(args: argparse.Namespace, out: Path, igtl: int | None,
        view: Path | None) -> dict[str, Any]:  # fmt: skip
    """One run of `args.seconds` into `out`, with the outputs asked for (and a client
    watching the OpenIGTLink server)."""
    sim = RigConfig(look="cadaver", motion="sweep", speed_mm_s=10.0, drop_probability=0.0)
    config = LiveConfig(pose=args.pose, depth=args.depth)
    igtl_text, view_text = (
        (None if igtl is None else str(igtl)),
        (None if view is None else str(view)),
    )
    partial_maps = not args.no_partial_maps
    with contextlib.ExitStack() as stack:
        outputs = stack.enter_context(
            live_outputs(igtl_text, view_text, force=True, partial_maps=partial_maps)
        )
        client = None
        if igtl is not None:
            client = subprocess.Popen(["nice", "-n", str(args.client_nice - os.nice(0)),
                                       sys.executable, str(CLIENT), "--port", str(igtl),
                                       "--quiet", "--idle-s", "600"],
                                      stdout=subprocess.DEVNULL)  # fmt: skip
            stack.callback(client.wait)
            stack.callback(client.terminate)
        start = resource.getrusage(resource.RUSAGE_SELF)
        figures = run_live(out, config, sim=sim, seconds=args.seconds, cache_root=args.cache,
                           force=True, outputs=outputs)  # fmt: skip
        end = resource.getrusage(resource.RUSAGE_SELF)
        cpu_s = end.ru_utime + end.ru_stime - start.ru_utime - start.ru_stime
        figures["cpu_ms_per_frame"] = cpu_s * 1e3 / max(1, figures["frames"]["frames_fused"])
        if client is not None:
            figures["client_cpu_s"] = _cpu_s(client.pid)
        return figures


def _cpu_s(pid: int) -> float:
    """The CPU time (user + system) a running process has taken so far, s."""
    fields = Path(f"/proc/{pid}/stat").read_text(encoding="ascii").rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


if __name__ == "__main__":
    main()
