"""The `dataset info --plot` figure, drawn with OpenCV (no plotting library needed): the
trajectory seen from above (x–y) and from the side (x–z), and the per-frame translation and
rotation steps against time."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from capture.dataset import Session, motion_steps

_FONT = cv2.FONT_HERSHEY_SIMPLEX
_W, _H = 1200, 800


def _panel(canvas: np.ndarray, box: tuple[int, int, int, int], x: np.ndarray, y: np.ndarray,
           title: str, xlabel: str, ylabel: str, equal: bool = False) -> None:  # fmt: skip
    x0, y0, w, h = box
    left, bottom = x0 + 70, y0 + h - 40
    width, height = w - 90, h - 80
    cv2.rectangle(canvas, (left, bottom - height), (left + width, bottom), (0, 0, 0), 1)
    cv2.putText(canvas, title, (left, y0 + 25), _FONT, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(canvas, xlabel, (left + width // 2 - 40, bottom + 35), _FONT, 0.45, (0, 0, 0), 1)
    cv2.putText(canvas, ylabel, (x0 + 2, bottom - height - 8), _FONT, 0.45, (0, 0, 0), 1)
    if len(x) == 0:
        cv2.putText(canvas, "no data", (left + 20, bottom - height // 2), _FONT, 0.6, (0, 0, 255))
        return
    xmin, xmax = float(np.min(x)), float(np.max(x))
    ymin, ymax = float(np.min(y)), float(np.max(y))
    if equal:
        span = max(xmax - xmin, ymax - ymin, 1e-6) / 2
        cx, cy = (xmin + xmax) / 2, (ymin + ymax) / 2
        xmin, xmax, ymin, ymax = cx - span, cx + span, cy - span, cy + span
    xmax, ymax = max(xmax, xmin + 1e-6), max(ymax, ymin + 1e-6)
    for i in range(5):
        fx, fy = i / 4, i / 4
        px, py = int(left + fx * width), int(bottom - fy * height)
        cv2.line(canvas, (px, bottom), (px, bottom + 5), (0, 0, 0), 1)
        cv2.putText(canvas, f"{xmin + fx * (xmax - xmin):.4g}", (px - 15, bottom + 18), _FONT,
                    0.38, (0, 0, 0), 1)  # fmt: skip
        cv2.line(canvas, (left - 5, py), (left, py), (0, 0, 0), 1)
        cv2.putText(canvas, f"{ymin + fy * (ymax - ymin):.4g}", (x0 + 8, py + 4), _FONT, 0.38,
                    (0, 0, 0), 1)  # fmt: skip
    px = left + (np.asarray(x) - xmin) / (xmax - xmin) * width
    py = bottom - (np.asarray(y) - ymin) / (ymax - ymin) * height
    points = np.stack([px, py], axis=1).round().astype(np.int32)
    cv2.polylines(canvas, [points], False, (180, 80, 0), 1, cv2.LINE_AA)
    cv2.circle(canvas, tuple(int(v) for v in points[0]), 4, (0, 160, 0), -1)
    cv2.circle(canvas, tuple(int(v) for v in points[-1]), 4, (0, 0, 200), -1)


def plot_session(session: Session | str | Path, out: str | Path) -> Path:
    """Write the figure as a PNG; its path."""
    session = session if isinstance(session, Session) else Session(session)
    canvas = np.full((_H, _W, 3), 255, np.uint8)
    p = session.T_world_cam[session.has_pose, :3, 3]
    t_s, trans, rot = motion_steps(session)
    _panel(canvas, (0, 0, _W // 2, _H // 2), p[:, 0], p[:, 1],
           "trajectory, top (green start, red end)", "x mm", "y mm", equal=True)  # fmt: skip
    _panel(canvas, (_W // 2, 0, _W // 2, _H // 2), p[:, 0], p[:, 2],
           "trajectory, side", "x mm", "z mm", equal=True)  # fmt: skip
    _panel(canvas, (0, _H // 2, _W // 2, _H // 2), t_s, trans,
           "translation step per frame", "t s", "mm")  # fmt: skip
    _panel(canvas, (_W // 2, _H // 2, _W // 2, _H // 2), t_s, rot,
           "rotation step per frame", "t s", "deg")  # fmt: skip
    cv2.putText(canvas, f"{session.path.name}: {len(session)} frames", (_W - 420, _H - 8), _FONT,
                0.45, (90, 90, 90), 1)  # fmt: skip
    out = Path(out)
    if not cv2.imwrite(str(out), canvas):
        raise OSError(f"{out}: could not be written")
    return out
