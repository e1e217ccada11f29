"""Depth and segmentation metrics, accumulated frame by frame (pure numpy).

Both accumulators keep sums (and, for depth, a log-depth histogram) rather than the pixels, so an
evaluation over thousands of frames runs in constant memory, and both are *pixel-weighted*: a
metric is the mean over every valid pixel of every frame seen, not the mean of per-frame means.

Depth maps are float arrays in millimetres with 0 = invalid (`docs/conventions.md`); labels
are uint8 classes (0 background, 1 cartilage, 2 meniscus, 3 ACL, 4 other).

Example::

    acc = DepthAccumulator()
    for pred_mm, gt_mm in frames:
        acc.update(pred_mm, gt_mm)
    print(acc.result()["abs_rel"])
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from hw.classes import N_CLASSES
from inference.errors import InferenceUsageError

__all__ = ["DepthAccumulator", "SegAccumulator", "iou_from_confusion"]

# The log-depth histogram behind `median_scale`: bins of 1e-4 in ln(mm) from 1 µm to 1 km, so a
# median is known to within 0.005 % (half a bin) and the ratio of two medians to 0.01 %.
_LOG_BIN = 1e-4
_LOG_LO = math.log(1e-3)
_LOG_HI = math.log(1e6)
_N_BINS = math.ceil((_LOG_HI - _LOG_LO) / _LOG_BIN)


def _as_frames(name: str, array: np.ndarray) -> np.ndarray:
    a = np.asarray(array)
    if a.ndim == 2:
        a = a[None]
    if a.ndim != 3:
        raise InferenceUsageError(
            f"{name}: (H, W) or (N, H, W) expected, got shape {np.shape(array)}"
        )
    return a


class DepthAccumulator:
    """Metric depth errors (Eigen et al. 2014), accumulated over frames, no median scaling.

    A pixel counts when the ground truth is finite and > 0 and the optional `valid` mask is
    true there. Among those pixels, a prediction that is <= 0 or not finite is an *invalid
    prediction*: it is excluded from every metric and counted in `invalid_pred_fraction` (the
    share of counted ground-truth pixels whose prediction was invalid), so a net cannot improve
    its score by abstaining without that showing.

    `result()` returns, over the remaining pixels p (prediction) and g (ground truth), in mm:

    - ``abs_rel``  = mean(|p − g| / g)
    - ``sq_rel``   = mean((p − g)² / g)            (mm)
    - ``rmse_mm``  = sqrt(mean((p − g)²))          (mm)
    - ``rmse_log`` = sqrt(mean((ln p − ln g)²))
    - ``a1, a2, a3`` = share of pixels with max(p/g, g/p) < 1.25, 1.25², 1.25³
    - ``median_scale`` = median(g) / median(p) over all pixels of all frames (1 for a net with
      the right scale; computed from a log-depth histogram, exact to 0.01 %), and
      ``median_scale_std``: the standard deviation over frames of each frame's own ratio
    - ``pixels`` (counted), ``invalid_pred`` (pixels excluded for an invalid prediction),
      ``invalid_pred_fraction``, ``frames``.
    """

    def __init__(self) -> None:
        self._n = 0
        self._abs_rel = 0.0
        self._sq_rel = 0.0
        self._sq = 0.0
        self._sq_log = 0.0
        self._deltas = np.zeros(3, np.int64)
        self._invalid_pred = 0
        self._frames = 0
        self._hist_gt = np.zeros(_N_BINS, np.int64)
        self._hist_pred = np.zeros(_N_BINS, np.int64)
        self._frame_scales: list[float] = []

    def update(
        self, pred_mm: np.ndarray, gt_mm: np.ndarray, valid: np.ndarray | None = None
    ) -> None:
        """Add one frame (H, W) or a batch (N, H, W) of predicted and true depth in mm.

        `valid` (bool, same shape) further restricts the pixels that count.
        """
        pred = _as_frames("pred_mm", pred_mm).astype(np.float64, copy=False)
        gt = _as_frames("gt_mm", gt_mm).astype(np.float64, copy=False)
        if pred.shape != gt.shape:
            raise InferenceUsageError(
                f"pred_mm shape {np.shape(pred_mm)} differs from gt_mm shape {np.shape(gt_mm)}"
            )
        with np.errstate(invalid="ignore"):
            mask = np.isfinite(gt) & (gt > 0)
        if valid is not None:
            v = _as_frames("valid", valid)
            if v.shape != gt.shape or v.dtype != np.bool_:
                raise InferenceUsageError(
                    f"valid: bool mask of shape {np.shape(gt_mm)} expected, "
                    f"got {v.dtype} {np.shape(valid)}"
                )
            mask &= v
        with np.errstate(invalid="ignore"):
            good_pred = np.isfinite(pred) & (pred > 0)
        self._invalid_pred += int(np.count_nonzero(mask & ~good_pred))
        mask &= good_pred
        self._frames += gt.shape[0]
        for frame in range(gt.shape[0]):
            m = mask[frame]
            if not m.any():
                continue
            p, g = pred[frame][m], gt[frame][m]
            self._add(p, g)
            self._frame_scales.append(float(np.median(g) / np.median(p)))

    def _add(self, p: np.ndarray, g: np.ndarray) -> None:
        diff = p - g
        self._n += p.size
        self._abs_rel += float(np.sum(np.abs(diff) / g))
        self._sq_rel += float(np.sum(diff * diff / g))
        self._sq += float(np.sum(diff * diff))
        log_p, log_g = np.log(p), np.log(g)
        self._sq_log += float(np.sum((log_p - log_g) ** 2))
        ratio = np.maximum(p / g, g / p)
        for i, threshold in enumerate((1.25, 1.25**2, 1.25**3)):
            self._deltas[i] += int(np.count_nonzero(ratio < threshold))
        self._hist_pred += _log_histogram(log_p)
        self._hist_gt += _log_histogram(log_g)

    @property
    def pixels(self) -> int:
        """Pixels counted so far."""
        return self._n

    def result(self) -> dict[str, float | int]:
        """The metrics over every pixel seen (class docstring); InferenceUsageError if none."""
        if self._n == 0:
            raise InferenceUsageError(
                f"DepthAccumulator: no valid pixels in {self._frames} frames "
                f"({self._invalid_pred} excluded for an invalid prediction)"
            )
        n = self._n
        scales = np.asarray(self._frame_scales)
        return {
            "abs_rel": self._abs_rel / n,
            "sq_rel": self._sq_rel / n,
            "rmse_mm": math.sqrt(self._sq / n),
            "rmse_log": math.sqrt(self._sq_log / n),
            "a1": self._deltas[0] / n,
            "a2": self._deltas[1] / n,
            "a3": self._deltas[2] / n,
            "median_scale": _histogram_median(self._hist_gt) / _histogram_median(self._hist_pred),
            "median_scale_std": float(np.std(scales)),
            "pixels": n,
            "invalid_pred": self._invalid_pred,
            "invalid_pred_fraction": self._invalid_pred / (n + self._invalid_pred),
            "frames": self._frames,
        }


def _log_histogram(log_mm: np.ndarray) -> np.ndarray:
    """Counts of ln(depth mm) in the module's bins; values beyond the range go to the end bins."""
    index = np.floor((log_mm - _LOG_LO) / _LOG_BIN).astype(np.int64)
    np.clip(index, 0, _N_BINS - 1, out=index)
    return np.bincount(index, minlength=_N_BINS)


