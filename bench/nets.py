"""Benchmark: the exported nets under onnxruntime against torch eager, and one frame through the
runtime's `FrameNets`.

Per profile and net (depth, pose, seg): the net exported with `inference.export` (freshly
initialised, or from `--depth-pose` / `--seg` checkpoints, realtime profile) into a temporary
folder, then, on the same batch-1 256² input, in one run, interleaved (which goes first
alternates), `--repeats` times after a warm-up:

- ``ort_ms``: the model under `inference.runtime.sessions` (``--threads`` intra-op threads, no
  spinning, ``ORT_ENABLE_ALL``), median;
- ``torch_ms``: the torch graph it was exported from (`inference.export.graphs`, eval,
  ``inference_mode``, ``torch.set_num_threads(--threads)``), median; ``ratio`` = ort / torch;
- ``ort_offline_ms``: the model after onnxruntime's offline optimisation (basic level, saved
  and reloaded), median — the measurement behind not keeping it (`inference.export.onnx_export`);
  ``load_ms`` / ``load_offline_ms``: creating the session of either;
- ``parity``: the export's parity figures.

``realtime_total_ms``: the median wall time of one `FrameNets` call (depth + seg + pose, the
spectral front end inside seg, the refinements, conversions included) over a sequence of
frames, with the median ``realtime_net_ms`` of each net's session run, of the stereo refinement
of the depth (``depth_refine``, `inference.runtime.depth_refine`) and of the photometric
refinement of the motion (``pose_refine``, `inference.runtime.pose_refine`). The call runs the
pose net and its refinement on every frame; the pipelines run them once a pose stride (3
frames), so the call's time is an upper bound. Fresh realtime nets also time the stereo
depth net (``depth_stereo``, both eyes in) and the call with it in place of the mono one
(``realtime_stereo_total_ms``, ``realtime_stereo_net_ms``). The realtime seg net is also
timed flip-averaged (``seg_flip``: the image and its mirror image in one batch of 2, as
``export --seg-flip-average`` writes it), alone and in the call in place of the plain one
(``realtime_flip_total_ms``, ``realtime_flip_net_ms``), and over four flips (``seg_flip4``:
with ``--seg-flip-vertical`` too, a batch of 4; ``realtime_flip4_...``). ``load_avg``: the
1-minute load average before and after (read the times with it on a shared machine).

torch runs with ``OMP_WAIT_POLICY=PASSIVE`` (unless set otherwise), the counterpart of the
sessions' no-spinning: with OpenMP's default active wait, 2 torch threads took ~660 ms instead
of ~50 ms for the realtime depth net here at load 3.

Targets (`docs/measurements.md`): realtime_total_ms ≤ 40, ratio ≤ 0.75.

Run: ``.venv/bin/python bench/nets.py [--profiles realtime,paper] [--repeats N] [--threads T]
[--depth-pose CKPT --seg CKPT]``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch is imported
# run as a script, bench/ is sys.path[0], and bench/capture.py would shadow the capture package
sys.path[0] = str(Path(__file__).resolve().parents[1])

import numpy as np  # noqa: E402
import onnxruntime as ort  # noqa: E402
import torch  # noqa: E402

from inference.export import parity  # noqa: E402
from inference.export.onnx_export import (  # noqa: E402
    NetExport,
    depth_export,
    export_nets,
    nets_of_checkpoint,
    pose_export,
    seg_export,
)
from inference.nets.profiles import build_depth_net, build_pose_net  # noqa: E402
from inference.nets.segnet import SegNet  # noqa: E402
from inference.runtime.contract import model_eyes  # noqa: E402
from inference.runtime.depth_refine import StereoRefiner  # noqa: E402
from inference.runtime.frame_nets import FrameNets  # noqa: E402
from inference.runtime.models import load_net  # noqa: E402
from inference.runtime.pose_refine import PoseRefiner  # noqa: E402
from inference.runtime.sessions import create_session  # noqa: E402

# The simulated rig's rectified left camera, rounded (focal px, principal point px, baseline mm).
FOCAL_PX, CENTRE_PX, BASELINE_MM = 122.13, 128.0, 1.52
FRESH = {"note": "freshly initialised by bench/nets.py", "run_id": "fresh", "epoch": 0, "step": 0,
         "data": []}  # fmt: skip


def fresh_nets(profile: str) -> list[NetExport]:
    K = [[FOCAL_PX, 0.0, CENTRE_PX], [0.0, FOCAL_PX, CENTRE_PX], [0.0, 0.0, 1.0]]
    depth = build_depth_net(profile, focal_px=FOCAL_PX, baseline_mm=BASELINE_MM)
    return [
        depth_export(depth, profile, FRESH, K=K, metric=True),  # FrameNets takes metric depth
        pose_export(build_pose_net(profile), profile, FRESH, stride=3),
        seg_export(SegNet(profile), profile, FRESH),
    ]


def fresh_stereo_depth() -> NetExport:
    K = [[FOCAL_PX, 0.0, CENTRE_PX], [0.0, FOCAL_PX, CENTRE_PX], [0.0, 0.0, 1.0]]
    depth = build_depth_net("realtime", focal_px=FOCAL_PX, baseline_mm=BASELINE_MM, eyes=2)
    return depth_export(depth, "realtime", FRESH, K=K, metric=True)


def offline_optimised(path: Path) -> bytes:
    """The model at `path` after onnxruntime's basic-level offline optimisation."""
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
    options.optimized_model_filepath = str(path.with_suffix(".basic.onnx"))
    ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    return Path(options.optimized_model_filepath).read_bytes()


