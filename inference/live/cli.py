"""`arthromap live`: real-time semantic mapping from the rig, or from the simulated one (see
`inference.live.pipeline`).

Only argparse when the parser is built: the handler imports the work, and onnxruntime and
Open3D, when it runs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from arthromap.cli import number
from inference.fusion.network import add_depth_gate_options, add_refinement_options
from inference.fusion.sources import DEPTH_SOURCES, POSE_SOURCES


def register(subparsers: argparse._SubParsersAction) -> None:
    live = subparsers.add_parser(
        "live", help="real-time semantic 3D mapping from the rig (or the simulated one)",
        description="Devices -> sync -> rectification -> ONNX depth, segmentation and pose -> "
        "semantic TSDF -> labelled 3D maps, while the camera moves. Writes the chunk maps (PLY) "
        "as they close and, at the end (also after Ctrl-C), pictures of the maps, the "
        "trajectory, a timing table and the figures (report.md, figures.json).",
    )  # fmt: skip
    source = live.add_mutually_exclusive_group(required=True)
    source.add_argument(
        "--sim",
        action="store_true",
        help="the simulated rig (its frames rendered ahead once, into a cache)",
    )
    source.add_argument(
        "--config",
        type=Path,
        metavar="RIG.toml",
        help="the real rig of this file (see capture/rigs/example.toml)",
    )
    source.add_argument("--replay", type=Path, metavar="SESSION",
                        help="a recorded session, its frames and tracker samples played at the "
                        "recorded pace (--speed X: X times it) through the same pipeline, "
                        "with the session's own calibration")  # fmt: skip
    live.add_argument("--seconds", type=number(float, above=0), default=None,
                      help="--sim: seconds of camera frames (default 10); --config: seconds to "
                      "run from the camera's first frame (default: until Ctrl-C); --replay: "
                      "seconds of the session (default: all)")  # fmt: skip
    live.add_argument("--models", type=Path, default=None, metavar="DIR",
                      help="folder with one *_depth.onnx, *_seg.onnx and *_pose.onnx (default: "
                      "the shipped models/)")  # fmt: skip
    add_refinement_options(live)
    add_depth_gate_options(live)
    live.add_argument(
        "--calib",
        type=Path,
        default=None,
        metavar="DIR",
        help="calibration folder (required with --config; --sim default: the "
        "simulated rig's true calibration, written to OUT/calibration)",
    )
    live.add_argument("--out", type=Path, required=True, help="output folder (new or empty)")
    live.add_argument("--pose", choices=tuple(POSE_SOURCES), default="tracker",
                      help="camera poses: tracker (default), network (the pose net chained at "
                      "its stride), hybrid (tracker gaps bridged by it) or gt (simulation or "
                      "a replay with truth)")  # fmt: skip
    live.add_argument("--depth", choices=tuple(DEPTH_SOURCES), default="network",
                      help="depth and labels: network (default) or gt (simulation or a replay "
                      "with truth)")  # fmt: skip
    live.add_argument(
        "--chunk",
        type=number(int, least=1),
        default=100,
        metavar="N",
        help="frames a chunk map (default 100)",
    )
    live.add_argument("--force", action="store_true",
                      help="write into a non-empty --out (replaces only an earlier live run's "
                      "maps and report)")  # fmt: skip
    outputs = live.add_argument_group("live outputs")
    outputs.add_argument("--igtl", metavar="[HOST:]PORT", default=None,
                         help="serve the run over OpenIGTLink (3D Slicer's OpenIGTLinkIF, "
                         "PLUS): poses, images, depth, labels and chunk maps, on 127.0.0.1 "
                         "unless HOST is given (Slicer's default port: 18944)")  # fmt: skip
    outputs.add_argument("--viewer", metavar="FILE.rrd|serve[:[HOST:]PORT]", default=None,
                         help="a live 3D view through rerun: into a recording (rerun FILE.rrd) "
                         "or served to viewers that connect (default 127.0.0.1:9876); needs "
                         "the extra: pip install -e '.[viewer]'. (--view N is the simulated "
                         "rig's viewpoint)")  # fmt: skip
    sim = live.add_argument_group("simulated rig (--sim)")
    sim.add_argument(
        "--look",
        choices=("cadaver", "printed"),
        default="cadaver",
        help="the knee's look (default cadaver, the networks' test domain)",
    )
    sim.add_argument("--seed", type=int, default=0, help="the knee's seed (default 0)")
    sim.add_argument("--motion", metavar="portal|sweep", default=None,
                     help="portal: a slow sweep around the view; sweep: the same path sped up "
                     "to --speed (default: sweep at 10 mm/s)")  # fmt: skip
    sim.add_argument("--speed", metavar="MM_S|X", default=None,
                     help="--sim --motion sweep: mm/s; --replay: the pace, X times the recorded "
                     "(default 1)")  # fmt: skip
    sim.add_argument("--view", metavar="N", default=None, help="suggested view (default 0)")
    sim.add_argument("--amplitude", metavar="MM", default=None, help="sweep amplitude, mm")
    sim.add_argument(
        "--tracker-noise",
        metavar="MM,DEG",
        default=None,
        help="Aurora noise, RMS position mm and angle degrees (default 0.5,0.3)",
    )
    sim.add_argument(
        "--cache",
        type=Path,
        default=None,
        metavar="DIR",
        help="render cache root (default $XDG_CACHE_HOME/arthromap/render)",
    )
    live.set_defaults(handler=run_live_command)


def run_live_command(args: argparse.Namespace) -> int:
    import cv2

    from capture.errors import CaptureError
    from capture.record_cli import OptionError, sim_motion_overrides
    from hw.endoscope.errors import EndoscopeError
    from hw.ndi.errors import NdiError
    from hw.sim.errors import SimError
    from inference.errors import InferenceError
    from inference.fusion.chunks import ChunkPolicy
    from inference.fusion.network import SHIPPED_MODELS, depth_gate
    from inference.live.pipeline import LiveConfig
    from inference.live.replay import REPLAY_FUSION_QUEUE
    from inference.live.run import live_outputs, run_live

    try:
        sim = None
        replay_speed = 1.0
        if args.sim:
            from hw.sim.rig import RigConfig

            if args.motion is None and args.speed is None:
                args.motion, args.speed = "sweep", "10"
            sim = RigConfig(look=args.look, seed=args.seed, **sim_motion_overrides(args))
        else:
            options = ("cache", "tracker_noise", "motion", "view", "amplitude")
            options += () if args.replay is not None else ("speed",)
            given = [o for o in options if getattr(args, o) is not None]
            if given:
                raise OptionError(f"--{given[0].replace('_', '-')}: only with --sim")
            if args.replay is not None and args.speed is not None:
                try:
                    replay_speed = number(float, above=0)(args.speed)
                except argparse.ArgumentTypeError as exc:
                    raise OptionError(f"--speed: {exc}") from exc
        config = LiveConfig(pose=args.pose, depth=args.depth,
                            seconds=None if args.sim else args.seconds,
                            policy=ChunkPolicy(max_frames=args.chunk),
                            refine_pose=not args.no_pose_refine,
                            refine_depth=not args.no_depth_refine, gate=depth_gate(args),
                            fusion_queue=REPLAY_FUSION_QUEUE if args.replay else 1)  # fmt: skip
        with live_outputs(args.igtl, args.viewer, force=args.force) as outputs:
            figures = run_live(args.out, config, sim=sim, seconds=args.seconds or 10.0,
                               rig_file=args.config, replay=args.replay, speed=replay_speed,
                               calibration_dir=args.calib,
                               models=args.models or SHIPPED_MODELS, cache_root=args.cache,
                               force=args.force, outputs=outputs)  # fmt: skip
    except (InferenceError, CaptureError, NdiError, EndoscopeError, SimError, OptionError,
            cv2.error, OSError) as exc:  # fmt: skip
        print(f"error: {exc}", file=sys.stderr)
        return 1
    s = figures["summary"]
    line = (f"{args.out}: {s['chunks']} chunk maps; {s['input_fps']:.1f} fps in, "
            f"{s['processed_fps']:.1f} fps fused, latency p95 {s['latency_ms_p95']:.0f} ms, "
            f"tracker frames lost {s['tracker_lost']}")  # fmt: skip
    if "chamfer_mm" in s:
        line += f"; Chamfer {s['chamfer_mm']:.3f} mm, labels {s['label_acc']:.3f}"
    print(line)
    igtl, viewer = figures["outputs"].get("igtl"), figures["outputs"].get("viewer")
    if igtl is not None:
        print(f"igtl: {igtl['clients']} clients, {igtl['messages_sent']} messages sent, "
              f"{igtl['dropped']} not delivered (skipped for newer ones or lost)")  # fmt: skip
    if viewer is not None:
        print(f"viewer: {viewer['target']}: {viewer['frames']} frames, {viewer['chunks']} "
              f"chunk maps, {viewer['view_ms']['mean']:.1f} ms a frame")  # fmt: skip
    print(f"report: {args.out / 'report.md'}")
    if figures["state"] == "failed":
        print(f"error: {figures['error']}", file=sys.stderr)
        return 1
    return 0
