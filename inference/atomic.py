"""Writing a file so that a crash leaves either the old file or the whole new one: the bytes go
to a temporary file in the same folder, are fsynced, and the temporary file is renamed over the
target. The inference packages' files (checkpoints, ONNX models, maps) are written this way."""

from __future__ import annotations

import os
from pathlib import Path


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """`data` to `path` atomically (see module); the path written."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path
