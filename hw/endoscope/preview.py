"""A snapshot of a stereo frame for people: both eyes side by side over a band with the frame's
sequence number, drop count and timestamps."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from hw.endoscope.errors import EndoscopeError, EndoscopeUsageError
from hw.endoscope.source import StereoFrame

_BAND_PX = 44


def compose_preview(frame: StereoFrame) -> np.ndarray:
    """Left | right (uint8 BGR), above a black band with the frame's provenance in text."""
    left, right = frame.left, frame.right
    height = max(left.shape[0], right.shape[0])
    canvas = np.zeros((height + _BAND_PX, left.shape[1] + right.shape[1], 3), np.uint8)
    canvas[: left.shape[0], : left.shape[1]] = left
    canvas[: right.shape[0], left.shape[1] :] = right
    lines = (
        f"seq {frame.sequence}  dropped before {frame.dropped_before}"
        f"  eye skew {frame.eye_skew_ns / 1e6:+.3f} ms",
        f"t_ns {frame.t_ns}  t_device_ns {frame.t_device_ns}",
    )
    for row, text in enumerate(lines):
        origin = (6, height + 17 + 20 * row)
        cv2.putText(canvas, text, origin, cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                    cv2.LINE_AA)  # fmt: skip
    return canvas


def check_preview_path(path: str | Path, force: bool = False) -> Path:
    """`path` as a place for a new preview: a ``.png`` name in an existing folder, and no file
    there unless `force` (then it is replaced); an `EndoscopeUsageError` naming the path
    otherwise. Touches nothing: call it before opening a device."""
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise EndoscopeUsageError(f"{path}: a preview is written as PNG; name it *.png")
    if not path.parent.is_dir():
        raise EndoscopeUsageError(f"{path}: folder {path.parent} does not exist")
    if path.is_dir():
        raise EndoscopeUsageError(f"{path}: is a folder")
    if (path.exists() or path.is_symlink()) and not force:
        raise EndoscopeUsageError(f"{path}: exists (use --force to replace it)")
    return path


def save_preview(frame: StereoFrame, path: str | Path, force: bool = False) -> np.ndarray:
    """Write `compose_preview(frame)` to `path` (PNG, `check_preview_path`): created anew, or
    with `force` replacing the file there at once (written beside it, then renamed); the image
    written."""
    path = check_preview_path(path, force)
    image = compose_preview(frame)
    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise EndoscopeError(f"{path}: the preview did not encode as PNG")
    target = path.with_name(f".{path.name}.tmp") if force else path
    try:
        with target.open("wb" if force else "xb") as handle:
            handle.write(encoded.tobytes())
        if force:
            os.replace(target, path)
    except FileExistsError as error:
        raise EndoscopeUsageError(f"{path}: exists (use --force to replace it)") from error
    except OSError as error:
        raise EndoscopeError(f"{path}: cannot be written ({error.strerror})") from error
    return image
