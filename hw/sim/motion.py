"""Ground-truth trajectories for the simulated rig, in millimetres and radians.

A `Motion` maps time (seconds since its start) to a 4×4 pose `T_world_x` of whatever follows
it: the camera tip, an EM sensor, a reference tool. Poses are smooth (C∞ sums of sinusoids), so
velocities and accelerations are defined everywhere, and deterministic, so a test can ask for
the truth at any time resolution after the fact.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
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
    base orientation (rotation vector, rad) composed with a small oscillating rotation vector,
    ``amplitude * sin(2π t / period + phase)`` per axis (rad); `started_at` shifts both along
    the path. The defaults give ~20 mm/s, mostly in x/y, with a few degrees of tilt and roll,
    inside an Aurora planar field generator's volume.
    """

    centre_mm: tuple[float, float, float] = (0.0, 0.0, -250.0)
    amplitude_mm: tuple[float, float, float] = (20.0, 12.0, 4.0)
    period_s: tuple[float, float, float] = (6.0, 4.5, 9.0)
    phase_rad: tuple[float, float, float] = (0.0, 0.7, 1.9)
    base_rotvec_rad: tuple[float, float, float] = (np.pi, 0.0, 0.0)
    rotation_amplitude_rad: tuple[float, float, float] = (0.08, 0.06, 0.15)
    rotation_period_s: tuple[float, float, float] = (7.0, 5.0, 8.0)
    rotation_phase_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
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
        wobble = np.asarray(self.rotation_amplitude_rad) * np.sin(
            rotation_omega * t + np.asarray(self.rotation_phase_rad)
        )
        rotation = self._base * Rotation.from_rotvec(wobble)
        return make_pose(rotation, translation).reshape(-1, 4, 4)

    def pose_at(self, t_s: float) -> np.ndarray:
        return self.poses_at(np.array([t_s]))[0]

    def started_at(self, start_s: float) -> SweepMotion:
        """The same sweep with time 0 where this one is at `start_s` seconds: its pose at ``t``
        is this one's at ``start_s + t``."""

        def advanced(phases: tuple[float, ...], periods: tuple[float, ...]) -> tuple:
            return tuple(
                float((p + 2 * np.pi * start_s / T) % (2 * np.pi))
                for p, T in zip(phases, periods, strict=True)
            )

        return replace(
            self,
            phase_rad=advanced(self.phase_rad, self.period_s),
            rotation_phase_rad=advanced(self.rotation_phase_rad, self.rotation_period_s),
        )


def look_at(
    eye_mm: np.ndarray, target_mm: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)
) -> np.ndarray:
    """`T_world_cam` (4×4) of an OpenCV camera at ``eye_mm`` looking at ``target_mm``.

    The camera's z axis points at the target and its y axis (image down) points as far away
    from ``up`` as it can, so ``up`` appears at the top of the image.
    """
    eye, target, up = (np.asarray(a, dtype=float) for a in (eye_mm, target_mm, up))
    z = target - eye
    if np.linalg.norm(z) < 1e-9:
        raise ValueError(f"look_at: eye and target coincide at {eye}")
    z /= np.linalg.norm(z)
    y = -(up - np.dot(up, z) * z)
    if np.linalg.norm(y) < 1e-9:
        raise ValueError(f"look_at: viewing direction {z} is parallel to up {up}")
    y /= np.linalg.norm(y)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([np.cross(y, z), y, z], axis=1)
    pose[:3, 3] = eye
    return pose


@dataclass(frozen=True)
class TiltMotion:
    """A calibration sweep: the camera tilts and rolls in front of a planar target.

    The camera keeps aiming near ``aim_mm`` (a point on the board, board frame) from about
    ``distance_mm`` away, while its viewing direction tilts about the board's x and y axes by up
    to ``tilt_amplitude_rad`` either way (0.4 rad ⇒ a 46° spread), it rolls about its own axis,
    the aim point wanders by ``wander_mm`` (so the board visits the image corners) and the
    distance breathes by ``distance_amplitude_mm``. With identity tilt and roll the camera axes
    are the board's axes (board x right, y down, z away from the camera). Gives `T_world_cam`
    for a board at ``T_world_board``.
    """

    T_world_board: np.ndarray
    aim_mm: tuple[float, float] = (0.0, 0.0)
    distance_mm: float = 20.0
    distance_amplitude_mm: float = 5.0
    tilt_amplitude_rad: tuple[float, float] = (0.4, 0.4)
    roll_amplitude_rad: float = 0.3
    wander_mm: tuple[float, float] = (3.0, 3.0)
    period_s: tuple[float, float, float, float] = (7.0, 5.0, 11.0, 13.0)

    def __post_init__(self) -> None:
        if any(p <= 0 for p in self.period_s):
            raise ValueError(f"TiltMotion.period_s must be positive, got {self.period_s}")
        if self.distance_mm <= self.distance_amplitude_mm:
            raise ValueError(
                f"TiltMotion.distance_mm ({self.distance_mm}) must exceed the amplitude "
                f"({self.distance_amplitude_mm}) or the camera crosses the board"
            )

    def poses_at(self, t_s: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        w = 2 * np.pi / np.asarray(self.period_s)
        tilt_x = self.tilt_amplitude_rad[0] * np.sin(w[0] * t)
        tilt_y = self.tilt_amplitude_rad[1] * np.sin(w[1] * t + 1.1)
        roll = self.roll_amplitude_rad * np.sin(w[2] * t + 0.4)
        distance = self.distance_mm + self.distance_amplitude_mm * np.sin(w[3] * t + 2.0)
        aim = np.stack(
            [
                self.aim_mm[0] + self.wander_mm[0] * np.sin(w[2] * t + 2.3),
                self.aim_mm[1] + self.wander_mm[1] * np.sin(w[3] * t + 0.2),
                np.zeros_like(t),
            ],
            axis=1,
        )
        tilt = Rotation.from_rotvec(np.stack([tilt_x, tilt_y, np.zeros_like(t)], axis=1))
        orientation = tilt * Rotation.from_rotvec(np.outer(roll, [0.0, 0.0, 1.0]))
        position = aim - distance[:, None] * tilt.apply([0.0, 0.0, 1.0])
        T_board_cam = make_pose(orientation, position).reshape(-1, 4, 4)
        return np.asarray(self.T_world_board) @ T_board_cam

    def pose_at(self, t_s: float) -> np.ndarray:
        return self.poses_at(np.array([t_s]))[0]


@dataclass(frozen=True, eq=False)
class SensorMotion:
    """A sensor rigidly fixed to a carrier, seen by a tracker `latency_ns` late:
    ``T_world_sensor(t) = T_world_carrier(t − latency) @ inv(T_sensor_carrier)``.

    With the camera trajectory as carrier and ``T_sensor_cam`` this is the EM sensor on the
    endoscope tip; with the identity it is a plain tool delayed by the latency.
    """

    carrier: Motion
    T_sensor_carrier: np.ndarray
    latency_ns: int = 0

    def poses_at(self, t_s: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t_s, dtype=float)) - self.latency_ns / 1e9
        T_carrier_sensor = np.linalg.inv(self.T_sensor_carrier)
        return np.asarray(self.carrier.poses_at(t)) @ T_carrier_sensor

    def pose_at(self, t_s: float) -> np.ndarray:
        return self.poses_at(np.array([t_s]))[0]
