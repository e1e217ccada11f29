"""Training checkpoints: one file holding everything a run needs to resume exactly.

A checkpoint is a dict of tensors, numbers, strings and containers of them (so it loads with
``torch.load(..., weights_only=True)``): ``kind`` ("depth-pose" or "seg"), ``profile``,
``config`` (the run's config as a dict), ``run_id``, ``epoch`` (epochs completed), ``step``,
``models`` (name → state dict), ``optimizer``, ``scheduler``, ``rng`` (the CPU torch RNG
state), ``history`` (per-epoch losses), ``data`` (the sessions and their checksums), ``format``
(this module's version); a depth-pose checkpoint also holds ``rectified`` (the training
sessions' rectified ``K`` and ``baseline_mm``, and whether training fixed the scale, ``metric``).
Written atomically: a temporary file in the same folder, fsync, rename.

This module is the one reader of checkpoints: training (``--resume``), `inference.evaluate` and
`inference.export` all load them here, the nets included (`load_depth_pose`, `load_seg`).
"""

from __future__ import annotations

import io
import zipfile
from pathlib import Path
from typing import Any

import torch

from inference.atomic import write_bytes_atomic
from inference.errors import InferenceDataError, InferenceUsageError, torch_load_reason

FORMAT = 1
KINDS = ("depth-pose", "seg")
REQUIRED = (
    "format",
    "kind",
    "profile",
    "config",
    "run_id",
    "epoch",
    "step",
    "models",
    "optimizer",
    "scheduler",
    "rng",
    "history",
    "data",
)

# The types `load_checkpoint` holds the fields to (those it does not name are torch's own).
FIELD_TYPES = {"kind": str, "profile": str, "config": dict, "run_id": str, "epoch": int,
               "step": int, "models": dict, "history": list, "data": list}  # fmt: skip


def save_checkpoint(path: str | Path, state: dict[str, Any]) -> None:
    """Write `state` (see module) to `path` atomically."""
    path = Path(path)
    state = {"format": FORMAT, **state}
    missing = [k for k in REQUIRED if k not in state]
    if missing:
        raise InferenceUsageError(f"checkpoint state lacks {missing}")
    buffer = io.BytesIO()
    torch.save(state, buffer)
    write_bytes_atomic(path, buffer.getvalue())


def load_checkpoint(
    path: str | Path, *, kind: str | None = None, profile: str | None = None
) -> dict[str, Any]:
    """The checkpoint at `path`, loaded with ``weights_only=True`` and checked: its keys, the
    types of its fields (`FIELD_TYPES`), its `kind` and, when given, its `profile`. Errors name
    the file and what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise InferenceDataError(f"{path}: no such checkpoint file")
    if not zipfile.is_zipfile(path):
        raise InferenceDataError(
            f"{path}: not a readable checkpoint (not a zip archive, as torch.save writes)"
        )
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a damaged or foreign file
        raise InferenceDataError(
            f"{path}: not a readable checkpoint ({torch_load_reason(exc)})"
        ) from exc
    if not isinstance(state, dict) or any(k not in state for k in REQUIRED):
        have = sorted(state) if isinstance(state, dict) else type(state).__name__
        raise InferenceDataError(f"{path}: not an arthromap checkpoint (keys {have})")
    if state["format"] != FORMAT:
        raise InferenceDataError(
            f"{path}: checkpoint format {state['format']}, this version reads {FORMAT}"
        )
    for name, wanted in FIELD_TYPES.items():
        if not isinstance(state[name], wanted) or isinstance(state[name], bool):
            raise InferenceDataError(f"{path}: field {name}: expected {wanted.__name__}, got "
                                     f"{type(state[name]).__name__}")  # fmt: skip
    if not all(isinstance(d, dict) and {"path", "sha256"} <= set(d) for d in state["data"]):
        raise InferenceDataError(f"{path}: field data: expected sessions with path and sha256")
    if kind is not None and state["kind"] != kind:
        raise InferenceUsageError(f"{path}: a {state['kind']} checkpoint, not {kind}")
    if profile is not None and state["profile"] != profile:
        raise InferenceUsageError(
            f"{path}: a checkpoint of profile {state['profile']!r}, not {profile!r}"
        )
    return state


def load_depth_pose(path: str | Path) -> tuple[dict[str, Any], torch.nn.Module, torch.nn.Module]:
    """The state and the depth and pose nets (eval mode) of a depth-pose checkpoint; an
    `InferenceDataError` naming the file and the field that does not hold what the nets need."""
    from inference.train.depth_pose import DepthPoseConfig, build_nets

    path = Path(path)
    state = load_checkpoint(path, kind="depth-pose")
    config = DepthPoseConfig.from_dict({**state["config"], "encoder_weights": None})
    try:
        rect = state["rectified"]
        focal_px, baseline_mm = float(rect["K"][0][0]), float(rect["baseline_mm"])
    except (KeyError, IndexError, TypeError, ValueError) as exc:
        raise InferenceDataError(
            f"{path}: field rectified: expected K (3×3) and baseline_mm, got "
            f"{state.get('rectified')!r:.80}"
        ) from exc
    depth_net, pose_net = build_nets(config, focal_px=focal_px, baseline_mm=baseline_mm)
    load_weights(path, state, "depth", depth_net)
    load_weights(path, state, "pose", pose_net)
    return state, depth_net.eval(), pose_net.eval()


def depth_net_trained(state: dict[str, Any]) -> bool:
    """Whether a depth-pose checkpoint's depth net was trained: a pose stage without --init
    (`DepthPoseConfig.pose_only`) leaves it at its initialisation, and only its pose net is for
    use."""
    config = state["config"]
    return not (config.get("pose_only", False) and config.get("init") is None)


def load_seg(path: str | Path) -> tuple[dict[str, Any], torch.nn.Module]:
    """The state and the segmentation net (eval mode) of a seg checkpoint (see
    `load_depth_pose`)."""
    from inference.train.seg import build_seg_net

    path = Path(path)
    state = load_checkpoint(path, kind="seg")
    net = build_seg_net(state["profile"])
    load_weights(path, state, "seg", net)
    return state, net.eval()


def load_weights(path: Path, state: dict[str, Any], name: str, net: torch.nn.Module) -> None:
    """``state["models"][name]`` into `net`; an `InferenceDataError` naming the file and the
    field when it is missing or does not fit the net (weights missing, unknown or misshaped)."""
    weights = state["models"].get(name)
    where = f"{path}: field models.{name}"
    if not isinstance(weights, dict):
        raise InferenceDataError(f"{where}: missing or not a state dict")
    try:
        fit = net.load_state_dict(weights, strict=False)
    except RuntimeError as exc:  # a weight of another shape
        lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
        raise InferenceDataError(f"{where}: does not fit the {state['profile']} {name} net "
                                 f"({lines[-1] if lines else exc})") from exc  # fmt: skip
    for what, keys in (("missing", fit.missing_keys), ("unknown", fit.unexpected_keys)):
        if keys:
            raise InferenceDataError(f"{where}: does not fit the {state['profile']} {name} net "
                                     f"({len(keys)} weights {what}, e.g. {keys[0]})")  # fmt: skip
