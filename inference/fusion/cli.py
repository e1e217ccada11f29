"""`arthromap fuse`: recorded sessions → chunked semantic 3D maps (see
`inference.fusion.offline`).

Only argparse (and the numpy-only source registries, for the choices) when the parser is
built: the handler imports the work, and Open3D, when it runs.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    from arthromap.cli import number
    from inference.fusion.network import add_depth_gate_options, add_refinement_options
    from inference.fusion.sources import DEPTH_SOURCES, POSE_SOURCES

    fuse = subparsers.add_parser(
        "fuse", help="fuse recorded sessions into chunked semantic 3D maps (PLY, PNG, JSON)",
        description="Fuse each session's depth, labels and poses into a semantic TSDF, one map "
        "per chunk of frames: labelled PLY meshes and point clouds, pictures of each map, a "
        "trajectory figure and the figures (map scores for simulated sessions) as JSON.",
    )  # fmt: skip
    fuse.add_argument("sessions", nargs="+", type=Path, metavar="SESSION")
    fuse.add_argument("--out", type=Path, required=True, help="output folder (new or empty)")
    fuse.add_argument("--pose", choices=sorted(POSE_SOURCES), default="tracker",
                      help="camera poses: tracker (recorded; default), network (the pose net "
                      "chained at its stride), hybrid (tracker, gaps bridged by the pose net) "
                      "or gt (simulated truth)")  # fmt: skip
    fuse.add_argument("--depth", choices=sorted(DEPTH_SOURCES), default="network",
                      help="depth and labels: network (the depth and segmentation nets; "
                      "default) or gt (simulated truth)")  # fmt: skip
    fuse.add_argument("--models", type=Path, default=None, metavar="DIR",
                      help="the networks: one *_depth.onnx, *_seg.onnx and *_pose.onnx; "
                      "default the shipped models/")  # fmt: skip
    add_refinement_options(fuse)
    add_depth_gate_options(fuse)
    fuse.add_argument("--bridge-frames", type=number(int, least=0), default=25, metavar="N",
                      help="--pose hybrid: the longest tracking gap bridged by the pose net, "
                      "frames; default 25 (1 s)")  # fmt: skip
    fuse.add_argument("--chunk", type=number(int, least=1), default=100, metavar="N",
                      help="frames a chunk (the paper: 70–200); default 100")  # fmt: skip
    fuse.add_argument("--voxel-mm", type=number(float, above=0), default=0.25, metavar="V",
                      help="voxel edge in mm (0.25–0.5); default 0.25")  # fmt: skip
    fuse.add_argument(
        "--jobs",
        type=number(int, least=1),
        default=1,
        metavar="J",
        help="sessions fused at once, each in its own process; default 1",
    )
    fuse.add_argument(
        "--threads",
        type=number(int, least=1),
        default=None,
        metavar="T",
        help="Open3D/OpenCV threads per session; default: cores / jobs",
    )
    fuse.add_argument(
        "--colour",
        choices=("class", "image"),
        default="class",
        help="PLY and picture colours: class (paper colours) or image",
    )
    fuse.add_argument(
        "--no-eval", action="store_true", help="do not score simulated sessions against the phantom"
    )
    fuse.add_argument("--force", action="store_true",
                      help="write into a non-empty --out (replaces only earlier maps of the "
                      "same sessions; never deletes anything else)")  # fmt: skip
    fuse.set_defaults(handler=run_fuse)


def run_fuse(args: argparse.Namespace) -> int:
    from capture.errors import CaptureError
    from inference.errors import InferenceError
    from inference.fusion.chunks import ChunkPolicy
    from inference.fusion.network import depth_gate
    from inference.fusion.offline import FuseConfig, fuse_sessions
    from inference.fusion.volume import VolumeConfig

    threads = args.threads or max(1, (os.cpu_count() or 1) // args.jobs)
    try:
        config = FuseConfig(pose=args.pose, depth=args.depth,
                            models=None if args.models is None else str(args.models),
                            bridge_frames=args.bridge_frames,
                            refine_pose=not args.no_pose_refine,
                            refine_depth=not args.no_depth_refine,
                            volume=VolumeConfig(voxel_mm=args.voxel_mm, threads=threads),
                            gate=depth_gate(args),
                            policy=ChunkPolicy(max_frames=args.chunk), colour=args.colour,
                            evaluate=not args.no_eval, threads=threads)  # fmt: skip
        summary = fuse_sessions(args.sessions, args.out, config, jobs=args.jobs,
                                force=args.force, progress_to=sys.stderr)  # fmt: skip
    except (InferenceError, CaptureError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    failed = 0
    for figures in summary["sessions"]:
        if "error" in figures:
            failed += 1
            print(f"error: {figures['error']}", file=sys.stderr)
            continue
        skipped = ", ".join(f"{n} {r}" for r, n in figures["skipped"].items() if n) or "none"
        line = (f"{figures['session']}: {len(figures['chunks'])} chunks, {figures['fused']}/"
                f"{figures['frames']} frames fused (skipped: {skipped})")  # fmt: skip
        print(f"{line} → {figures['out']}")
        for extra in _figure_lines(figures):
            print(f"  {extra}")
    return 1 if failed else 0


def _figure_lines(figures: dict) -> list[str]:
    """The figures worth a line under a session's: bridged frames, stereo agreement,
    trajectory error (with no motion's beside it) and map scores, those it has."""
    lines = []
    config = figures.get("config") or {}
    too_little = (figures.get("skipped") or {}).get("little_depth", 0)
    if too_little and config.get("depth") == "network" and config.get("gate"):
        lines.append(f"{too_little} frames had too little depth within the depth gate's "
                     f"{config['gate']['max_depth_mm']:.1f} mm (--max-depth-mm)")  # fmt: skip
    if figures.get("bridged"):
        lines.append(f"bridged by the pose net: {figures['bridged']} frames")
    agreement = figures.get("stereo_agreement") or {}
    if agreement.get("abs_rel") is not None:
        line = (f"stereo agreement: abs-rel {agreement['abs_rel']:.3f} against SGBM on "
                f"{agreement['share']:.1%} of pixels")  # fmt: skip
        if "test_vs_truth_abs_rel" in agreement:
            line += (f" (against truth there: depth {agreement['test_vs_truth_abs_rel']:.3f}, "
                     f"SGBM {agreement['sgbm_vs_truth_abs_rel']:.3f})")  # fmt: skip
        lines.append(line)
    error = figures.get("trajectory_error") or {}
    if "ate_mm" in error:
        lines.append(f"ATE per {error['chunk_frames']} frames: {error['ate_mm']:.3f} mm "
                     f"(no motion: {error['no_motion_ate_mm']:.3f} mm), drift "
                     f"{error['drift_mm']:.3f} mm")  # fmt: skip
    overall = (figures.get("evaluation") or {}).get("overall")
    if overall:
        lines.append(
            f"map: Chamfer {overall['chamfer_mm']:.3f} mm, F@0.5 mm "
            f"{overall['fscore']['0.5']:.3f}, labels {overall['label_accuracy']:.3f}"
        )
    return lines
