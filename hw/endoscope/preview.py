"""A snapshot of a stereo frame for people: both eyes side by side over a band with the frame's
sequence number, drop count and timestamps."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from hw.endoscope.errors import EndoscopeError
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


def save_preview(frame: StereoFrame, path: str | Path) -> np.ndarray:
    """Write `compose_preview(frame)` to `path` (PNG); the image written."""
    image = compose_preview(frame)
    path = Path(path)
    if path.parent and not path.parent.is_dir():
        raise EndoscopeError(f"{path}: folder {path.parent} does not exist")
    if not cv2.imwrite(str(path), image):
        raise EndoscopeError(f"{path}: could not be written (is the extension .png?)")
    return image