def timed_session(model: bytes | str, threads: int) -> tuple[ort.InferenceSession, float]:
    start = time.perf_counter()
    session = create_session(model, threads=threads)
    return session, (time.perf_counter() - start) * 1e3


def bench_net(
    export: NetExport, path: Path, threads: int, repeats: int, figures: dict
) -> dict[str, float]:
    eyes = model_eyes(export.kind, export.metadata)
    x = parity.graph_input(export.kind, parity.synthetic_frames(1), eyes)
    session, load_ms = timed_session(str(path), threads)
    offline, load_offline_ms = timed_session(offline_optimised(path), threads)
    name = session.get_inputs()[0].name
    xt = torch.from_numpy(x)
    runners = {
        "ort": lambda: session.run(None, {name: x}),
        "ort_offline": lambda: offline.run(None, {name: x}),
        "torch": lambda: export.graph(xt),
    }
    times: dict[str, list[float]] = {k: [] for k in runners}
    with torch.inference_mode():
        for run in runners.values():
            run()
            run()
        for i in range(repeats):
            order = list(runners) if i % 2 == 0 else list(reversed(runners))
            for key in order:
                start = time.perf_counter()
                runners[key]()
                times[key].append((time.perf_counter() - start) * 1e3)
    med = {k: statistics.median(v) for k, v in times.items()}
    return {
        "ort_ms": round(med["ort"], 2),
        "torch_ms": round(med["torch"], 2),
        "ratio": round(med["ort"] / med["torch"], 3),
        "ort_offline_ms": round(med["ort_offline"], 2),
        "load_ms": round(load_ms, 1),
        "load_offline_ms": round(load_offline_ms, 1),
        "parity": {k: float(f"{v:.3g}") for k, v in figures.items()},
    }


def bench_frame_nets(paths: dict[str, Path], threads: int, frames: int) -> dict:
    nets = [load_net(paths[k], k, threads=threads) for k in ("depth", "seg", "pose")]
    camera = nets[0].info["camera"]
    frame_nets = FrameNets(
        *nets,
        refiner=PoseRefiner(camera["K"], camera["baseline_mm"]),
        depth_refiner=StereoRefiner(camera["K"][0][0], camera["baseline_mm"]),
    )
    base = parity.synthetic_frames(4, seed=1).frames_t
    totals = []
    per_net: dict[str, list[float]] = {
        k: [] for k in ("depth", "depth_refine", "seg", "pose", "pose_refine")
    }
    for i in range(frames + 2):
        left = np.roll(base[i % 4], shift=(i, 2 * i), axis=(0, 1))
        right = np.roll(left, shift=-8, axis=1)  # the stereo refinement reads it
        start = time.perf_counter()
        prediction = frame_nets(left, right)
        wall = (time.perf_counter() - start) * 1e3
        if i >= 2:  # the first call has no pose; one more to warm up
            totals.append(wall)
            for k, v in prediction.net_ms.items():
                per_net[k].append(v)
    return {
        "realtime_total_ms": round(statistics.median(totals), 2),
        "realtime_net_ms": {k: round(statistics.median(v), 2) for k, v in per_net.items()},
        "providers": frame_nets.providers,
    }


