"""The three nets of the per-frame pipeline: one call per processed frame → a `Prediction`.

Direction of the relative pose. The pose net gives ``X_{t→t+1}`` (`capture.dataset`): the pose
of the camera at t+1 in the camera frame at t, the matrix that maps points of frame t+1 into
frame t. Fed ``(previous, current)`` it is the pose of the current camera in the previous one,
which is exactly `Prediction.T_prev_cur` ("maps points of this frame's camera into the previous
one's"): ``T_prev_cur = X_{prev→cur}``, no inversion, and ``T_world_cur = T_world_prev @
T_prev_cur``. The net was trained on pairs a fixed number of frames apart
(`FrameNets.pose_stride_frames`, the model's ``motion.stride_frames``); motions between frames
closer or further apart than that are outside what it learned.

Photometric refinement. With a `PoseRefiner` (`FrameNets.load` makes one from the depth
model's camera unless ``refine_pose=False``), each motion the pose net gives is refined by
direct alignment of the two frames through the first frame's depth (`inference.runtime.
pose_refine`), started from the net's motion; ``net_ms["pose_refine"]`` is its time.

Stereo refinement. With a `StereoRefiner` (`FrameNets.load` makes one from the depth model's
camera unless ``refine_depth=False``), each frame given with its right image has its depth
refined by a short stereo search around the net's disparity (`inference.runtime.depth_refine`);
``net_ms["depth_refine"]`` is its time.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from inference.errors import InferenceUsageError
from inference.fusion.types import Prediction
from inference.runtime.depth_refine import StereoRefiner
from inference.runtime.errors import ModelError
from inference.runtime.inputs import image_batch, pair_batch
from inference.runtime.models import OnnxNet, check_rig, load_net
from inference.runtime.pose_refine import PoseRefiner

# Depth at or beyond the ends of the model's range is a saturated sigmoid: marked invalid.
_RANGE_MARGIN = 1e-6


class FrameNets:
    """Depth, segmentation and pose for a stream of rectified left frames (and right ones, for
    a stereo depth model or the stereo refinement of the depth).

    The constructor takes checked models and does no I/O; `FrameNets.load` opens the files. Its
    depth feeds fusion, so a depth model without metric scale (``camera.metric`` false) is
    refused (`ModelError`). The depth model is either kind the metadata names (`depth_eyes`):
    mono (the left image in) or stereo (the left and right images in).
    Each call of the object takes the next frame (RGB uint8 (256, 256, 3), rectified left
    camera; with a stereo depth model, or for the stereo refinement, also the right camera's
    image of the same instant) and
    returns its `Prediction`: `depth_mm` float32 (H, W) z-depth in mm, 0 where the
    model cannot tell (at or beyond the ends of its depth range); `labels` uint8 (H, W); `probs`
    float32 (5, H, W); `T_prev_cur` float64 4×4 (mm) from the previous frame given, None for
    the first frame after construction or `reset`; `net_ms` the milliseconds of each net's
    session run ("depth", "seg", and "pose" from the second frame on; "pose_refine" and
    "depth_refine" the milliseconds of the refinements, where they ran).

    Use::

        nets = FrameNets.load("m_depth.onnx", "m_seg.onnx", "m_pose.onnx", threads=2)
        first, second = nets(left_0), nets(left_1)  # first.T_prev_cur is None
        T_world_1 = T_world_0 @ second.T_prev_cur  # the camera at frame 1 from frame 0's
    """

    def __init__(
        self,
        depth: OnnxNet,
        seg: OnnxNet,
        pose: OnnxNet,
        *,
        refiner: PoseRefiner | None = None,
        depth_refiner: StereoRefiner | None = None,
    ) -> None:
        for name, net in (("depth", depth), ("seg", seg), ("pose", pose)):
            if net.kind != name:
                raise InferenceUsageError(f"{net.source}: a {net.kind} model given as {name}")
        if not depth.info["camera"]["metric"]:
            raise ModelError(
                depth.source,
                "camera.metric is false: its depth has no metric scale (the training fixed "
                "none), and fusion needs depth in mm; export a model trained with the stereo "
                "baseline or the supervised pose",
            )
        self.depth, self.seg, self.pose, self.refiner = depth, seg, pose, refiner
        self.depth_refiner = depth_refiner
        near, far = depth.info["camera"]["depth_range_mm"]
        self._valid_mm = (near * (1 + _RANGE_MARGIN), far * (1 - _RANGE_MARGIN))
        # the previous frame: its (1, 3, H, W) input, RGB uint8 image and depth (mm)
        self._previous: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self.refined, self.refinements = 0, 0  # motions the refiner kept, and was given

    @classmethod
    def load(
        cls,
        depth: str | Path,
        seg: str | Path,
        pose: str | Path,
        *,
        threads: int | None = None,
        providers: Sequence[str] | None = None,
        K: np.ndarray | None = None,
        baseline_mm: float | None = None,
        refine_pose: bool = True,
        refine_depth: bool = True,
    ) -> FrameNets:
        """The three model files, checked (`inference.runtime.models`); with the rig's
        rectified `K` (3×3) and `baseline_mm`, the depth model must agree with them within
        1 % (`check_rig`). `threads`: intra-op threads of each session (they run in turn).
        `refine_pose`: refine the pose net's motions photometrically, `refine_depth`: refine
        the depth of frames given with their right image by stereo (module docstring), with the
        depth model's camera."""
        if (K is None) != (baseline_mm is None):
            raise InferenceUsageError("give both K and baseline_mm to check the rig, or neither")
        nets = [
            load_net(path, kind, threads=threads, providers=providers)
            for path, kind in ((depth, "depth"), (seg, "seg"), (pose, "pose"))
        ]
        if K is not None and baseline_mm is not None:
            check_rig(nets[0], K, baseline_mm)
        camera = nets[0].info["camera"]
        refiner = PoseRefiner(camera["K"], camera["baseline_mm"]) if refine_pose else None
        depth_refiner = (
            StereoRefiner(camera["K"][0][0], camera["baseline_mm"]) if refine_depth else None
        )
        return cls(*nets, refiner=refiner, depth_refiner=depth_refiner)

    @property
    def providers(self) -> dict[str, str]:
        """The execution provider that runs each net."""
        return {n.kind: n.provider for n in (self.depth, self.seg, self.pose)}

    @property
    def depth_range_mm(self) -> tuple[float, float]:
        """(nearest, farthest) depth the depth model can give, mm."""
        near, far = self.depth.info["camera"]["depth_range_mm"]
        return float(near), float(far)

    @property
    def depth_eyes(self) -> int:
        """The camera eyes the depth model takes: 1 (left) or 2 (left and right)."""
        return self.depth.eyes

    @property
    def reads_right(self) -> bool:
        """Whether a call uses the right image: for a stereo depth model, or to refine the
        depth by stereo."""
        return self.depth.eyes == 2 or self.depth_refiner is not None

    @property
    def pose_stride_frames(self) -> int:
        """Frames between the two images of the pose net's training pairs."""
        return int(self.pose.info["motion"]["stride_frames"])

    def reset(self) -> None:
        """Forget the previous frame: the next call starts a new sequence (no pose)."""
        self._previous = None

    def __call__(
        self, left: np.ndarray, right: np.ndarray | None = None, *, motion: bool = True
    ) -> Prediction:
        """The `Prediction` of the next frame `left` (RGB uint8 (256, 256, 3)), with its `right`
        image for a stereo depth model and for the stereo refinement (without it a mono
        model's depth comes unrefined); see class. ``motion=False``:
        depth and labels only, for a run that poses its frames otherwise (the pose net is not
        run, and the previous frame stays what it was)."""
        image = image_batch(left)
        depth_input = image
        if self.depth.eyes == 2:
            if right is None:
                raise InferenceUsageError(
                    f"{self.depth.source}: a stereo depth model needs the right image too"
                )
            depth_input = pair_batch(image, image_batch(right))
        net_ms: dict[str, float] = {}
        depth = self._timed(self.depth, depth_input, net_ms)["depth_mm"][0, 0]
        seg = self._timed(self.seg, image, net_ms)
        depth = self._in_range(depth)
        if self.depth_refiner is not None and right is not None:
            start = time.perf_counter_ns()
            depth = self._in_range(self.depth_refiner.refine(left, right, depth).depth_mm)
            net_ms["depth_refine"] = (time.perf_counter_ns() - start) / 1e6
        T_prev_cur = self._motion((image, left, depth), net_ms) if motion else None
        return Prediction(
            depth_mm=depth,
            labels=seg["labels"][0],
            probs=seg["probs"][0],
            T_prev_cur=T_prev_cur,
            net_ms=net_ms,
        )

    def _in_range(self, depth: np.ndarray) -> np.ndarray:
        """`depth` (mm) with 0 where it is at or beyond the ends of the model's range."""
        near, far = self._valid_mm
        return np.where((depth > near) & (depth < far), depth, np.float32(0))

    def pair_motion(
        self, left_a: np.ndarray, left_b: np.ndarray, depth_a_mm: np.ndarray | None = None
    ) -> tuple[np.ndarray, dict[str, float]]:
        """``T_a_b`` (4×4, mm: maps points of b's camera into a's) of two frames (RGB uint8
        (256, 256, 3)), the pose net run once on the pair, refined with frame a's depth
        `depth_a_mm` (the `Prediction.depth_mm` of a) when given and the nets have a refiner;
        and its `net_ms`. The previous frame stays what it was."""
        net_ms: dict[str, float] = {}
        T = self._pair_T(image_batch(left_a), image_batch(left_b), net_ms)
        if depth_a_mm is not None:
            T = self._refined(left_a, left_b, depth_a_mm, T, net_ms)
        return T, net_ms

    def _motion(
        self, current: tuple[np.ndarray, np.ndarray, np.ndarray], net_ms: dict[str, float]
    ) -> np.ndarray | None:
        T_prev_cur = None
        if self._previous is not None:
            image, left, depth = self._previous
            T_prev_cur = self._pair_T(image, current[0], net_ms)
            T_prev_cur = self._refined(left, current[1], depth, T_prev_cur, net_ms)
        self._previous = current
        return T_prev_cur

    def _pair_T(self, a: np.ndarray, b: np.ndarray, net_ms: dict[str, float]) -> np.ndarray:
        """``T_a_b`` (float64) of two image batches (`image_batch`), the pose net run once."""
        return self._timed(self.pose, pair_batch(a, b), net_ms)["T"][0].astype(np.float64)

    def _refined(
        self,
        left_a: np.ndarray,
        left_b: np.ndarray,
        depth_a_mm: np.ndarray,
        T_a_b: np.ndarray,
        net_ms: dict[str, float],
    ) -> np.ndarray:
        if self.refiner is None:
            return T_a_b
        start = time.perf_counter_ns()
        refinement = self.refiner.refine(left_a, left_b, depth_a_mm, T_a_b)
        net_ms["pose_refine"] = (time.perf_counter_ns() - start) / 1e6
        self.refined += refinement.accepted
        self.refinements += 1
        return refinement.T_a_b

    @staticmethod
    def _timed(net: OnnxNet, x: np.ndarray, net_ms: dict[str, float]) -> dict[str, np.ndarray]:
        start = time.perf_counter_ns()
        out = net.run(x)
        net_ms[net.kind] = (time.perf_counter_ns() - start) / 1e6
        return out