def _histogram_median(hist: np.ndarray) -> float:
    """The median depth (mm) of a log-depth histogram: the centre of the bin holding the middle
    value (for an even count, the mean in mm of the centres of the two middle values' bins)."""
    cumulative = np.cumsum(hist)
    total = int(cumulative[-1])
    lo = int(np.searchsorted(cumulative, (total + 1) // 2))  # the bin of the ⌈n/2⌉-th value
    hi = int(np.searchsorted(cumulative, total // 2 + 1))  # the bin of the (⌊n/2⌋ + 1)-th value
    mm_lo = math.exp(_LOG_LO + (lo + 0.5) * _LOG_BIN)
    if total % 2:
        return mm_lo
    return (mm_lo + math.exp(_LOG_LO + (hi + 0.5) * _LOG_BIN)) / 2


def iou_from_confusion(confusion: np.ndarray) -> np.ndarray:
    """Per-class intersection over union from a (C, C) confusion matrix (rows true, columns
    predicted): TP / (TP + FP + FN); NaN for a class absent from both truth and prediction."""
    cm = np.asarray(confusion, dtype=np.float64)
    if cm.ndim != 2 or cm.shape[0] != cm.shape[1]:
        raise InferenceUsageError(f"confusion: square (C, C) matrix expected, got shape {cm.shape}")
    tp = np.diag(cm)
    union = cm.sum(axis=0) + cm.sum(axis=1) - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, tp / union, np.nan)


class SegAccumulator:
    """Confusion matrix of semantic labels, accumulated over frames.

    `update(pred, gt)` takes uint8 (or integer) label maps (H, W) or (N, H, W). Ground-truth
    pixels whose label is in `ignore` (e.g. 255 for "unlabelled") are skipped; any other label
    outside 0..n_classes-1, in truth or prediction, is an error.

    `result()` returns:

    - ``iou``: per-class IoU, a list of n_classes floats, NaN for a class absent from both truth
      and prediction (a class predicted but never true has IoU 0);
    - ``miou``: the mean IoU over the classes present in the ground truth and not in
      `exclude`. Background (0) is included by default, as in the paper; pass
      ``exclude=(0,)`` to score the tissue classes only. A class that appears only in
      predictions is not averaged (its false positives still lower the IoU of the true class);
      ``miou_classes`` lists the classes averaged;
    - ``pixel_accuracy``: correct / counted pixels (all classes, `exclude` notwithstanding);
    - ``confusion``: the matrix as nested lists of int (rows true, columns predicted);
    - ``pixels``: the pixels counted, ``ignored``: those skipped.
    """

    def __init__(
        self,
        n_classes: int = N_CLASSES,
        ignore: int | Iterable[int] | None = None,
        exclude: Iterable[int] = (),
    ) -> None:
        if n_classes < 1:
            raise InferenceUsageError(f"n_classes must be >= 1, got {n_classes}")
        self.n_classes = int(n_classes)
        if ignore is None:
            self.ignore: tuple[int, ...] = ()
        elif isinstance(ignore, (int, np.integer)):
            self.ignore = (int(ignore),)
        else:
            self.ignore = tuple(int(v) for v in ignore)
        self.exclude = tuple(int(v) for v in exclude)
        bad = [c for c in self.exclude if not 0 <= c < self.n_classes]
        if bad:
            raise InferenceUsageError(f"exclude: classes {bad} outside 0..{self.n_classes - 1}")
        self.confusion = np.zeros((self.n_classes, self.n_classes), np.int64)
        self._ignored = 0

    def update(self, pred: np.ndarray, gt: np.ndarray) -> None:
        """Add predicted and true label maps, (H, W) or (N, H, W), of one shape."""
        p = _as_frames("pred", pred)
        g = _as_frames("gt", gt)
        if p.shape != g.shape:
            raise InferenceUsageError(
                f"pred shape {np.shape(pred)} differs from gt shape {np.shape(gt)}"
            )
        for name, a in (("pred", p), ("gt", g)):
            if not np.issubdtype(a.dtype, np.integer):
                raise InferenceUsageError(f"{name}: integer labels expected, got {a.dtype}")
        keep = ~np.isin(g, self.ignore) if self.ignore else np.ones(g.shape, bool)
        self._ignored += int(keep.size - np.count_nonzero(keep))
        p = p[keep].astype(np.int64)
        g = g[keep].astype(np.int64)
        for name, a in (("gt", g), ("pred", p)):
            outside = (a < 0) | (a >= self.n_classes)
            if outside.any():
                values = sorted({int(v) for v in np.unique(a[outside])})
                raise InferenceUsageError(
                    f"{name}: labels {values} outside 0..{self.n_classes - 1}"
                    + (f" (ignored: {list(self.ignore)})" if name == "gt" else "")
                )
        counts = np.bincount(g * self.n_classes + p, minlength=self.n_classes**2)
        self.confusion += counts.reshape(self.n_classes, self.n_classes)

    def result(self) -> dict[str, object]:
        """The metrics over every pixel seen (class docstring); InferenceUsageError if none."""
        total = int(self.confusion.sum())
        if total == 0:
            raise InferenceUsageError(
                f"SegAccumulator: no pixels counted ({self._ignored} ignored)"
            )
        iou = iou_from_confusion(self.confusion)
        in_gt = self.confusion.sum(axis=1) > 0
        classes = [c for c in range(self.n_classes) if in_gt[c] and c not in self.exclude]
        miou = float(np.mean(iou[classes])) if classes else math.nan
        return {
            "iou": [float(v) for v in iou],
            "miou": miou,
            "miou_classes": classes,
            "pixel_accuracy": float(np.trace(self.confusion)) / total,
            "confusion": self.confusion.tolist(),
            "pixels": total,
            "ignored": self._ignored,
        }
