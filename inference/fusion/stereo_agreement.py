"""Stereo agreement: the fused depth against classical stereo, a figure a session without
ground truth still has.

OpenCV's `StereoSGBM` matches the rectified pair, and a pixel is compared where the matcher is
confident — left-right consistent and textured (`inference.stereo.sgbm.confident_disparity`:
3-way, 5×5 blocks, both directions within 1 px, 5×5 grey-level deviation ≥ 2) — and where the
depth under test is valid (> 0).

Depth from disparity d (px): ``z = f·B / d`` with the rectified focal length f (px) and
baseline B (mm). The figures, pooled over every compared pixel of the frames compared (every
`every`-th frame): ``abs_rel`` = mean |z_test − z_sgbm| / z_sgbm, ``share`` = compared pixels /
all pixels of those frames; with truth (simulated sessions), the same pixels' abs-rel of each
against the true depth (``test_vs_truth_abs_rel``, ``sgbm_vs_truth_abs_rel``), so that how the
agreement relates to the true error can be read off.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from inference.fusion.errors import FusionUsageError
from inference.fusion.types import Prediction, RectifiedFrame

_HIST_BINS = 60


def sgbm_depth(frame: RectifiedFrame) -> np.ndarray:
    """Depth (H, W) float32 mm of the frame's rectified pair where the matcher is confident
    (see the module docstring); 0 elsewhere."""
    from inference.stereo.sgbm import confident_disparity

    if frame.right is None:
        raise FusionUsageError(f"stereo agreement: frame {frame.index} was read without its "
                               "right eye")  # fmt: skip
    disparity = confident_disparity(frame.left, frame.right)
    f_B = float(frame.K[0, 0]) * float(frame.baseline_mm)
    return np.where(disparity > 0, f_B / np.maximum(disparity, 1e-3), 0).astype(np.float32)


@dataclass
class StereoAgreement:
    """Collects the comparison over a session (`add` each frame), `result` the figures and
    `plot` the figure. `every`: compare every `every`-th frame given, from the first (the
    matcher costs ~10–15 ms a pair; those frames need their right eye)."""

    every: int = 5
    frames: list[int] = field(default_factory=list)
    frame_abs_rel: list[float] = field(default_factory=list)
    frame_share: list[float] = field(default_factory=list)
    _seen: int = 0
    _pixels: int = 0
    _test: list[np.ndarray] = field(default_factory=list)
    _sgbm: list[np.ndarray] = field(default_factory=list)
    _truth: list[np.ndarray] = field(default_factory=list)

    def add(self, frame: RectifiedFrame, prediction: Prediction) -> None:
        self._seen += 1
        if (self._seen - 1) % self.every:
            return
        sgbm = sgbm_depth(frame)
        test = prediction.depth_mm
        compared = (sgbm > 0) & (test > 0)
        self._pixels += test.size
        self.frames.append(frame.index)
        self.frame_share.append(float(np.mean(compared)))
        z_test, z_sgbm = test[compared], sgbm[compared]
        self.frame_abs_rel.append(float(np.mean(np.abs(z_test - z_sgbm) / z_sgbm))
                                  if len(z_sgbm) else float("nan"))  # fmt: skip
        self._test.append(z_test)
        self._sgbm.append(z_sgbm)
        if frame.depth_mm is not None:
            self._truth.append(frame.depth_mm[compared])

    def result(self) -> dict[str, Any]:
        """``frames_compared``, ``pixels_compared``, ``share``, ``abs_rel`` (None when nothing
        was compared) and, with truth on every compared frame, the two abs-rels to truth."""
        test, sgbm = _joined(self._test), _joined(self._sgbm)
        out: dict[str, Any] = {
            "frames_compared": len(self.frames), "pixels_compared": len(sgbm),
            "share": len(sgbm) / self._pixels if self._pixels else 0.0,
            "abs_rel": float(np.mean(np.abs(test - sgbm) / sgbm)) if len(sgbm) else None,
            "every": self.every,
        }  # fmt: skip
        if self._truth and len(self._truth) == len(self._test):
            truth = _joined(self._truth)
            valid = truth > 0
            if valid.any():
                t = truth[valid]
                out["test_vs_truth_abs_rel"] = float(np.mean(np.abs(test[valid] - t) / t))
                out["sgbm_vs_truth_abs_rel"] = float(np.mean(np.abs(sgbm[valid] - t) / t))
        return out

    def plot(self, path: str | Path, title: str = "", test_name: str = "depth") -> Path:
        """The figure: test depth against SGBM depth (2D histogram of the compared pixels,
        with y = x), and the per-frame abs-rel and share against the frame index."""
        from matplotlib.colors import LogNorm
        from matplotlib.figure import Figure

        figures = self.result()
        fig = Figure(figsize=(12, 5))
        fig.subplots_adjust(left=0.07, right=0.97, bottom=0.12, top=0.84, wspace=0.28)
        left, right = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
        test, sgbm = _joined(self._test), _joined(self._sgbm)
        if len(sgbm):
            top = float(np.percentile(np.concatenate([test, sgbm]), 99.5))
            left.hist2d(sgbm, test, bins=_HIST_BINS, range=[[0, top], [0, top]], norm=LogNorm(),
                        cmap="viridis")  # fmt: skip
            left.plot([0, top], [0, top], color="crimson", lw=1, label="y = x")
            left.legend(loc="upper left")
        left.set(xlabel="SGBM depth (mm)", ylabel=f"{test_name} depth (mm)",
                 title="confident pixels (left-right consistent, textured)")  # fmt: skip
        right.plot(self.frames, self.frame_abs_rel, ".-", color="C0", label="abs-rel")
        right.set(xlabel="frame", ylabel="abs-rel against SGBM", ylim=(0, None))
        share = right.twinx()
        share.plot(self.frames, self.frame_share, ".-", color="C1", label="share compared")
        share.set(ylabel="share of pixels compared", ylim=(0, 1))
        right.legend(loc="upper left")
        share.legend(loc="upper right")
        line = (f"abs-rel {figures['abs_rel']:.3f} on {figures['share']:.1%} of pixels"
                if figures["abs_rel"] is not None else "nothing compared")  # fmt: skip
        if "test_vs_truth_abs_rel" in figures:
            line += (f"; against truth on those pixels: {test_name} "
                     f"{figures['test_vs_truth_abs_rel']:.3f}, SGBM "
                     f"{figures['sgbm_vs_truth_abs_rel']:.3f}")  # fmt: skip
        fig.suptitle(f"{title}\nstereo agreement: {line}" if title else f"stereo agreement: "
                     f"{line}")  # fmt: skip
        path = Path(path)
        fig.savefig(path, dpi=100, format="png")
        return path


def _joined(parts: list[np.ndarray]) -> np.ndarray:
    return np.concatenate(parts) if parts else np.zeros(0, np.float32)
