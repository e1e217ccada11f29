"""`arthromap evaluate`: trained checkpoints scored against a simulated session's truth.

Only argparse at module level; torch is imported when the command runs.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    from arthromap.cli import number

    p = subparsers.add_parser(
        "evaluate",
        help="score trained nets on simulated sessions (depth, pose, segmentation)",
        description="Depth (abs-rel, sq-rel, RMSE mm, δ<1.25; metric), pose (ATE after SE(3) "
        "alignment, per chunk, RPE; TUM files for evo) and segmentation (IoU, mIoU, confusion) "
        "against the sessions' ground truth.",
    )
    p.add_argument("--data", nargs="+", type=Path, required=True, metavar="SESSION")
    p.add_argument(
        "--depth-pose", type=Path, metavar="CHECKPOINT", help="a depth-pose run's checkpoint.pt"
    )
    p.add_argument("--seg", type=Path, metavar="CHECKPOINT", help="a seg run's checkpoint.pt")
    p.add_argument(
        "--seg-flip-average",
        action="store_true",
        help="score the seg net's labels averaged over each image and its mirror image (as "
        "export --seg-flip-average runs it)",
    )
    p.add_argument(
        "--seg-flip-vertical",
        action="store_true",
        help="with --seg-flip-average: over the upside-down images too (as export "
        "--seg-flip-vertical runs it)",
    )
    p.add_argument("--chunk", type=number(int, least=2), default=100,
                   help="frames per ATE chunk, >= 2 (100)")  # fmt: skip
    p.add_argument("--out", type=Path, required=True, help="new folder for the figures")
    p.add_argument("--threads", type=number(int, least=1), metavar="N",
                   help="torch intra-op threads")  # fmt: skip
    p.set_defaults(handler=_evaluate)


def _evaluate(args: argparse.Namespace) -> int:
    import torch

    from capture.errors import CaptureError
    from inference.errors import InferenceError
    from inference.evaluate.run import evaluate

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    try:
        result = evaluate(
            args.data,
            args.out,
            depth_pose_ckpt=args.depth_pose,
            seg_ckpt=args.seg,
            chunk=args.chunk,
            seg_flip_average=args.seg_flip_average,
            seg_flip_vertical=args.seg_flip_vertical,
        )
    except (InferenceError, CaptureError) as exc:
        print(f"arthromap evaluate: {exc}", file=sys.stderr)
        return 2
    for s in result["sessions"]:
        summary = {"session": s["session"]}
        if "depth" in s:
            summary["abs_rel"] = round(s["depth"]["abs_rel"], 4)
            summary["rmse_mm"] = round(s["depth"]["rmse_mm"], 3)
            summary["abs_rel_refined"] = round(s["depth_refined"]["abs_rel"], 4)
        if "pose" in s:
            summary["ate_mm"] = round(s["pose"]["ate"]["rmse_mm"], 3)
            summary["ate_chunk_mm"] = round(s["pose"]["ate_per_chunk"]["mean_rmse_mm"], 3)
            for name, key in (("net", "pose"), ("refined", "pose_refined")):
                if key not in s:
                    continue
                rpe, still = s[key]["rpe"], s[key]["rpe_no_motion"]
                mm, deg = rpe["rmse_mm"], rpe["rmse_deg"]
                summary[f"rpe_{name}"] = (
                    f"{mm:.3f} mm ({mm / still['rmse_mm']:.2f}x no motion), "
                    f"{deg:.3f} deg ({deg / still['rmse_deg']:.2f}x)"
                )
        if "seg" in s:
            summary["miou"] = round(s["seg"]["miou"], 4)
        if s["seen_by"]:
            summary["seen_by"] = [f"{seen['kind']} ({seen['role']})" for seen in s["seen_by"]]
        print(json.dumps(summary))
    print(f"figures: {args.out / 'figures.json'}")
    return 0
