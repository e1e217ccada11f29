"""`arthromap export`: a trained checkpoint → ONNX models for `inference.runtime`, checked
against torch before anything is written.

Only argparse at module level; torch and onnx are imported when the command runs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    from arthromap.cli import number

    p = subparsers.add_parser(
        "export",
        help="export a trained checkpoint's nets to ONNX (with a parity check against torch)",
        description="A depth-pose checkpoint gives OUT_depth.onnx and OUT_pose.onnx (or the one "
        "--net names), a seg checkpoint OUT itself. Inputs: float32 RGB in [0, 1] (uint8 / "
        "255) of the rectified left camera (a stereo depth net: left and right stacked on "
        "channels), 256x256, any batch size. Nothing is written unless "
        "every net matches torch (depth within 0.01 mm, pose within 1e-4, labels on 99.9 % of "
        "pixels).",
    )
    p.add_argument("checkpoint", type=Path, metavar="CHECKPOINT", help="a run's best.pt")
    p.add_argument("--out", type=Path, required=True, metavar="MODEL.onnx")
    p.add_argument("--net", choices=("depth", "pose", "seg"), help="only this net")
    # 17: inference.export.onnx_export.MIN_OPSET (a module that imports torch and onnx)
    p.add_argument("--opset", type=number(int, least=17), default=17,
                   help="ONNX opset, >= 17 (17)")  # fmt: skip
    p.add_argument(
        "--parity-session",
        type=Path,
        metavar="SESSION",
        help="compare on this recorded session's frames (default: synthetic frames)",
    )
    p.add_argument(
        "--seg-flip-average",
        action="store_true",
        help="a seg net's probabilities averaged over the image and its mirror image (a second "
        "pass, in the same batch)",
    )
    p.add_argument(
        "--seg-flip-vertical",
        action="store_true",
        help="with --seg-flip-average: also over the upside-down image and its mirror image "
        "(four passes, in one batch)",
    )
    p.add_argument("--force", action="store_true", help="replace existing model files")
    p.set_defaults(handler=_export)


def _export(args: argparse.Namespace) -> int:
    import torch

    from inference.errors import InferenceError
    from inference.export.onnx_export import export_checkpoint

    torch.set_num_threads(1)  # the parity batch is small; 2 threads thrash on a busy 2-core box
    try:
        written = export_checkpoint(
            args.checkpoint,
            args.out,
            net=args.net,
            opset=args.opset,
            force=args.force,
            parity_session=args.parity_session,
            seg_flip_average=args.seg_flip_average,
            seg_flip_vertical=args.seg_flip_vertical,
        )
    except InferenceError as exc:
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)  # one line
        return 1
    for w in written:
        figures = ", ".join(f"{k} {v:.3g}" for k, v in w.figures.items())
        print(f"wrote {w.path} ({w.kind}; parity: {figures})")
    return 0
