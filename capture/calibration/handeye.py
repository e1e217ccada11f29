"""Hand-eye calibration: ``T_sensor_cam`` from views of a still board and tracker poses.

For view i the board is seen by the camera at ``T_cam_board_i`` (solvePnP) while the tracker
reports ``T_world_sensor_i``; the board does not move, so
``T_world_sensor_i @ T_sensor_cam @ T_cam_board_i = T_world_board`` for every i (an AX = XB
problem: gripper = sensor, base = world, target = board). `cv2.calibrateHandEye` gives a first
estimate (Tsai, Park, Horaud, Andreff or Daniilidis: ``method``). It is then refined with
`scipy.optimize.least_squares` over ``T_sensor_cam``, ``T_world_board`` and a small correction
of each tracker pose, minimising the reprojection error of every corner (weighted by the corner
noise) plus the corrections weighted by the tracker's noise: the maximum-likelihood estimate
when both the camera and the tracker are noisy.

Residuals reported per view: the rotation (°) and translation (mm) by which the chain
``T_world_sensor_i @ T_sensor_cam @ T_cam_board_i`` misses ``T_world_board``, and the RMS
distance (mm) between the board's corners placed by that chain and where they are.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix
from scipy.spatial.transform import Rotation

from capture.errors import CalibrationError

METHODS = {
    "tsai": cv2.CALIB_HAND_EYE_TSAI,
    "park": cv2.CALIB_HAND_EYE_PARK,
    "horaud": cv2.CALIB_HAND_EYE_HORAUD,
    "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
    "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
}
MIN_VIEWS = 5


@dataclass(frozen=True)
class HandEyeView:
    """One view: the tracker's `T_world_sensor` and the board corners seen by the left eye:
    `object_points` (N, 3) mm in the board frame and `corners_px` (N, 2) distorted pixels."""

    name: str
    T_world_sensor: np.ndarray
    object_points: np.ndarray
    corners_px: np.ndarray


@dataclass(frozen=True)
class HandEyeResult:
    T_sensor_cam: np.ndarray
    T_world_board: np.ndarray
    T_sensor_cam_initial: np.ndarray
    method: str
    views: tuple[str, ...]
    rotation_residual_deg: np.ndarray
    translation_residual_mm: np.ndarray
    projected_mm: np.ndarray
    reprojection_rms_px: float
    rotation_spread_deg: float
    warnings: tuple[str, ...] = field(default_factory=tuple)

    def summary(self) -> str:
        return (
            f"hand-eye ({self.method} + refinement, {len(self.views)} views, rotation spread "
            f"{self.rotation_spread_deg:.0f}°): residuals {rms(self.rotation_residual_deg):.2f}° "
            f"/ {rms(self.translation_residual_mm):.2f} mm RMS, corners "
            f"{rms(self.projected_mm):.2f} mm, reprojection {self.reprojection_rms_px:.2f} px"
        )


def rms(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(values)))) if len(values) else float("nan")


def _pose(rotvec: np.ndarray, t: np.ndarray) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    pose[:3, 3] = t
    return pose


def _vec(pose: np.ndarray) -> np.ndarray:
    return np.concatenate([Rotation.from_matrix(pose[:3, :3]).as_rotvec(), pose[:3, 3]])


def _project(points_cam: np.ndarray, K: np.ndarray, D: np.ndarray, fisheye: bool) -> np.ndarray:
    zero = np.zeros(3)
    if fisheye:
        pixels, _ = cv2.fisheye.projectPoints(points_cam.reshape(-1, 1, 3), zero, zero, K, D)
    else:
        pixels, _ = cv2.projectPoints(points_cam, zero, zero, K, D)
    return pixels.reshape(-1, 2)


def board_pose(view: HandEyeView, K: np.ndarray, D: np.ndarray, fisheye: bool) -> np.ndarray:
    """`T_cam_board` of one view by PnP (on undistorted points for the fisheye model)."""
    image = view.corners_px.reshape(-1, 1, 2).astype(np.float64)
    if fisheye:
        image = cv2.fisheye.undistortPoints(image, K, D, P=K)
        D = np.zeros(5)
    ok, rvec, tvec = cv2.solvePnP(
        view.object_points.astype(np.float64), image, K, D, flags=cv2.SOLVEPNP_ITERATIVE
    )
    if not ok:
        raise CalibrationError(f"view {view.name}: the board pose could not be solved (PnP)")
    return _pose(rvec.ravel(), tvec.ravel())


def rotation_spread(T_world_sensor: np.ndarray) -> tuple[float, float]:
    """(largest angle between two sensor orientations, °; the second-largest singular value of
    the relative rotation vectors, °): the second is small when every rotation is about one
    axis, which leaves the hand-eye translation along it undetermined."""
    rotations = Rotation.from_matrix(T_world_sensor[:, :3, :3])
    relative = (rotations[0].inv() * rotations).as_rotvec()
    pairwise = max(
        float(np.max((rotations[i].inv() * rotations).magnitude())) for i in range(len(rotations))
    )
    centred = relative - relative.mean(axis=0)
    singular = np.linalg.svd(centred, compute_uv=False) / np.sqrt(len(relative))
    return float(np.degrees(pairwise)), float(np.degrees(singular[1]))


def calibrate_hand_eye(
    views: list[HandEyeView],
    K: np.ndarray,
    D: np.ndarray,
    method: str = "park",
    fisheye: bool = False,
    corner_sigma_px: float = 0.2,
    tracker_sigma: tuple[float, float] = (0.5, 0.3),
    min_spread_deg: float = 30.0,
) -> HandEyeResult:
    """Estimate `T_sensor_cam`. `tracker_sigma` is the tracker's (position mm, rotation °) RMS
    noise; `min_spread_deg` the rotation spread below which a warning is given."""
    if method not in METHODS:
        raise CalibrationError(f"unknown hand-eye method {method!r}: use one of {list(METHODS)}")
    if len(views) < MIN_VIEWS:
        raise CalibrationError(
            f"hand-eye needs at least {MIN_VIEWS} views with both the board and a valid tracker "
            f"pose, got {len(views)}"
        )
    T_ws = np.stack([v.T_world_sensor for v in views])
    T_cb = np.stack([board_pose(v, K, D, fisheye) for v in views])
    R_sc, t_sc = cv2.calibrateHandEye(
        T_ws[:, :3, :3], T_ws[:, :3, 3], T_cb[:, :3, :3], T_cb[:, :3, 3], method=METHODS[method]
    )
    initial = np.eye(4)
    initial[:3, :3], initial[:3, 3] = R_sc, t_sc.ravel()
    chain = T_ws @ initial @ T_cb
    T_wb = np.eye(4)
    T_wb[:3, :3] = Rotation.from_matrix(chain[:, :3, :3]).mean().as_matrix()
    T_wb[:3, 3] = chain[:, :3, 3].mean(axis=0)

    n = len(views)
    sigma_t = tracker_sigma[0] / np.sqrt(3)
    sigma_r = np.radians(tracker_sigma[1]) / np.sqrt(3)
    T_bc = np.linalg.inv(T_cb)

    # 1. the tracker poses the chain predicts, against the measured ones (weighted by the
    #    tracker's noise): fast, and nearly the answer, as PnP poses are far more precise
    def pose_residuals(x: np.ndarray) -> np.ndarray:
        T_cam_sensor = np.linalg.inv(_pose(x[0:3], x[3:6]))
        predicted = _pose(x[6:9], x[9:12]) @ T_bc @ T_cam_sensor
        miss = np.linalg.inv(T_ws) @ predicted
        rotvec = Rotation.from_matrix(miss[:, :3, :3]).as_rotvec() / sigma_r
        return np.concatenate([rotvec, miss[:, :3, 3] / sigma_t], axis=1).ravel()

    x0 = np.concatenate([_vec(initial), _vec(T_wb)])
    x_pose = least_squares(pose_residuals, x0, method="lm").x

    # 2. maximum likelihood over the corners: x = [T_sensor_cam, T_world_board, a correction of
    #    each tracker pose in units of its σ], started from step 1 with the corrections that
    #    make the chain exact
    counts = [len(v.object_points) for v in views]
    offsets = np.concatenate([[0], np.cumsum(counts)]) * 2

    view_of = np.repeat(np.arange(n), counts)  # the view of each corner
    points = np.concatenate([v.object_points for v in views])
    observed = np.concatenate([v.corners_px for v in views])

    def residuals(x: np.ndarray) -> np.ndarray:
        T_cam_sensor = np.linalg.inv(_pose(x[0:3], x[3:6]))
        T_world_board = _pose(x[6:9], x[9:12])
        d = x[12:].reshape(n, 6)
        correction = np.zeros((n, 4, 4))
        correction[:, :3, :3] = Rotation.from_rotvec(d[:, :3] * sigma_r).as_matrix()
        correction[:, :3, 3] = d[:, 3:] * sigma_t
        correction[:, 3, 3] = 1.0
        T_cam_board = T_cam_sensor @ np.linalg.inv(T_ws @ correction) @ T_world_board
        pose = T_cam_board[view_of]
        cam = np.einsum("nij,nj->ni", pose[:, :3, :3], points) + pose[:, :3, 3]
        error = _project(cam, K, D, fisheye) - observed
        return np.concatenate([error.ravel() / corner_sigma_px, x[12:]])

    sparsity = lil_matrix((offsets[-1] + 6 * n, 12 + 6 * n), dtype=int)
    for i in range(n):
        rows = slice(offsets[i], offsets[i + 1])
        sparsity[rows, 0:12] = 1
        sparsity[rows, 12 + 6 * i : 18 + 6 * i] = 1
    sparsity[offsets[-1] :, 12:] = np.eye(6 * n, dtype=int)
    corrections = pose_residuals(x_pose)
    solution = least_squares(
        residuals,
        np.concatenate([x_pose, corrections]),
        jac_sparsity=sparsity,
        method="trf",
        max_nfev=30,
    )
    x = solution.x
    T_sensor_cam, T_world_board = _pose(x[0:3], x[3:6]), _pose(x[6:9], x[9:12])
    reprojection = solution.fun[: offsets[-1]] * corner_sigma_px

    chain = T_ws @ T_sensor_cam @ T_cb
    miss = np.linalg.inv(T_world_board) @ chain
    rotation_deg = np.degrees(Rotation.from_matrix(miss[:, :3, :3]).magnitude())
    translation_mm = np.linalg.norm(chain[:, :3, 3] - T_world_board[:3, 3], axis=1)
    projected = []
    for view, T in zip(views, chain, strict=True):
        placed = view.object_points @ T[:3, :3].T + T[:3, 3]
        truth = view.object_points @ T_world_board[:3, :3].T + T_world_board[:3, 3]
        projected.append(np.sqrt(np.mean(np.sum((placed - truth) ** 2, axis=1))))
    spread, second = rotation_spread(T_ws)
    warnings = []
    if spread < min_spread_deg:
        warnings.append(
            f"rotation spread of the views is only {spread:.0f}° (want ≥ {min_spread_deg:.0f}°): "
            "tilt the scope more between views, or the hand-eye is unreliable"
        )
    elif second < 0.15 * spread / 2:
        warnings.append(
            "the views rotate about nearly one axis: also tilt about a second axis, or the "
            "hand-eye translation along that axis is unreliable"
        )
    return HandEyeResult(
        T_sensor_cam=T_sensor_cam,
        T_world_board=T_world_board,
        T_sensor_cam_initial=initial,
        method=method,
        views=tuple(v.name for v in views),
        rotation_residual_deg=rotation_deg,
        translation_residual_mm=translation_mm,
        projected_mm=np.asarray(projected),
        reprojection_rms_px=rms(reprojection),
        rotation_spread_deg=spread,
        warnings=tuple(warnings),
    )
