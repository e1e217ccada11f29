"""Evaluation figures as PNG files (matplotlib, drawn off-screen with the Agg canvas).

Each function draws one figure, writes it to `path` (PNG, at `dpi`, the size stated in its
docstring) and returns the path. matplotlib is imported inside the functions, so importing
this module costs nothing; figures are made with `matplotlib.figure.Figure`, never pyplot, so
no global backend is switched and nothing is left open.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from inference.errors import InferenceUsageError
from inference.evaluate.metrics import iou_from_confusion

__all__ = [
    "plot_confusion",
    "plot_depth_examples",
    "plot_loss_curves",
    "plot_trajectory_axes",
]

History = Sequence[Mapping[str, Any]]

# Panels first in this order (the paper's Fig. 2a–c), then any other key alphabetically.
_LOSS_ORDER = ("translation", "angle", "photometric", "total")


def _figure(width_in: float, height_in: float, layout: str | None = "constrained") -> Any:
    from matplotlib.figure import Figure

    return Figure(figsize=(width_in, height_in), layout=layout)


def _save(fig: Any, path: str | Path, dpi: int) -> Path:
    path = Path(path)
    fig.savefig(path, dpi=dpi, format="png")
    return path


def plot_trajectory_axes(
    t_s: np.ndarray,
    T_est: np.ndarray,
    T_gt: np.ndarray,
    path: str | Path,
    align: bool = False,
    title: str = "Camera trajectory: estimate vs ground truth",
    dpi: int = 100,
) -> Path:
    """Per-axis trajectory plot, like the paper's Fig. 2d.

    Left column: translation x, y, z (mm) of T_world_cam; right column: its orientation as
    extrinsic x-y-z Euler angles (deg, unwrapped over time so no ±180° jumps); bottom row: the
    per-frame translation error ||t_est − t_gt|| (mm) with its RMSE. `t_s` (N,) in seconds;
    poses (N, 4, 4) T_world_cam in mm, associated row by row. With `align`, the estimate is
    first aligned rigidly onto the ground truth (as for ATE); otherwise it is drawn as given.
    The PNG is 12 × 10 inches at `dpi`.
    """
    from scipy.spatial.transform import Rotation

    from inference.evaluate.trajectory import _pair, align_trajectory

    est, gt = _pair(T_est, T_gt)
    t = np.asarray(t_s, dtype=np.float64)
    if t.shape != (len(gt),):
        raise InferenceUsageError(f"t_s: shape ({len(gt)},) expected, got {t.shape}")
    if align:
        est, _ = align_trajectory(est, gt)

    def euler_deg(T: np.ndarray) -> np.ndarray:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # gimbal lock: still a valid angle set
            angles = Rotation.from_matrix(T[:, :3, :3]).as_euler("xyz")
        return np.degrees(np.unwrap(angles, axis=0))

    fig = _figure(12, 10)
    grid = fig.add_gridspec(4, 2)
    e_gt, e_est = euler_deg(gt), euler_deg(est)
    for k, axis in enumerate("xyz"):
        ax = fig.add_subplot(grid[k, 0])
        ax.plot(t, gt[:, k, 3], color="black", label="ground truth")
        ax.plot(t, est[:, k, 3], color="tab:red", linestyle="--", label="estimate")
        ax.set_ylabel(f"t{axis} (mm)")
        ax.grid(alpha=0.3)
        ax = fig.add_subplot(grid[k, 1])
        ax.plot(t, e_gt[:, k], color="black", label="ground truth")
        ax.plot(t, e_est[:, k], color="tab:red", linestyle="--", label="estimate")
        ax.set_ylabel(f"rotation about {axis} (deg)")
        ax.grid(alpha=0.3)
        if k == 0:
            fig.axes[-2].set_title("Translation")
            ax.set_title("Orientation (extrinsic xyz Euler angles)")
            ax.legend(loc="best")
    error = np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1)
    ax = fig.add_subplot(grid[3, :])
    ax.plot(t, error, color="tab:blue", label=f"RMSE {np.sqrt(np.mean(error**2)):.2f} mm")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("translation error (mm)")
    ax.set_title("Per-frame translation error" + (" (after rigid alignment)" if align else ""))
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    for a in fig.axes[:-1]:
        a.set_xlabel("time (s)")
    fig.suptitle(title)
    return _save(fig, path, dpi)


def plot_confusion(
    confusion: np.ndarray,
    class_names: Sequence[str],
    path: str | Path,
    title: str = "Segmentation confusion",
    dpi: int = 100,
) -> Path:
    """The confusion matrix (rows true, columns predicted) coloured by row share (recall), each
    cell annotated with its share and pixel count; each class's IoU in its row label and the
    mIoU (over classes present in the truth) in the title. The PNG is 8 × 7 inches at `dpi`."""
    cm = np.asarray(confusion, dtype=np.int64)
    n = len(class_names)
    if cm.shape != (n, n):
        raise InferenceUsageError(
            f"confusion: shape ({n}, {n}) expected for {n} classes, got {cm.shape}"
        )
    iou = iou_from_confusion(cm)
    rows = cm.sum(axis=1, keepdims=True)
    share = np.divide(cm, rows, out=np.zeros(cm.shape), where=rows > 0)
    present = rows[:, 0] > 0
    miou = float(np.mean(iou[present])) if present.any() else float("nan")

    fig = _figure(8, 7)
    ax = fig.add_subplot()
    image = ax.imshow(share, cmap="Blues", vmin=0.0, vmax=1.0)
    fig.colorbar(image, ax=ax, label="share of the true class's pixels")
    for i in range(n):
        for j in range(n):
            colour = "white" if share[i, j] > 0.5 else "black"
            label = f"{share[i, j]:.2f}\n{cm[i, j]:,}"
            ax.text(j, i, label, ha="center", va="center", color=colour, fontsize=8)
    ax.set_xticks(range(n), labels=list(class_names), rotation=30, ha="right")
    row_labels = [f"{name}\nIoU {v:.3f}" for name, v in zip(class_names, iou, strict=True)]
    ax.set_yticks(range(n), labels=row_labels)
    ax.set_xlabel("predicted class")
    ax.set_ylabel("true class")
    ax.set_title(f"{title} — mIoU {miou:.3f} over {int(present.sum())} classes in the truth")
    return _save(fig, path, dpi)


def _series(history: History, split: str, key: str) -> tuple[np.ndarray, np.ndarray]:
    epochs, values = [], []
    for i, row in enumerate(history):
        value = (row.get(split) or {}).get(key)
        if value is None or not np.isfinite(value):
            continue
        epochs.append(row.get("epoch", i + 1))
        values.append(float(value))
    return np.asarray(epochs, dtype=np.float64), np.asarray(values)


def plot_loss_curves(
    history: History | Mapping[str, History],
    path: str | Path,
    splits: Sequence[str] = ("train", "val"),
    units: Mapping[str, str] | None = None,
    title: str = "Training curves",
    dpi: int = 100,
) -> Path:
    """Loss (or error) per epoch, one panel per key, like the paper's Fig. 2a–c.

    `history`: one run's list of per-epoch dicts ``{"epoch": 1, "train": {"photometric": ...,
    "translation": ..., "angle": ..., "total": ...}, "val": {...}}``, or a mapping run name →
    such a list to overlay runs (one colour per run). Each split in `splits` is drawn (val solid,
    train dashed); a key, split or epoch missing from a run is simply not drawn there. Panels:
    translation, angle, photometric, total first, then other keys alphabetically. `units` maps
    a key to the unit in its axis label (e.g. ``{"translation": "mm", "angle": "deg"}``).
    The PNG is 5 inches wide per panel (at most 3 a row) by 4 inches per row, at `dpi`.
    """
    runs: dict[str, History] = dict(history) if isinstance(history, Mapping) else {"run": history}
    if not runs:
        raise InferenceUsageError("plot_loss_curves: no runs in the history")
    keys: set[str] = set()
    for rows in runs.values():
        for row in rows:
            for split in splits:
                keys.update((row.get(split) or {}).keys())
    if not keys:
        raise InferenceUsageError(
            f"plot_loss_curves: no values for splits {list(splits)} in the history"
        )
    ordered = [k for k in _LOSS_ORDER if k in keys] + sorted(keys - set(_LOSS_ORDER))
    columns = min(3, len(ordered))
    n_rows = -(-len(ordered) // columns)
    # Fixed margins, not the constrained layout: it doubles the cost of this figure, which a
    # run redraws every epoch.
    width_in, height_in = 5 * columns, 4 * n_rows
    fig = _figure(width_in, height_in, layout=None)
    fig.subplots_adjust(left=0.8 / width_in, right=1 - 0.2 / width_in, bottom=0.6 / height_in,
                        top=1 - 1.0 / height_in, wspace=0.3, hspace=0.45)  # fmt: skip
    styles = {"val": "-", "train": "--"}
    colours = [f"C{i % 10}" for i in range(len(runs))]
    units = units or {}
    for p, key in enumerate(ordered):
        ax = fig.add_subplot(n_rows, columns, p + 1)
        for colour, (name, rows) in zip(colours, runs.items(), strict=True):
            for split in splits:
                epochs, values = _series(rows, split, key)
                if len(values) == 0:
                    continue
                label = split if len(runs) == 1 else f"{name} ({split})"
                style = styles.get(split, ":")
                ax.plot(epochs, values, style, color=colour, marker=".", label=label)
        unit = units.get(key)
        ax.set_title(key)
        ax.set_xlabel("epoch")
        ax.set_ylabel(f"{key} ({unit})" if unit else key)
        ax.grid(alpha=0.3)
    # one legend for the figure: a legend per panel placed "best" was half the drawing time
    handles, labels = fig.axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper right", fontsize=9, ncols=len(labels))
    fig.suptitle(title)
    return _save(fig, path, dpi)


def plot_depth_examples(
    rgb_list: Sequence[np.ndarray],
    pred_list: Sequence[np.ndarray],
    gt_list: Sequence[np.ndarray],
    path: str | Path,
    max_mm: float | None = None,
    title: str = "Depth examples",
    dpi: int = 100,
) -> Path:
    """A grid, one row per example: image, predicted depth, true depth, |pred − gt|.

    `rgb_list`: (H, W, 3) RGB, uint8 or float in [0, 1]; `pred_list`, `gt_list`: (H, W) depth
    in mm, 0 = invalid (drawn grey). The two depth columns share one colour scale and colour
    bar (mm, 0 to `max_mm`, by default the 99th percentile of valid true depth); the error
    column has its own (mm, where both are valid). The PNG is 12 inches wide by 3 inches per
    row (plus 0.6 for the title), at `dpi`.
    """
    n = len(rgb_list)
    if n == 0 or len(pred_list) != n or len(gt_list) != n:
        raise InferenceUsageError(
            f"plot_depth_examples: equal, non-empty lists expected, got {n}, {len(pred_list)}, "
            f"{len(gt_list)}"
        )
    preds = [np.asarray(p, dtype=np.float64) for p in pred_list]
    gts = [np.asarray(g, dtype=np.float64) for g in gt_list]
    for i, (rgb, p, g) in enumerate(zip(rgb_list, preds, gts, strict=True)):
        if p.ndim != 2 or p.shape != g.shape or np.shape(rgb)[:2] != g.shape:
            raise InferenceUsageError(
                f"example {i}: shapes rgb {np.shape(rgb)}, pred {p.shape}, gt {g.shape} differ"
            )
    valid_gt = np.concatenate([g[np.isfinite(g) & (g > 0)] for g in gts])
    if max_mm is None:
        max_mm = float(np.percentile(valid_gt, 99)) if valid_gt.size else 1.0
    errors = []
    for p, g in zip(preds, gts, strict=True):
        both = np.isfinite(p) & (p > 0) & np.isfinite(g) & (g > 0)
        errors.append(np.where(both, np.abs(p - g), np.nan))
    finite = np.concatenate([e[np.isfinite(e)] for e in errors])
    max_err = float(np.percentile(finite, 99)) if finite.size else 1.0

    import matplotlib as mpl

    depth_cmap = mpl.colormaps["viridis"].with_extremes(bad="0.6")
    error_cmap = mpl.colormaps["magma"].with_extremes(bad="0.6")
    fig = _figure(12, 3 * n + 0.6)
    axes = fig.subplots(n, 4, squeeze=False)
    depth_image = error_image = None
    for i in range(n):
        rgb = np.asarray(rgb_list[i])
        axes[i, 0].imshow(rgb if rgb.dtype == np.uint8 else np.clip(rgb, 0.0, 1.0))
        for col, depth in ((1, preds[i]), (2, gts[i])):
            shown = np.where(np.isfinite(depth) & (depth > 0), depth, np.nan)
            depth_image = axes[i, col].imshow(shown, cmap=depth_cmap, vmin=0.0, vmax=max_mm)
        error_image = axes[i, 3].imshow(errors[i], cmap=error_cmap, vmin=0.0, vmax=max_err)
        axes[i, 0].set_ylabel(f"example {i + 1}")
        for ax in axes[i]:
            ax.set_xticks([])
            ax.set_yticks([])
    columns = ("image", "predicted depth", "true depth", "|pred − gt|")
    for ax, name in zip(axes[0], columns, strict=True):
        ax.set_title(name)
    fig.colorbar(depth_image, ax=axes[:, 1:3], label="depth (mm)", shrink=0.9)
    fig.colorbar(error_image, ax=axes[:, 3], label="absolute error (mm)", shrink=0.9)
    fig.suptitle(f"{title} (grey: invalid)")
    return _save(fig, path, dpi)
