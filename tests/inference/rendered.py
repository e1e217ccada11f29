"""Rendered, rectified stereo frames of the simulated knee with their true depth and motion, for
tests of the warps and losses (a few ray casts, ~0.3 s a stereo pair)."""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from capture.calib_files import RemapRectifier, load_calibration, write_rig_truth
from capture.dataset import relative_motion
from hw.sim.camera import arthroscope_rig
from hw.sim.phantom import knee_phantom
from hw.sim.render import StereoRenderer


@dataclass(frozen=True)
class RectifiedPair:
    left: np.ndarray  # (256, 256, 3) uint8 RGB, rectified
    right: np.ndarray
    depth_mm: np.ndarray  # (256, 256) float32 z-depth in the rectified left camera, 0 = none
    labels: np.ndarray


@dataclass(frozen=True)
class RenderedSequence:
    frames: list[RectifiedPair]
    T_t_t1: list[np.ndarray]  # true X_{t→t+1} between consecutive frames, rect frame (mm)
    K: np.ndarray
    baseline_mm: float


def render_sequence(
    folder: Path, times_s: tuple[float, ...], look: str = "printed", speed: float = 1.0
) -> RenderedSequence:
    rig = arthroscope_rig()
    phantom = knee_phantom(look)
    motion = phantom.portal_motion(0, 3.0)
    truth = SimpleNamespace(
        stereo=rig, T_sensor_cam=np.eye(4), tracker_latency_ns=0, camera_latency_ns=0
    )
    rectifier = RemapRectifier(load_calibration(write_rig_truth(folder / "calibration", truth)))
    renderer = StereoRenderer(phantom, rig, seed=1)
    frames, poses = [], []
    for t in times_s:
        T = motion.pose_at(t * speed)
        view = renderer.render(T)
        left, right = rectifier.apply(view.left.bgr, view.right.bgr)
        frames.append(
            RectifiedPair(
                left[..., ::-1].copy(),
                right[..., ::-1].copy(),
                rectifier.depth(view.left.depth_mm),
                rectifier.labels(view.left.labels),
            )
        )
        poses.append(T)
    motions = [relative_motion(a, b, rectifier.R1) for a, b in itertools.pairwise(poses)]
    return RenderedSequence(frames, motions, rectifier.K, float(rectifier.baseline_mm))
