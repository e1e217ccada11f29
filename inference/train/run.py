"""A training run's folder: what produced it, and what it produced.

``command.txt`` (the exact command line), ``config.json`` (the effective config), ``data.json``
(the sessions, their frame counts and checksums of their index files), ``versions.json``
(Python, torch, numpy, OpenCV, onnxruntime, the package), ``history.json`` (per-epoch losses),
``loss_curves.png``, ``checkpoint.pt`` (the latest epoch, see `checkpoint`) and ``best.pt``
(the epoch of the lowest validation total). A new run needs
an absent or empty folder; ``--resume`` continues the one in it.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import shlex
import sys
import uuid
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from capture import layout
from inference.errors import InferenceUsageError

CHECKPOINT = "checkpoint.pt"
BEST = "best.pt"
HISTORY = "history.json"
CURVES = "loss_curves.png"
INDEX_FILES = (layout.MANIFEST, layout.FRAMES_CSV, layout.SYNC_CSV, layout.GT_POSES_TUM)


def new_run_id() -> str:
    return uuid.uuid4().hex[:12]


def check_new_run(out: Path) -> None:
    """An `InferenceUsageError` unless `out` may become a new run's folder: absent, or an empty
    folder (nothing is ever replaced)."""
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InferenceUsageError(
            f"{out}: exists and is not an empty folder; choose a new --out, or --resume {out} "
            "to continue its run"
        )


def prepare_new(out: Path) -> None:
    """Make `out` for a new run, refusing a non-empty folder or a file (`check_new_run`)."""
    check_new_run(out)
    out.mkdir(parents=True, exist_ok=True)


def session_digest(path: Path) -> dict[str, Any]:
    """The identity of a session's data: its name and the SHA-256 of its index files."""
    digest = hashlib.sha256()
    for name in INDEX_FILES:
        file = path / name
        if file.is_file():
            digest.update(name.encode() + b"\0" + file.read_bytes())
    return {"path": str(path), "name": path.name, "sha256": digest.hexdigest()}


def versions() -> dict[str, str]:
    import cv2
    import numpy
    import torch

    from arthromap import __version__

    out = {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "arthromap": __version__,
        "torch": torch.__version__,
        "numpy": numpy.__version__,
        "opencv": cv2.__version__,
    }
    try:
        import onnxruntime

        out["onnxruntime"] = onnxruntime.__version__
    except ImportError:
        pass
    return out


def write_json(path: Path, value: Any) -> None:
    """Atomically (temporary file, rename)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(value, indent=2, default=str) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def write_provenance(
    out: Path,
    config: dict[str, Any],
    data: Sequence[dict[str, Any]],
    argv: Sequence[str] | None = None,
) -> None:
    argv = list(sys.argv if argv is None else argv)
    (out / "command.txt").write_text(shlex.join(argv) + "\n", encoding="utf-8")
    write_json(out / "config.json", config)
    write_json(out / "data.json", list(data))
    write_json(out / "versions.json", versions())


def write_history(out: Path, history: list[dict[str, Any]], title: str) -> None:
    from inference.evaluate.plots import plot_loss_curves

    write_json(out / HISTORY, history)
    if history:
        plot_loss_curves({title: history}, out / CURVES)
