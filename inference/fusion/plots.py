"""The trajectory figure of a fusion run (matplotlib, drawn off-screen with the Agg canvas;
`matplotlib.figure.Figure`, never pyplot): the camera centres seen from above (world x–y,
equal axes) and x, y, z against time, each fused frame coloured by its chunk, each skipped
frame marked by its reason, the true trajectory (when known) in grey beneath."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from inference.fusion.types import SKIP_REASONS

_SKIP_MARKERS = {"no_pose": "x", "little_depth": "v", "pose_jump": "^", "too_many_blocks": "s"}


def plot_trajectory(
    path: str | Path,
    t_s: np.ndarray,
    positions_mm: np.ndarray,
    status: Sequence[int | str],
    true_positions_mm: np.ndarray | None = None,
    title: str = "",
    dpi: int = 100,
    bridged: Sequence[bool] | None = None,
) -> Path:
    """Write the figure (14 × 7 inches at `dpi`) to `path`. Per frame: time `t_s` (N,) s,
    the camera centre used `positions_mm` (N, 3) (NaN rows where none), `status` the chunk
    index of a fused frame or the skip reason, optionally the true centre (N, 3), and whether
    its pose bridged a tracking gap (`bridged`, ringed in black and counted)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(14, 7))
    fig.subplots_adjust(left=0.06, right=0.98, bottom=0.08, top=0.92, wspace=0.18, hspace=0.25)
    grid = fig.add_gridspec(3, 2, width_ratios=(1, 1.3))
    top = fig.add_subplot(grid[:, 0])
    axes = [fig.add_subplot(grid[k, 1]) for k in range(3)]
    t = np.asarray(t_s, np.float64)
    p = np.asarray(positions_mm, np.float64)
    if true_positions_mm is not None:
        q = np.asarray(true_positions_mm, np.float64)
        top.plot(q[:, 0], q[:, 1], color="0.75", lw=2, label="true")
        for k, ax in enumerate(axes):
            ax.plot(t, q[:, k], color="0.75", lw=2)
    chunks = sorted({s for s in status if isinstance(s, int)})
    for n, chunk in enumerate(chunks):
        rows = np.array([s == chunk for s in status])
        colour = f"C{n % 10}"  # matplotlib's colour cycle
        top.plot(p[rows, 0], p[rows, 1], ".", ms=4, color=colour, label=f"chunk {chunk}")
        for k, ax in enumerate(axes):
            ax.plot(t[rows], p[rows, k], ".", ms=3, color=colour)
    for reason in SKIP_REASONS:
        rows = np.array([s == reason for s in status])
        if not rows.any():
            continue
        marker = _SKIP_MARKERS[reason]
        shown = rows & np.isfinite(p[:, 0])
        top.plot(p[shown, 0], p[shown, 1], marker, color="crimson", ms=6,
                 label=f"skipped: {reason} ({rows.sum()})")  # fmt: skip
        for k, ax in enumerate(axes):
            ax.plot(t[shown], p[shown, k], marker, color="crimson", ms=5)
            for x in t[rows & ~np.isfinite(p[:, 0])]:
                ax.axvline(x, color="crimson", alpha=0.3, lw=0.8)
    rows = np.asarray(bridged if bridged is not None else np.zeros(len(t), bool), bool)
    if rows.any():
        label = f"bridged by the pose net ({rows.sum()})"
        top.plot(p[rows, 0], p[rows, 1], "o", mfc="none", mec="black", ms=7, label=label)
        for k, ax in enumerate(axes):
            ax.plot(t[rows], p[rows, k], "o", mfc="none", mec="black", ms=6)
    top.set(xlabel="x (mm)", ylabel="y (mm)", title="camera centre, top view (world)")
    top.set_aspect("equal", adjustable="datalim")
    top.legend(loc="best", fontsize=8)
    for k, ax in enumerate(axes):
        ax.set_ylabel(f"{'xyz'[k]} (mm)")
    axes[-1].set_xlabel("time (s)")
    if title:
        fig.suptitle(title)
    path = Path(path)
    fig.savefig(path, dpi=dpi, format="png")
    return path
