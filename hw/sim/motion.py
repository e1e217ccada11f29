"""Ground-truth trajectories for the simulated rig, in millimetres and radians.

A `Motion` maps time (seconds since its start) to a 4×4 pose `T_world_x` of whatever follows
it: the camera tip, an EM sensor, a reference tool. Poses are smooth (C∞ sums of sinusoids), so
velocities and accelerations are defined everywhere, and deterministic, so a test can ask for
the truth at any time resolution after the fact.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from scipy.spatial.transform import Rotation


class Motion(Protocol):
    def pose_at(self, t_s: float) -> np.ndarray:
        """`T_world_x` (4×4 float64, mm) at `t_s` seconds."""
        ...

    def poses_at(self, t_s: np.ndarray) -> np.ndarray:
        """The same for an array of N times: (N, 4, 4)."""
        ...


def make_pose(rotation: Rotation, translation_mm: np.ndarray) -> np.ndarray:
    """4×4 homogeneous transforms from rotations and translations (mm); batched when the
    rotation holds several."""
    matrix = rotation.as_matrix()
    batched = matrix.ndim == 3
    matrix = matrix.reshape(-1, 3, 3)
    pose = np.zeros((len(matrix), 4, 4))
    pose[:, :3, :3] = matrix
    pose[:, :3, 3] = np.asarray(translation_mm, dtype=float).reshape(-1, 3)
    pose[:, 3, 3] = 1.0
    return pose if batched else pose[0]


@dataclass(frozen=True)
class StaticPose:
    """A tool that does not move (a reference sensor taped to the table)."""

    T_world_x: np.ndarray

    def pose_at(self, t_s: float) -> np.ndarray:
        return self.T_world_x.copy()

    def poses_at(self, t_s: np.ndarray) -> np.ndarray:
        return np.broadcast_to(self.T_world_x, (len(np.atleast_1d(t_s)), 4, 4)).copy()


@dataclass(frozen=True)
class SweepMotion:
    """A smooth sweep around a centre: each axis oscillates with its own amplitude and period.

    Translation: ``centre + amplitude * sin(2π t / period + phase)`` per axis (mm). Rotation: a
    base orientation (rotation vector, rad) composed with a small oscillating rotation vector.
    The defaults give ~20 mm/s, mostly in x/y, with a few degrees of tilt and roll, inside an
    Aurora planar field generator's volume.
    """

    centre_mm: tuple[float, float, float] = (0.0, 0.0, -250.0)
    amplitude_mm: tuple[float, float, float] = (20.0, 12.0, 4.0)
    period_s: tuple[float, float, float] = (6.0, 4.5, 9.0)
    phase_rad: tuple[float, float, float] = (0.0, 0.7, 1.9)
    base_rotvec_rad: tuple[float, float, float] = (np.pi, 0.0, 0.0)
    rotation_amplitude_rad: tuple[float, float, float] = (0.08, 0.06, 0.15)
    rotation_period_s: tuple[float, float, float] = (7.0, 5.0, 8.0)
    _base: Rotation = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("period_s", "rotation_period_s"):
            if any(p <= 0 for p in getattr(self, name)):
                raise ValueError(f"SweepMotion.{name} must be positive, got {getattr(self, name)}")
        object.__setattr__(self, "_base", Rotation.from_rotvec(self.base_rotvec_rad))

    def poses_at(self, t_s: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t_s, dtype=float))[:, None]
        omega = 2 * np.pi / np.asarray(self.period_s)
        translation = np.asarray(self.centre_mm) + np.asarray(self.amplitude_mm) * np.sin(
            omega * t + np.asarray(self.phase_rad)
        )
        rotation_omega = 2 * np.pi / np.asarray(self.rotation_period_s)
        wobble = np.asarray(self.rotation_amplitude_rad) * np.sin(rotation_omega * t)
        rotation = self._base * Rotation.from_rotvec(wobble)
        return make_pose(rotation, translation).reshape(-1, 4, 4)

    def pose_at(self, t_s: float) -> np.ndarray:
        return self.poses_at(np.array([t_s]))[0]
