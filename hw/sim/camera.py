"""The simulated rig's camera model: OpenCV pinhole eyes with 5-coefficient lens distortion.

Frames follow the OpenCV optical convention (x right, y down, z forward), lengths are in mm and
pixel coordinates put the centre of pixel (u, v) at (u, v), as OpenCV does. A `PinholeCamera` is
the ground-truth calibration of one eye; `ray_directions()` turns it into the rays a renderer
casts, so that a rendered image is what the distorted lens would show and projecting a rendered
point with `project()` (that is, with `cv2.projectPoints`) lands on the pixel that saw it.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

# Undistortion runs to convergence (OpenCV's default is 5 fixed iterations, which leaves
# visible errors towards the corners of a wide-angle lens).
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)


@dataclass(frozen=True)
class PinholeCamera:
    """One eye: image size (px), focal lengths and principal point (px), and OpenCV distortion
    coefficients ``(k1, k2, p1, p2, k3)``."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if len(self.dist) != 5:
            raise ValueError(f"dist needs 5 coefficients (k1, k2, p1, p2, k3), got {self.dist}")
        object.__setattr__(self, "dist", tuple(float(c) for c in self.dist))

    @property
    def K(self) -> np.ndarray:
        """The 3×3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_coeffs(self) -> np.ndarray:
        """The distortion coefficients as OpenCV takes them, shape (5,)."""
        return np.array(self.dist)

    @property
    def horizontal_fov_rad(self) -> float:
        """Full horizontal field of view of the undistorted pinhole, radians."""
        return 2.0 * float(np.arctan(self.width / 2.0 / self.fx))

    def ray_directions(self, oversample: int = 1) -> np.ndarray:
        """Unit ray directions in the camera frame, (H·s, W·s, 3) float64, read-only.

        With ``oversample`` s > 1 each pixel gets an s×s grid of sub-pixel rays centred on the
        pixel centre (for anti-aliased rendering: average each s×s block). Computed once per
        camera and cached.
        """
        return _ray_directions(self, int(oversample))

    def undistort_pixels(self, pixels: np.ndarray) -> np.ndarray:
        """Normalised undistorted image coordinates (x/z, y/z) of distorted pixels (N, 2)."""
        pixels = np.ascontiguousarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        normalised = cv2.undistortPoints(
            pixels, self.K, self.dist_coeffs, criteria=_UNDISTORT_CRITERIA
        )
        return normalised.reshape(-1, 2)

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Distorted pixel coordinates (N, 2) of points (N, 3) in the camera frame (mm).

        Points must lie in front of the camera (z > 0); this is `cv2.projectPoints`.
        """
        points = np.ascontiguousarray(points_cam, dtype=np.float64).reshape(-1, 3)
        if np.any(points[:, 2] <= 0):
            raise ValueError("project: every point needs z > 0 in the camera frame")
        zero = np.zeros(3)
        pixels, _ = cv2.projectPoints(points, zero, zero, self.K, self.dist_coeffs)
        return pixels.reshape(-1, 2)


@functools.lru_cache(maxsize=16)
def _ray_directions(camera: PinholeCamera, oversample: int) -> np.ndarray:
    if oversample < 1:
        raise ValueError(f"oversample must be >= 1, got {oversample}")
    offsets = (np.arange(oversample) + 0.5) / oversample - 0.5
    u = (np.arange(camera.width)[:, None] + offsets).reshape(-1)
    v = (np.arange(camera.height)[:, None] + offsets).reshape(-1)
    uu, vv = np.meshgrid(u, v)
    normalised = camera.undistort_pixels(np.stack([uu, vv], axis=-1))
    rays = np.concatenate([normalised, np.ones((len(normalised), 1))], axis=1)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    rays = rays.reshape(len(v), len(u), 3)
    rays.setflags(write=False)
    return rays


@dataclass(frozen=True)
class StereoRig:
    """Two eyes and the pose of the right eye in the left eye's frame.

    ``T_left_right`` (4×4, mm) maps points from the right camera frame into the left one; its
    translation is the right eye's optical centre seen from the left eye (≈ +baseline along x).
    OpenCV's ``stereoCalibrate``/``stereoRectify`` take the inverse, `T_right_left`, as (R, T).
    """

    left: PinholeCamera
    right: PinholeCamera
    T_left_right: np.ndarray

    def __post_init__(self) -> None:
        pose = np.array(self.T_left_right, dtype=np.float64)
        if pose.shape != (4, 4) or not np.allclose(pose[3], [0, 0, 0, 1]):
            raise ValueError(f"T_left_right must be a 4×4 homogeneous transform, got {pose}")
        if not np.allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-9):
            raise ValueError("T_left_right's rotation is not orthonormal")
        pose.setflags(write=False)
        object.__setattr__(self, "T_left_right", pose)

    @property
    def T_right_left(self) -> np.ndarray:
        """Maps left-camera points into the right camera frame (OpenCV's stereo R, T)."""
        return np.linalg.inv(self.T_left_right)

    @property
    def baseline_mm(self) -> float:
        """Distance between the two optical centres, mm."""
        return float(np.linalg.norm(self.T_left_right[:3, 3]))


def arthroscope_rig() -> StereoRig:
    """The default simulated stereo arthroscope: the ground truth that calibration is scored on.

    Two 384×384 eyes with an 87.5° horizontal field of view (fx = 192 / tan(43.75°) ≈ 200.6 px),
    mild barrel distortion that differs slightly between the eyes, principal points a pixel or
    two off-centre, and the right eye 1.52 mm along +x of the left with a ~0.3° rotation.
    """
    f = 192.0 / np.tan(np.radians(87.5 / 2.0))
    left = PinholeCamera(
        width=384,
        height=384,
        fx=f,
        fy=f * 1.002,
        cx=192.8,
        cy=190.9,
        dist=(-0.12, 0.03, 4e-4, -3e-4, -0.004),
    )
    right = PinholeCamera(
        width=384,
        height=384,
        fx=f * 1.004,
        fy=f * 1.006,
        cx=190.7,
        cy=193.4,
        dist=(-0.115, 0.027, -2e-4, 5e-4, -0.003),
    )
    T_left_right = np.eye(4)
    T_left_right[:3, :3] = Rotation.from_euler("xyz", [0.12, -0.22, 0.15], degrees=True).as_matrix()
    T_left_right[:3, 3] = [1.52, 0.012, -0.008]
    return StereoRig(left=left, right=right, T_left_right=T_left_right)
