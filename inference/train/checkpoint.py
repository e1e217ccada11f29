"""Training checkpoints: one file holding everything a run needs to resume exactly.

A checkpoint is a dict of tensors, numbers, strings and containers of them (so it loads with
``torch.load(..., weights_only=True)``): ``kind`` ("depth-pose" or "seg"), ``profile``,
``config`` (the run's config as a dict), ``run_id``, ``epoch`` (epochs completed), ``step``,
``models`` (name → state dict), ``optimizer``, ``scheduler``, ``rng`` (the CPU torch RNG
state), ``history`` (per-epoch losses), ``data`` (the sessions and their checksums), ``format``
(this module's version). Written atomically: a temporary file in the same folder, fsync, rename.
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