def bench_in_place(export: NetExport, name: str, variant: str, paths: dict[str, Path],
                   folder: Path, args: argparse.Namespace, figures: dict) -> dict:  # fmt: skip
    """Time `export` alone (into ``figures[name]``) and in the `FrameNets` call in place of
    the net of its kind in `paths`; the call's figures, ``realtime_<variant>_...``."""
    paths = {**paths, export.kind: folder / f"realtime_{name}.onnx"}
    (written,) = export_nets([export], paths)
    figures[name] = bench_net(export, paths[export.kind], args.threads, args.repeats,
                              written.figures)  # fmt: skip
    timed = bench_frame_nets(paths, args.threads, args.frames)
    prefix = f"realtime_{variant}_"
    return {k.replace("realtime_", prefix, 1): v for k, v in timed.items() if k != "providers"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--profiles", default="realtime", help="comma-separated (realtime)")
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--frames", type=int, default=30, help="FrameNets calls timed (30)")
    parser.add_argument("--depth-pose", type=Path, help="a depth-pose checkpoint (with --seg)")
    parser.add_argument("--seg", type=Path, help="a seg checkpoint of the same profile")
    args = parser.parse_args()
    if (args.depth_pose is None) != (args.seg is None):
        parser.error("give both --depth-pose and --seg, or neither")
    torch.set_num_threads(args.threads)
    load_before = os.getloadavg()[0]
    result: dict = {"bench": "nets", "threads": args.threads, "repeats": args.repeats}
    result["torch_omp_wait_policy"] = os.environ["OMP_WAIT_POLICY"]
    result["source"] = "checkpoints" if args.seg else "freshly initialised"
    result["nets"] = {}
    if args.seg:
        exports = nets_of_checkpoint(args.depth_pose) + nets_of_checkpoint(args.seg)
        profiles = {exports[0].metadata["profile"]: exports}
        (seg_flip,) = nets_of_checkpoint(args.seg, seg_flip_average=True)
        (seg_flip4,) = nets_of_checkpoint(args.seg, seg_flip_average=True, seg_flip_vertical=True)
    else:
        profiles = {p: fresh_nets(p) for p in args.profiles.split(",")}
        seg_flip = seg_export(SegNet("realtime"), "realtime", FRESH, flip_average=True)
        seg_flip4 = seg_export(SegNet("realtime"), "realtime", FRESH, flip_average=True,
                               flip_vertical=True)  # fmt: skip
    with tempfile.TemporaryDirectory() as folder:
        for profile, exports in profiles.items():
            paths = {e.kind: Path(folder) / f"{profile}_{e.kind}.onnx" for e in exports}
            written = {w.kind: w.figures for w in export_nets(exports, paths)}
            result["nets"][profile] = {
                e.kind: bench_net(e, paths[e.kind], args.threads, args.repeats, written[e.kind])
                for e in exports
            }
            if profile == "realtime":
                result.update(bench_frame_nets(paths, args.threads, args.frames))
                variants = [("seg_flip", "flip", seg_flip), ("seg_flip4", "flip4", seg_flip4)]
                if not args.seg:
                    variants.append(("depth_stereo", "stereo", fresh_stereo_depth()))
                for name, variant, export in variants:
                    result.update(bench_in_place(export, name, variant, paths, Path(folder), args,
                                                 result["nets"][profile]))  # fmt: skip
    result["targets"] = {"realtime_total_ms": 40, "ratio": 0.75}
    result["load_avg"] = [load_before, os.getloadavg()[0]]
    print(json.dumps(result))


if __name__ == "__main__":
    main()
