"""Simulated calibration sessions with known truth: board views and tracker poses.

A board sits still in the tracker's world; the camera sweeps in front of it along a
`hw.sim.motion.TiltMotion` (tilting ±23° about two axes: a 46° spread, rolling, wandering and
changing distance), and each view is rendered for both eyes of `hw.sim.camera.arthroscope_rig`
through `hw.sim.targets`. The EM sensor rides on the camera (``T_world_sensor = T_world_cam @
inv(T_sensor_cam)``) and is reported with Aurora-like noise: ``hw.ndi.sim_model``'s model and
numbers (0.5 mm RMS 3D position, 0.3° RMS rotation angle, isotropic).

`sim_live_source` is the same board and sweep as a live camera: a `hw.endoscope.sim.
SimulatedEndoscope` whose renderer, `BoardRenderer`, draws the board for the pose of each frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from capture.calibration.inputs import ImagePair
from capture.calibration.targets import BoardConfig
from hw.endoscope.sim import SimulatedEndoscope
from hw.ndi.sim_model import ModelConfig
from hw.sim.camera import PinholeCamera, StereoRig, arthroscope_rig
from hw.sim.motion import TiltMotion, make_pose
from hw.sim.targets import PlanarTarget

# The simulated Aurora's noise (RMS 3D position, mm; RMS rotation angle, degrees).
POSITION_NOISE_MM = ModelConfig.position_noise_mm
ROTATION_NOISE_DEG = ModelConfig.rotation_noise_deg


def default_T_sensor_cam() -> np.ndarray:
    """The simulated rig's sensor mount, ``T_sensor_cam`` (4×4, mm): `hw.sim.rig.RigConfig`'s
    default, the one place it is written down (imported here, as the rig module loads the
    phantom's libraries)."""
    from hw.sim.rig import RigConfig

    return RigConfig().T_sensor_cam


def default_T_world_board() -> np.ndarray:
    """The board lying in the middle of an Aurora's field volume, facing the generator."""
    return make_pose(
        Rotation.from_euler("xyz", [180.0, 10.0, 30.0], degrees=True),
        np.array([15.0, -20.0, -240.0]),
    )


@dataclass(frozen=True)
class SimSession:
    """Rendered `pairs` (calibration views) and `heldout` pairs (validation), with their truth:
    `T_world_cam` per pair, the tracker's noisy `T_world_sensor` per pair, and the rig."""

    board: BoardConfig
    rig: StereoRig
    T_sensor_cam: np.ndarray
    T_world_board: np.ndarray
    pairs: list[ImagePair]
    T_world_cam: np.ndarray
    T_world_sensor: np.ndarray
    heldout: list[ImagePair]


def noisy(
    T_true: np.ndarray,
    rng: np.random.Generator,
    position_mm: float = POSITION_NOISE_MM,
    rotation_deg: float = ROTATION_NOISE_DEG,
) -> np.ndarray:
    """Poses (N, 4, 4) with the tracker's noise: per-axis σ = RMS / √3 in position and in the
    rotation vector, composed on the right as `hw.ndi.sim_model` does."""
    T_true = np.asarray(T_true, dtype=np.float64).reshape(-1, 4, 4)
    out = T_true.copy()
    n = len(T_true)
    out[:, :3, 3] += rng.normal(0.0, position_mm / np.sqrt(3), (n, 3))
    wobble = Rotation.from_rotvec(rng.normal(0.0, np.radians(rotation_deg) / np.sqrt(3), (n, 3)))
    out[:, :3, :3] = (Rotation.from_matrix(T_true[:, :3, :3]) * wobble).as_matrix()
    return out


def camera_path(board: BoardConfig, T_world_board: np.ndarray, tilt_rad: float = 0.4):
    """The sweep in front of `board`: it fills about half the image at the mean distance and
    wanders far enough for its corners to reach the image corners."""
    target = board.sim_target()
    cols, rows = board.squares
    # ChArUco markers are small: come closer so that their bits stay resolvable
    distance = (1.15 if board.kind == "checkerboard" else 0.9) * max(cols, rows) * board.square_mm
    return TiltMotion(
        T_world_board,
        aim_mm=tuple(target.centre_mm[:2]),
        distance_mm=distance,
        distance_amplitude_mm=0.15 * distance,
        tilt_amplitude_rad=(tilt_rad, tilt_rad),
        wander_mm=(0.45 * distance, 0.45 * distance),
    )


def simulate(
    board: BoardConfig,
    n_views: int = 30,
    n_heldout: int = 8,
    seed: int = 0,
    tilt_rad: float = 0.4,
    rig: StereoRig | None = None,
    T_sensor_cam: np.ndarray | None = None,
    tracker_noise: tuple[float, float] = (POSITION_NOISE_MM, ROTATION_NOISE_DEG),
) -> SimSession:
    """Render `n_views` calibration pairs and `n_heldout` validation pairs (other poses)."""
    rig = rig or arthroscope_rig()
    T_sensor_cam = default_T_sensor_cam() if T_sensor_cam is None else T_sensor_cam
    T_world_board = default_T_world_board()
    target = board.sim_target()
    motion = camera_path(board, T_world_board, tilt_rad)
    rng = np.random.default_rng(seed)
    candidates = np.arange(0.0, 600.0, 60.0 / max(n_views, 1)) + 0.37 * seed
    held_candidates = candidates + 30.0 / max(n_views, 1) + 0.11
    times = _in_view(board, rig, motion, T_world_board, candidates, n_views)
    held_times = _in_view(board, rig, motion, T_world_board, held_candidates, n_heldout)
    T_world_cam = motion.poses_at(times)

    def render(poses: np.ndarray, t_s: np.ndarray, prefix: str) -> list[ImagePair]:
        pairs = []
        for i, (T, t) in enumerate(zip(poses, t_s, strict=True)):
            T_left_board = np.linalg.inv(T) @ T_world_board
            left, right = target.render_stereo(rig, T_left_board, rng)
            t_ns = 1_000_000_000 + round(t * 1e9)
            pairs.append(ImagePair(f"{prefix}{i:03d}", left.bgr, right.bgr, t_ns))
        return pairs

    pairs = render(T_world_cam, times, "_")
    heldout = render(motion.poses_at(held_times), held_times, "_heldout")
    T_world_sensor = noisy(T_world_cam @ np.linalg.inv(T_sensor_cam), rng, *tracker_noise)
    return SimSession(
        board, rig, T_sensor_cam, T_world_board, pairs, T_world_cam, T_world_sensor, heldout
    )


def _in_view(
    board: BoardConfig,
    rig: StereoRig,
    motion: TiltMotion,
    T_world_board: np.ndarray,
    times: np.ndarray,
    n: int,
    margin_px: float = 8.0,
) -> np.ndarray:
    """The first `n` of `times` at which both eyes see every corner of the board."""
    points = board.object_points()
    kept: list[float] = []
    if n == 0:
        return np.asarray(kept)
    for t, T_world_cam in zip(times, motion.poses_at(times), strict=True):
        T_left_board = np.linalg.inv(T_world_cam) @ T_world_board
        inside = True
        for eye, T in ((rig.left, T_left_board), (rig.right, rig.T_right_left @ T_left_board)):
            cam = points @ T[:3, :3].T + T[:3, 3]
            px = eye.project(cam) if np.all(cam[:, 2] > 0) else np.full((1, 2), -1.0)
            inside &= bool(
                np.all((px > margin_px) & (px < [eye.width - margin_px, eye.height - margin_px]))
            )
        if inside:
            kept.append(t)
        if len(kept) == n:
            break
    return np.asarray(kept)


def rotation_error_deg(T_a: np.ndarray, T_b: np.ndarray) -> float:
    return float(np.degrees(Rotation.from_matrix(T_a[:3, :3].T @ T_b[:3, :3]).magnitude()))


# ---------------------------------------------------------------------- live


@dataclass(frozen=True)
class BoardEyeRender:
    """One eye's view of the board: `bgr` (H, W, 3) uint8, `depth_mm` (H, W) float32 z-depth of
    the printed area (0 elsewhere), `labels` (H, W) uint8 (1 on the printed area, 0 elsewhere)."""

    bgr: np.ndarray
    depth_mm: np.ndarray
    labels: np.ndarray


@dataclass(frozen=True)
class BoardStereoRender:
    left: BoardEyeRender
    right: BoardEyeRender


class BoardRenderer:
    """A still board at `T_world_board` seen through `rig` (`hw.endoscope.sim.Renderer`):
    `render(T_world_cam)` (the left eye's pose) draws both eyes with `PlanarTarget.render`,
    the noise drawn from one generator seeded `seed`. Called from the source's capture thread
    only (the generator is not shared)."""

    def __init__(
        self, target: PlanarTarget, rig: StereoRig, T_world_board: np.ndarray, seed: int = 0
    ) -> None:
        self.target = target
        self.rig = rig
        self.T_world_board = np.asarray(T_world_board, dtype=np.float64)
        self._rng = np.random.default_rng(seed)

    def render(self, T_world_cam: np.ndarray) -> BoardStereoRender:
        T_left_board = np.linalg.inv(T_world_cam) @ self.T_world_board
        left, right = self.target.render_stereo(self.rig, T_left_board, self._rng)
        T_right_board = self.rig.T_right_left @ T_left_board
        return BoardStereoRender(
            self._eye(left.bgr, self.rig.left, T_left_board),
            self._eye(right.bgr, self.rig.right, T_right_board),
        )

    def _eye(
        self, bgr: np.ndarray, camera: PinholeCamera, T_cam_board: np.ndarray
    ) -> BoardEyeRender:
        T_board_cam = np.linalg.inv(T_cam_board)
        rays_cam = camera.ray_directions()
        rays = rays_cam @ T_board_cam[:3, :3].T
        origin = T_board_cam[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -origin[2] / rays[..., 2]
        x, y = origin[0] + t * rays[..., 0], origin[1] + t * rays[..., 1]
        width, height = self.target.size_mm
        x0, y0 = self.target.origin_mm
        on_board = (t > 0) & (x >= x0) & (x <= x0 + width) & (y >= y0) & (y <= y0 + height)
        depth = np.where(on_board, t * rays_cam[..., 2], 0.0).astype(np.float32)
        return BoardEyeRender(bgr, depth, on_board.astype(np.uint8))


def sim_live_source(
    board: BoardConfig,
    fps: float = 25.0,
    seed: int = 0,
    tilt_rad: float = 0.4,
    rig: StereoRig | None = None,
    **kwargs: object,
) -> SimulatedEndoscope:
    """A live simulated camera sweeping in front of `board` (`camera_path`), in real time at
    `fps`: frames the renderer is too slow for are lost, as from a real camera (`kwargs` go to
    `SimulatedEndoscope`)."""
    rig = rig or arthroscope_rig()
    T_world_board = default_T_world_board()
    renderer = BoardRenderer(board.sim_target(), rig, T_world_board, seed)
    motion = camera_path(board, T_world_board, tilt_rad)
    return SimulatedEndoscope(renderer, motion, fps, seed=seed, **kwargs)  # type: ignore[arg-type]
