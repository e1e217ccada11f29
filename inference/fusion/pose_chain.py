"""Camera poses from the pose net's relative motions, chained at the net's own stride.

The pose net was trained on frame pairs `stride` frames apart (`FrameNets.pose_stride_frames`,
the model's ``motion.stride_frames``): a pair of neighbouring frames is a motion it never
learned, and chaining every frame also adds `stride` times as many errors. So the chain runs
the net only between *key frames*, each at least `stride` frames (by frame index) after the
previous key, and composes ``T_world_key = T_world_prev_key @ T_prev_key_key``. A frame between
two keys gets its pose once the next key is known: interpolated on SE(3) between the two keys
(rotation by slerp, translation linearly, by frame index), or the pose of the nearer key
(``interpolate=False``). The chain is anchored at the first frame's pose (the tracker's, when
that frame has one), else the identity.

The one API, for offline fusion and the live pipeline alike (it never looks ahead; a frame's
pose comes at most ``stride - 1`` frames after the frame, `lag_frames`)::

    chain = StrideChain(nets.pose_stride_frames, pose_net_motion(nets))
    for frame, prediction in frames:                      # in order; indices may skip
        resolved = chain.push(frame.index, frame.left, frame.T_world_cam, prediction.depth_mm)
        for index, T_world_cam in resolved:
            ...                                           # poses resolved now, in order
    for index, T_world_cam in chain.flush():              # at the end: the held frames
        ...                                               # take the last key's pose

`push` returns, in frame order, every frame whose pose became known: nothing for a frame held
until the next key, the held frames and the key itself at a key. A frame's depth (its
`Prediction.depth_mm`), when pushed, goes to `relative` with the key it belongs to: the pose
net's motion from a key is refined photometrically through the key's depth
(`inference.runtime.pose_refine`). A live pipeline that cannot wait holds each frame (image,
prediction) until `push` returns its index (at 25 fps and stride 3: up to 80 ms), or fuses with
`latest` — the last key's pose — at once. `T_anchor` is read only for the first frame pushed
(after construction or `reset`). Images are the rectified left frames, RGB uint8 (256, 256, 3);
poses are the rectified left camera's, 4×4 float64, mm.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from inference.fusion.errors import FusionUsageError
from sync.interpolate import interpolate_poses

RelativePose = Callable[[np.ndarray, np.ndarray, np.ndarray | None], np.ndarray]
"""(left image at frame a, left image at frame b, frame a's depth (mm) or None) → ``T_a_b``
(4×4 mm): the camera at b in the camera at a, which maps points of b's camera into a's."""

Resolved = list[tuple[int, np.ndarray]]


def pose_net_motion(nets: Any) -> RelativePose:
    """The `RelativePose` of the pose net of a `inference.runtime.frame_nets.FrameNets`: one
    run of the net on the pair (a, b), refined through a's depth where the nets refine and the
    depth is given (`FrameNets.pair_motion`)."""

    def relative(left_a: np.ndarray, left_b: np.ndarray, depth_a: np.ndarray | None) -> np.ndarray:
        return nets.pair_motion(left_a, left_b, depth_a)[0]

    return relative


class StrideChain:
    """Key frames `stride` frames apart chained with `relative`; see the module docstring."""

    def __init__(self, stride: int, relative: RelativePose, interpolate: bool = True) -> None:
        if int(stride) != stride or stride < 1:
            raise FusionUsageError(f"the pose chain's stride must be an integer >= 1 frames, "
                                   f"got {stride!r}")  # fmt: skip
        self.stride = int(stride)
        self.relative = relative
        self.interpolate = interpolate
        self.keys = 0  # key frames so far (the pose net ran keys - 1 times)
        self.reset()

    @property
    def lag_frames(self) -> int:
        """The most frames a pose comes after its frame."""
        return self.stride - 1

    @property
    def latest(self) -> np.ndarray | None:
        """The last key's pose (None before the first frame): a zero-lag estimate."""
        return None if self._key_pose is None else self._key_pose.copy()

    def reset(self) -> None:
        """Start a new chain: the next frame pushed is its anchor."""
        self._key_index: int | None = None
        self._key_image: np.ndarray | None = None
        self._key_depth: np.ndarray | None = None
        self._key_pose: np.ndarray | None = None
        self._held: list[int] = []

    def push(
        self,
        index: int,
        left: np.ndarray,
        T_anchor: np.ndarray | None = None,
        depth_mm: np.ndarray | None = None,
    ) -> Resolved:
        """The next frame, `index` (the session's frame index, increasing), its `left` image
        and its depth `depth_mm` (256, 256) mm when known; the (index, T_world_cam) of the
        frames resolved now, in order."""
        if self._key_index is None:
            anchor = np.eye(4) if T_anchor is None else np.asarray(T_anchor, np.float64)
            self._new_key(index, left, depth_mm, anchor.copy())
            return [(index, anchor.copy())]
        last = self._held[-1] if self._held else self._key_index
        if index <= last:
            raise FusionUsageError(f"the pose chain takes frames in order: frame {index} after "
                                   f"{last}")  # fmt: skip
        if index - self._key_index < self.stride:
            self._held.append(index)
            return []
        assert self._key_image is not None and self._key_pose is not None
        a, T_a = self._key_index, self._key_pose
        T_b = T_a @ self.relative(self._key_image, left, self._key_depth)
        resolved = self._between(a, T_a, index, T_b)
        self._new_key(index, left, depth_mm, T_b)
        return [*resolved, (index, T_b.copy())]

    def flush(self) -> Resolved:
        """The frames held since the last key, with its pose (nothing comes after it)."""
        held, self._held = self._held, []
        return [(i, self._key_pose.copy()) for i in held] if self._key_pose is not None else []

    def _new_key(
        self, index: int, left: np.ndarray, depth_mm: np.ndarray | None, T_world_cam: np.ndarray
    ) -> None:
        self._key_index, self._key_image, self._key_pose = index, left, T_world_cam
        self._key_depth = depth_mm
        self._held = []
        self.keys += 1

    def _between(self, a: int, T_a: np.ndarray, b: int, T_b: np.ndarray) -> Resolved:
        held = self._held
        if not held:
            return []
        if not self.interpolate:
            return [(i, (T_a if i - a <= b - i else T_b).copy()) for i in held]
        poses, _ = interpolate_poses(np.array(held), np.array([a, b]), np.stack([T_a, T_b]),
                                     max_gap_ns=b - a)  # fmt: skip
        return [(i, poses[k]) for k, i in enumerate(held)]
