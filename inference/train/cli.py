"""`arthromap train depth-pose|seg`: the paper's networks trained on recorded sessions.

Only argparse at module level; torch is imported when a command runs. Numbers out of range are
refused by argparse (`arthromap.cli.number`); the run folder (``--out``) is checked before
anything is read, and a folder made for a run that fails before writing into it is removed
again, so that a refused run leaves nothing behind.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from inference.train.config import DictConfig


def register(subparsers: argparse._SubParsersAction) -> None:
    from arthromap.cli import command_group, number

    train = command_group(subparsers, "train", "train the depth+pose and segmentation networks")
    dp = train.add_parser(
        "depth-pose",
        help="depth+pose: self-supervised photometric + supervised pose loss",
        description="Train the depth and pose nets jointly on recorded sessions (printed-phantom "
        "look, with tracker poses). Runs on the CPU or, under torchrun, on several processes.",
    )
    _common(dp)
    views = dp.add_mutually_exclusive_group()
    views.add_argument(
        "--stereo",
        dest="stereo",
        action="store_const",
        const=True,
        help="warp the right image too (known baseline; default)",
    )
    views.add_argument(
        "--mono",
        dest="stereo",
        action="store_const",
        const=False,
        help="warp only the next left image",
    )
    dp.add_argument(
        "--stereo-input",
        action=argparse.BooleanOptionalAction,
        help="the stereo depth net: both rectified eyes in, a correlation cost volume (off: the "
        "mono net, the left eye alone)",
    )
    dp.add_argument(
        "--self-supervised-only", action="store_true", help="no pose loss (the paper's baseline)"
    )
    dp.add_argument("--stride", type=number(int, least=1), help="frames between t and t+1 (3)")
    dp.add_argument(
        "--pose-input-scale",
        type=number(float, above=0),
        metavar="SCALE",
        help="the pose net resizes its pair by this factor inside its graph, at most 1 "
        "(default: the profile's; realtime 0.5, 128² from 256²)",
    )
    dp.add_argument(
        "--pose-filter-s",
        type=number(float, least=0),
        help="Gaussian window (s) of the tracker-pose smoothing for the targets (0.15)",
    )
    dp.add_argument(
        "--angle-lever-mm",
        type=number(float, above=0),
        help="the pose loss's angle terms as the displacement at this distance, mm (1: the "
        "paper's radians)",
    )
    dp.add_argument(
        "--hints",
        action=argparse.BooleanOptionalAction,
        help="Depth Hints: classical stereo matches as proxy labels where they warp better (off)",
    )
    dp.add_argument(
        "--full-resolution",
        action=argparse.BooleanOptionalAction,
        help="judge every scale at the input size, as Monodepth2 (off: at its own size)",
    )
    dp.add_argument(
        "--depth-truth",
        type=number(float, least=0),
        metavar="WEIGHT",
        help="weight of a supervised depth term (log-depth L1) on the sessions that keep true "
        "depth, as a printed phantom's model rendered at the tracked pose gives it; never on "
        "--self-supervised-sessions (0: off)",
    )
    dp.add_argument(
        "--self-supervised-sessions",
        nargs="+",
        metavar="NAME",
        help="sessions among --data that give self-supervised samples only (every frame pair, "
        "no pose loss): unlabelled target-domain video",
    )
    dp.add_argument(
        "--init",
        type=Path,
        metavar="CHECKPOINT",
        help="start from this depth-pose checkpoint's nets (fine-tuning)",
    )
    dp.add_argument(
        "--pose-only",
        action="store_true",
        default=None,
        help="the pose stage: train the pose net alone on the supervised pose loss, keeping "
        "the depth net of --init, or from scratch without --init (its depth net then stays "
        "untrained: export --net pose); a step costs ~1/20 of a joint one",
    )
    dp.add_argument(
        "--reversed-pairs",
        action=argparse.BooleanOptionalAction,
        help="--pose-only: also take every pair backwards, with the inverse motion (off)",
    )
    dp.add_argument(
        "--encoder-weights",
        type=Path,
        metavar="FILE",
        help="torchvision ResNet state dict for the encoders (paper profile)",
    )
    dp.set_defaults(handler=_depth_pose)

    seg = train.add_parser(
        "seg",
        help="segmentation: the spectral U-Net with cross-entropy and SGD",
        description="Train the segmentation net on sessions with ground-truth labels "
        "(cadaver-like look, in-distribution as in the paper).",
    )
    _common(seg)
    seg.add_argument(
        "--no-augment",
        dest="augment",
        action="store_false",
        default=None,
        help="without the 6x augmentation",
    )
    seg.add_argument("--momentum", type=number(float, least=0), help="SGD momentum, < 1 (0.9)")
    seg.add_argument(
        "--freeze-batch-norm",
        action="store_true",
        default=None,
        help="BatchNorm statistics estimated once over the training samples, then fixed "
        "(the net trains as it runs; off)",
    )
    seg.add_argument(
        "--init",
        type=Path,
        metavar="CHECKPOINT",
        help="start from this seg checkpoint's net (fine-tuning, e.g. on more sessions)",
    )
    seg.add_argument(
        "--dice-weight",
        type=number(float, least=0),
        metavar="W",
        help="add W times a soft Dice loss over the tissues to the cross-entropy (0)",
    )
    seg.set_defaults(handler=_seg)


def _common(p: argparse.ArgumentParser) -> None:
    from arthromap.cli import number

    p.add_argument("--data", nargs="+", type=Path, metavar="SESSION", help="recorded sessions")
    p.add_argument("--out", type=Path, help="new run folder")
    p.add_argument(
        "--resume",
        type=Path,
        metavar="RUN_DIR",
        help="continue the run in this folder (its config; --epochs may extend it)",
    )
    p.add_argument("--profile", choices=("realtime", "paper"), help="network sizes (realtime)")
    p.add_argument("--epochs", type=number(int, least=1))
    p.add_argument("--batch-size", type=number(int, least=1))
    p.add_argument("--lr", type=number(float, above=0), help="learning rate (peak with cosine)")
    p.add_argument(
        "--schedule",
        choices=("step", "cosine"),
        help="step: x0.1 every lr-step epochs (default); cosine: warm-up, then cosine to 0",
    )
    p.add_argument("--warmup-steps", type=number(int, least=0),
                   help="--schedule cosine: steps of linear warm-up (0)")  # fmt: skip
    p.add_argument(
        "--device",
        choices=("auto", "cpu", "cuda"),
        help="auto: a CUDA GPU when torch sees one, else the CPU (default)",
    )
    p.add_argument("--seed", type=number(int, least=0),
                   help="data order, initialisation and augmentation (0)")  # fmt: skip
    p.add_argument(
        "--val-sessions",
        nargs="+",
        metavar="NAME",
        help="whole sessions (folder names among --data) for validation; default: "
        "every 4th block of 3 s of each session, with a guard gap around it",
    )
    p.add_argument("--val-block-s", type=number(float, above=0),
                   help="validation by time: blocks of this many seconds (3)")  # fmt: skip
    p.add_argument("--val-every", type=number(int, least=2),
                   help="every N-th block is validation (4)")  # fmt: skip
    p.add_argument("--max-steps", type=number(int, least=1),
                   help="batches per epoch (default: all)")  # fmt: skip
    p.add_argument(
        "--threads",
        type=number(int, least=1),
        metavar="N",
        help="torch intra-op threads (default: torch's; 1 is faster on a busy CPU)",
    )


def _overrides(args: argparse.Namespace, names: tuple[str, ...]) -> dict:
    out = {}
    for name in names:
        value = getattr(args, name, None)
        if value is not None:
            out[name] = tuple(value) if isinstance(value, list) else value
    return out


COMMON = (
    "profile",
    "epochs",
    "batch_size",
    "lr",
    "schedule",
    "warmup_steps",
    "device",
    "seed",
    "val_sessions",
    "val_block_s",
    "val_every",
    "max_steps",
)


def _run(
    args: argparse.Namespace,
    kind: str,
    config_cls: type[DictConfig],
    names: tuple[str, ...],
    train: Callable[..., object],
) -> int:
    import torch

    from capture.errors import CaptureError
    from inference.errors import InferenceError
    from inference.train.checkpoint import load_checkpoint
    from inference.train.run import CHECKPOINT, check_new_run, session_digest

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    try:
        overrides = _overrides(args, names)
        if args.resume is None and args.out is not None:
            check_new_run(args.out)  # before any input is read
        if args.resume is not None:
            if args.out is not None and args.out.resolve() != args.resume.resolve():
                raise InferenceError(f"--resume continues {args.resume} in place; drop --out")
            state = load_checkpoint(args.resume / CHECKPOINT, kind=kind)
            config = config_cls.from_dict(state["config"]).as_dict()  # lists, as JSON has them
            asked = config_cls.from_dict({**config, **overrides}).as_dict()
            changed = {
                k: asked[k]
                for k in overrides
                if k not in ("epochs", "device") and asked[k] != config[k]
            }
            if changed:
                raise InferenceError(f"--resume keeps the run's config; cannot change {changed}")
            config.update(overrides)
            sessions = args.data or [Path(d["path"]) for d in state["data"]]
            now = [session_digest(Path(p))["sha256"] for p in sessions]
            if now != [d["sha256"] for d in state["data"]]:
                raise InferenceError(
                    f"the sessions differ from those {args.resume} was trained on "
                    f"({[d['path'] for d in state['data']]}, see its data.json)"
                )
            out, resume = args.resume, state
        else:
            if not args.data or args.out is None:
                raise InferenceError("give --data SESSION... and --out RUN_DIR (or --resume)")
            config, sessions, out, resume = overrides, args.data, args.out, None
        config_obj = config_cls.from_dict(config)
        if resume is None:
            _in_new_run(out, lambda: train(config_obj, sessions, out, resume=None))
        else:
            train(config_obj, sessions, out, resume=resume)
    except (InferenceError, CaptureError) as exc:
        print(f"arthromap train {kind}: {exc}", file=sys.stderr)
        return 2
    print(f"run folder: {out}")
    return 0


def _in_new_run(out: Path, work: Callable[[], object]) -> None:
    """`work()` in the new run folder `out`, made here (`prepare_new`); if the work fails
    before writing anything into it (a session that does not read, an empty split), the folder
    is removed again: only when it is empty, and only when it was made here."""
    from inference.train.run import prepare_new

    made = not out.exists()
    prepare_new(out)
    try:
        work()
    except BaseException:
        if made:
            with contextlib.suppress(OSError):  # not empty: what the run wrote stays
                out.rmdir()
        raise


def _depth_pose(args: argparse.Namespace) -> int:
    from inference.train.depth_pose import DepthPoseConfig, train_depth_pose

    if args.self_supervised_only:
        args.supervised = False
    for name in ("encoder_weights", "init"):
        if getattr(args, name) is not None:
            setattr(args, name, str(getattr(args, name)))
    names = (*COMMON, "stereo", "stereo_input", "supervised", "stride", "pose_input_scale",
             "pose_filter_s", "encoder_weights", "angle_lever_mm", "hints", "full_resolution",
             "depth_truth", "self_supervised_sessions", "init", "pose_only",
             "reversed_pairs")  # fmt: skip
    return _run(args, "depth-pose", DepthPoseConfig, names, train_depth_pose)


def _seg(args: argparse.Namespace) -> int:
    from inference.train.seg import SegConfig, train_seg

    if args.init is not None:
        args.init = str(args.init)
    return _run(
        args,
        "seg",
        SegConfig,
        (*COMMON, "augment", "momentum", "init", "freeze_batch_norm", "dice_weight"),
        train_seg,
    )
