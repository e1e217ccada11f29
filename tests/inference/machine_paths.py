"""Finding paths of a machine in a model's metadata (issue 21, item 16): the models say which
run and which sessions they came from by run id and checksum, never by where they lay."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import onnx

# An absolute POSIX path (at the start or after a space, bracket, quote or '='), a home-relative
# one, or a Windows drive: "/work/data/c3", "session /tmp/x", "~/runs", "C:\\runs".
_PATH = re.compile(r"""(?:^|[\s("'=])(?:/[\w.~-]|~/)|\b[A-Za-z]:[\\/]""")


def machine_paths(value: Any, where: str = "") -> list[str]:
    """``"where: text"`` for every string in the JSON-like `value` that holds a machine path."""
    if isinstance(value, dict):
        return [p for k, v in value.items() for p in machine_paths(v, f"{where}.{k}".lstrip("."))]
    if isinstance(value, list):
        return [p for i, v in enumerate(value) for p in machine_paths(v, f"{where}[{i}]")]
    if isinstance(value, str) and _PATH.search(value):
        return [f"{where}: {value}"]
    return []


def model_metadata(path: Path) -> dict[str, Any]:
    """The decoded metadata of the ONNX model at `path`."""
    model = onnx.load(str(path), load_external_data=False)
    return {p.key: json.loads(p.value) for p in model.metadata_props}
