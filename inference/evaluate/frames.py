"""The frames that depth and segmentation are scored on: every frame of a session with true
depth or labels, whether or not the tracker posed it (they need no pose; only the pose
evaluation, `inference.evaluate.run`, pairs frames by pose).

Each frame is the rectified left image, and the right one for a stereo depth net (256×256, the
training resolution, through the same rectifier as training:
`capture.dataset.default_rectifier`), with its true depth (mm, z along the rectified axis,
0 = invalid) and labels mapped alike; a frame without one of them has None in its place.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True, eq=False)
class TruthFrame:
    """`row` of the session, `left_rgb` and `right_rgb` uint8 (256, 256, 3) RGB of the rectified
    left and right cameras, `depth_mm` float32 (256, 256) (the left eye's) or None, `labels`
    uint8 (256, 256) or None."""

    row: int
    left_rgb: np.ndarray
    right_rgb: np.ndarray
    depth_mm: np.ndarray | None
    labels: np.ndarray | None


class TruthFrames:
    """The frames of `session` (a `capture.dataset.Session`) with true depth or labels, read on
    demand: ``len``, ``[i]`` (a `TruthFrame`), `depth_frames` and `label_frames` (counts)."""

    def __init__(self, session: Any) -> None:
        from capture.dataset import default_rectifier

        self.session = session
        self.rectifier = default_rectifier(session)
        rows = [(r, _has_truth(session, r, "depth"), _has_truth(session, r, "labels"))
                for r in range(len(session))]  # fmt: skip
        self.rows = [r for r, depth, labels in rows if depth or labels]
        self.depth_frames = sum(depth for _, depth, _ in rows)
        self.label_frames = sum(labels for _, _, labels in rows)

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i: int) -> TruthFrame:
        row = self.rows[i]
        left_bgr, right_bgr = self.rectifier.apply(*self.session.images(row))
        depth, labels = self.session.gt_depth_mm(row), self.session.gt_labels(row)
        return TruthFrame(
            row=row,
            left_rgb=np.ascontiguousarray(left_bgr[..., ::-1]),
            right_rgb=np.ascontiguousarray(right_bgr[..., ::-1]),
            depth_mm=None if depth is None else self.rectifier.depth(depth),
            labels=None if labels is None else self.rectifier.labels(labels),
        )


def _has_truth(session: Any, row: int, kind: str) -> bool:
    """Whether the session keeps the true `kind` ("depth" or "labels") of `row`'s left eye (the
    file `capture.layout` names, as `Session.gt_depth_mm` and `Session.gt_labels` read it)."""
    from capture import layout

    path = layout.gt_path(session.path, "left", kind, session.frames[row].index)
    return session.manifest.gt is not None and path.exists()
