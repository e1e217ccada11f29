"""The calibration report: one PNG a person can read at a glance.

Top: the summary line. Then the per-view reprojection errors (left and right eye, dropped views
marked), the corner coverage of each eye as a heat map over the image, and a rectified pair with
horizontal lines: matching features must sit on the same line in both images.
"""

from __future__ import annotations

import cv2
import numpy as np

from capture.calibration.detect import Detection, coverage
from capture.calibration.inputs import ImagePair, StereoView
from capture.calibration.rectify import Rectifier
from capture.calibration.stereo import StereoCalibration

WIDTH = 1040
FONT = cv2.FONT_HERSHEY_SIMPLEX
LEFT_COLOUR, RIGHT_COLOUR, GREY = (200, 120, 30), (30, 140, 240), (150, 150, 150)


def _text(
    image: np.ndarray,
    text: str,
    xy: tuple[int, int],
    scale: float = 0.5,
    colour: tuple[int, int, int] = (20, 20, 20),
    thickness: int = 1,
) -> None:
    cv2.putText(image, text, xy, FONT, scale, colour, thickness, cv2.LINE_AA)


def _errors_panel(calibration: StereoCalibration, dropped: dict[str, str]) -> np.ndarray:
    height, left_margin, top, bottom = 250, 60, 40, 40
    panel = np.full((height, WIDTH, 3), 255, np.uint8)
    _text(
        panel,
        "Reprojection error per view (RMS px): left eye blue, right eye orange; dropped views grey",
        (10, 22),
        0.55,
    )
    errors = np.asarray(calibration.view_errors_px).reshape(-1, 2)
    names = list(calibration.views) + [n for n in dropped if n not in calibration.views]
    n = max(len(names), 1)
    top_px = max(float(errors.max()) if errors.size else 0.0, 0.1) * 1.2
    plot_h = height - top - bottom
    x0, x1 = left_margin, WIDTH - 20
    for tick in np.linspace(0, top_px, 5):
        y = int(top + plot_h * (1 - tick / top_px))
        cv2.line(panel, (x0, y), (x1, y), (230, 230, 230), 1)
        _text(panel, f"{tick:.2f}", (8, y + 4), 0.4)
    slot = (x1 - x0) / n
    bar = max(int(slot * 0.35), 1)
    for i, name in enumerate(names):
        x = int(x0 + i * slot + slot * 0.1)
        if i < len(errors):
            for j, colour in enumerate((LEFT_COLOUR, RIGHT_COLOUR)):
                h = int(plot_h * min(errors[i, j] / top_px, 1.0))
                cv2.rectangle(
                    panel,
                    (x + j * bar, top + plot_h - h),
                    (x + (j + 1) * bar - 1, top + plot_h),
                    colour,
                    -1,
                )
        else:
            cv2.drawMarker(panel, (x + bar, top + plot_h - 8), GREY, cv2.MARKER_TILTED_CROSS, 10, 2)
        if n <= 40 or i % 2 == 0:
            label = name.strip("_")[-6:]
            cv2.putText(panel, label, (x, top + plot_h + 14), FONT, 0.3, (60, 60, 60), 1)
    cv2.line(panel, (x0, top + plot_h), (x1, top + plot_h), (0, 0, 0), 1)
    return panel


def _coverage_panel(views: list[StereoView], image_size: tuple[int, int]) -> np.ndarray:
    side = 300
    panel = np.full((side + 70, WIDTH, 3), 255, np.uint8)
    _text(panel, "Corner coverage (corners per cell; dots: every corner used)", (10, 22), 0.55)
    for k, eye in enumerate(("left", "right")):
        detections = [getattr(v, eye) for v in views if v.usable]
        detections = [d for d in detections if isinstance(d, Detection)]
        counts = coverage(detections, image_size, (12, 12))
        covered = float(np.mean(counts > 0))
        scaled = (255 * counts / max(counts.max(), 1)).astype(np.uint8)
        heat = cv2.applyColorMap(
            cv2.resize(scaled, (side, side), interpolation=cv2.INTER_NEAREST), cv2.COLORMAP_INFERNO
        )
        heat[cv2.resize(counts, (side, side), interpolation=cv2.INTER_NEAREST) == 0] = (40, 40, 40)
        for detection in detections:
            for u, v in detection.corners_px * (side / np.asarray(image_size)):
                cv2.circle(heat, (int(u), int(v)), 1, (255, 255, 255), -1)
        x = 40 + k * (side + 60)
        panel[40 : 40 + side, x : x + side] = heat
        _text(panel, f"{eye} eye: {100 * covered:.0f}% of cells", (x, 40 + side + 22), 0.5)
    return panel


def _rectified_panel(rectifier: Rectifier, pair: ImagePair, scale: int = 2) -> np.ndarray:
    left, right = rectifier.apply(pair.left, pair.right)
    both = np.hstack([left, right])
    both = cv2.resize(both, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    height, width = both.shape[:2]
    step = 16 * scale
    for i, y in enumerate(range(step // 2, height, step)):
        colour = (0, 200, 0) if i % 2 == 0 else (0, 0, 230)
        cv2.line(both, (0, y), (width - 1, y), colour, 1)
    cv2.line(both, (width // 2, 0), (width // 2, height), (255, 255, 255), 2)
    panel = np.full((height + 40, WIDTH, 3), 255, np.uint8)
    size = rectifier.rectification.size
    _text(
        panel,
        f"Rectified pair {pair.name.strip('_')} ({size[0]}x{size[1]}, shown x{scale}): "
        "features must lie on the same horizontal line in both eyes",
        (10, 22),
        0.5,
    )
    x = (WIDTH - min(width, WIDTH)) // 2
    panel[34 : 34 + height, x : x + min(width, WIDTH)] = both[:, :WIDTH]
    return panel


def stereo_report(
    summary: str,
    calibration: StereoCalibration,
    views: list[StereoView],
    rectifier: Rectifier,
    example: ImagePair,
) -> np.ndarray:
    """The report image (BGR)."""
    header = np.full((70, WIDTH, 3), 255, np.uint8)
    _text(header, "arthromap stereo calibration", (10, 26), 0.75, thickness=2)
    words, line, y = summary.split(), "", 52
    for word in words:
        if len(line) + len(word) > 150:
            _text(header, line, (10, y), 0.45)
            line, y = "", y + 16
        line = f"{line} {word}".strip()
    _text(header, line, (10, y), 0.45)
    panels = [
        header,
        _errors_panel(calibration, calibration.dropped),
        _coverage_panel(views, calibration.image_size),
        _rectified_panel(rectifier, example),
    ]
    return np.vstack(panels)
