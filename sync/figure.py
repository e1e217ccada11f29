"""A few plot panels drawn with OpenCV (no plotting library is installed): axes with ticks,
lines, points, vertical lines, shaded bands and a legend, on a white canvas written as PNG."""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

_FONT = cv2.FONT_HERSHEY_SIMPLEX
BLACK = (0, 0, 0)
GREY = (150, 150, 150)
BLUE = (190, 90, 0)
ORANGE = (0, 130, 240)
GREEN = (40, 150, 40)
RED = (30, 30, 210)
PURPLE = (150, 50, 130)


def canvas(width: int, height: int) -> np.ndarray:
    return np.full((height, width, 3), 255, np.uint8)


def nice_ticks(lo: float, hi: float, n: int = 5) -> np.ndarray:
    """Round tick values covering [lo, hi], about `n` of them."""
    span = hi - lo
    if not span > 0:
        return np.array([lo])
    raw = span / max(n - 1, 1)
    mag = 10.0 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1.0, 2.0, 2.5, 5.0, 10.0) if m * mag >= raw)
    return np.arange(math.ceil(lo / step) * step, hi + step * 1e-9, step)


def _fmt(v: float) -> str:
    return f"{v:.4g}" if abs(v) >= 1e-9 else "0"


class Panel:
    """Axes in the box (x, y, w, h) of `image`, with data limits `xlim`, `ylim`."""

    def __init__(
        self, image: np.ndarray, box: tuple[int, int, int, int], xlim: Sequence[float],
        ylim: Sequence[float], *, title: str = "", xlabel: str = "", ylabel: str = "",
    ) -> None:  # fmt: skip
        x, y, w, h = box
        self.image = image
        self.left, self.top = x + 72, y + 34
        self.right, self.bottom = x + w - 16, y + h - 44
        self.x0, self.x1 = float(xlim[0]), float(xlim[1])
        self.y0, self.y1 = float(ylim[0]), float(ylim[1])
        if not self.x1 > self.x0:
            self.x0, self.x1 = self.x0 - 0.5, self.x0 + 0.5
        if not self.y1 > self.y0:
            self.y0, self.y1 = self.y0 - 0.5, self.y0 + 0.5
        self._legend: list[tuple[str, tuple[int, int, int]]] = []
        for tx in nice_ticks(self.x0, self.x1, 7):
            px = self.px(tx)
            cv2.line(image, (px, self.top), (px, self.bottom), (232, 232, 232), 1)
            cv2.line(image, (px, self.bottom), (px, self.bottom + 5), BLACK, 1)
            label = _fmt(tx)
            cv2.putText(image, label, (px - 4 * len(label), self.bottom + 20), _FONT, 0.42, BLACK,
                        1, cv2.LINE_AA)  # fmt: skip
        for ty in nice_ticks(self.y0, self.y1, 5):
            py = self.py(ty)
            cv2.line(image, (self.left, py), (self.right, py), (232, 232, 232), 1)
            cv2.line(image, (self.left - 5, py), (self.left, py), BLACK, 1)
            label = _fmt(ty)
            cv2.putText(image, label, (self.left - 9 - 8 * len(label), py + 5), _FONT, 0.42,
                        BLACK, 1, cv2.LINE_AA)  # fmt: skip
        cv2.rectangle(image, (self.left, self.top), (self.right, self.bottom), BLACK, 1)
        cv2.putText(image, title, (self.left, y + 22), _FONT, 0.55, BLACK, 1, cv2.LINE_AA)
        cv2.putText(image, xlabel, ((self.left + self.right) // 2 - 4 * len(xlabel), y + h - 8),
                    _FONT, 0.45, BLACK, 1, cv2.LINE_AA)  # fmt: skip
        cv2.putText(image, ylabel, (x + 4, self.top - 8), _FONT, 0.42, BLACK, 1, cv2.LINE_AA)

    def px(self, v: float | np.ndarray) -> np.ndarray | int:
        f = (np.asarray(v, float) - self.x0) / (self.x1 - self.x0)
        out = np.round(self.left + np.clip(f, -0.01, 1.01) * (self.right - self.left))
        return out.astype(np.int32) if out.ndim else int(out)

    def py(self, v: float | np.ndarray) -> np.ndarray | int:
        f = (np.asarray(v, float) - self.y0) / (self.y1 - self.y0)
        out = np.round(self.bottom - np.clip(f, -0.01, 1.01) * (self.bottom - self.top))
        return out.astype(np.int32) if out.ndim else int(out)

    def line(self, x: np.ndarray, y: np.ndarray, color: tuple[int, int, int], label: str = "",
             thickness: int = 1) -> None:  # fmt: skip
        x, y = np.asarray(x, float), np.asarray(y, float)
        good = np.isfinite(x) & np.isfinite(y)
        if good.sum() >= 2:
            pts = np.stack([self.px(x[good]), self.py(y[good])], axis=1)
            cv2.polylines(self.image, [pts], False, color, thickness, cv2.LINE_AA)
        if label:
            self._legend.append((label, color))

    def points(self, x: np.ndarray, y: np.ndarray, color: tuple[int, int, int], label: str = "",
               radius: int = 1) -> None:  # fmt: skip
        x, y = np.asarray(x, float), np.asarray(y, float)
        good = np.isfinite(x) & np.isfinite(y)
        for px, py in zip(self.px(x[good]).tolist(), self.py(y[good]).tolist(), strict=True):
            cv2.circle(self.image, (px, py), radius, color, -1, cv2.LINE_AA)
        if label:
            self._legend.append((label, color))

    def vline(self, x: float, color: tuple[int, int, int], label: str = "") -> None:
        if self.x0 <= x <= self.x1:
            px = self.px(x)
            cv2.line(self.image, (px, self.top), (px, self.bottom), color, 1, cv2.LINE_AA)
        if label:
            self._legend.append((label, color))

    def hline(self, y: float, color: tuple[int, int, int]) -> None:
        if self.y0 <= y <= self.y1:
            py = self.py(y)
            cv2.line(self.image, (self.left, py), (self.right, py), color, 1, cv2.LINE_AA)

    def band(self, x_lo: float, x_hi: float, color: tuple[int, int, int], label: str = "") -> None:
        """A shaded vertical band (at least 2 px wide so that a narrow one stays visible)."""
        a, b = self.px(x_lo), self.px(x_hi)
        if b - a < 2:
            a, b = (a + b) // 2 - 1, (a + b) // 2 + 1
        overlay = self.image.copy()
        cv2.rectangle(overlay, (a, self.top + 1), (b, self.bottom - 1), color, -1)
        region = np.s_[self.top + 1 : self.bottom, self.left + 1 : self.right]
        self.image[region] = cv2.addWeighted(overlay, 0.3, self.image, 0.7, 0)[region]
        if label:
            self._legend.append((label, color))

    def text(self, lines: Sequence[str], *, corner: str = "bottom-left") -> None:
        y = self.bottom - 10 - 18 * (len(lines) - 1) if corner == "bottom-left" else self.top + 20
        width = max((len(line) for line in lines), default=0) * 8 + 12
        cv2.rectangle(self.image, (self.left + 3, y - 15), (self.left + width, y + 18 * len(lines)
                      - 12), (255, 255, 255), -1)  # fmt: skip
        for line in lines:
            cv2.putText(self.image, line, (self.left + 8, y), _FONT, 0.45, BLACK, 1, cv2.LINE_AA)
            y += 18

    def legend(self) -> None:
        if not self._legend:
            return
        width = max(len(label) for label, _ in self._legend) * 8 + 40
        x = self.right - width - 6
        y = self.top + 8
        cv2.rectangle(self.image, (x, y), (self.right - 6, y + 20 * len(self._legend) + 4),
                      (255, 255, 255), -1)  # fmt: skip
        cv2.rectangle(self.image, (x, y), (self.right - 6, y + 20 * len(self._legend) + 4),
                      GREY, 1)  # fmt: skip
        for i, (label, color) in enumerate(self._legend):
            cy = y + 14 + 20 * i
            cv2.line(self.image, (x + 6, cy - 4), (x + 26, cy - 4), color, 3)
            cv2.putText(self.image, label, (x + 32, cy), _FONT, 0.42, BLACK, 1, cv2.LINE_AA)


def limits(
    *arrays: np.ndarray, pad: float = 0.05, symmetric: bool = False, min_span: float = 1e-6
) -> tuple[float, float]:
    """Data limits over the finite values of `arrays` (robust: 0.5–99.5 percentiles), at least
    `min_span` wide."""
    values = np.concatenate([np.asarray(a, float).ravel() for a in arrays] or [np.zeros(1)])
    values = values[np.isfinite(values)]
    if len(values) == 0:
        return -1.0, 1.0
    lo, hi = (float(v) for v in np.percentile(values, [0.5, 99.5]))
    if symmetric:
        m = max(abs(lo), abs(hi), 1e-6)
        lo, hi = -m, m
    if hi - lo < min_span:
        mid = (hi + lo) / 2
        lo, hi = mid - min_span / 2, mid + min_span / 2
    span = hi - lo
    return lo - pad * span, hi + pad * span


def write_png(path: str, image: np.ndarray) -> None:
    if not cv2.imwrite(str(path), image):
        raise OSError(f"{path}: could not be written as PNG")


__all__ = ["Panel", "canvas", "limits", "nice_ticks", "write_png"]
