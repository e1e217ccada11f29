"""Ray-cast stereo rendering of a `Phantom` as the arthroscope sees it, with ground truth.

Both eyes are cast in one `RaycastingScene.cast_rays` call (Open3D, CPU, Embree) through the
distorted rays of the camera model, so the images, depth maps and label maps are exactly what
the calibrated, distorted lens would deliver. Shading models an arthroscope's tip light:

- a point light at the rig's centre (between the eyes) with inverse-square falloff;
- Lambertian diffuse plus Blinn-Phong specular highlights (``cos^s ≈ exp(s (cos − 1))``),
  with per-class strength and shininess s from the phantom's look;
- smoothly interpolated vertex normals (barycentric), turned to face the viewer;
- lens vignetting ``cos(θ)^k`` of each ray's angle to the optical axis;
- exposure gain, signal-dependent sensor noise (shot + read) in the linear domain, the sRGB
  curve with clipping (so over-exposure saturates and under-exposure crushes), and a slight
  optical blur.

Depth is z-depth in mm along each eye's optical axis (``t_hit`` along the unit ray × the ray's
z component), 0 where nothing was hit; labels are the hit part's class, 0 for background.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from hw.sim.camera import StereoRig
from hw.sim.phantom import Phantom

_MISS_T_MM = np.float32(1e4)  # where missed rays are parked for shading (lit by nothing)


@dataclass(frozen=True)
class SensorModel:
    """Tip light and sensor: ``light_power_mm2`` is the linear signal of a white Lambertian
    surface facing the light 1 mm away (so at d mm it is power / d²); ``vignetting`` the
    exponent k of cos(θ)^k; noise as variance ``shot_noise`` × signal + ``read_noise``²
    (linear signal, 1 = full scale); the output curve is sRGB's (a linear toe, then a 1/2.4
    power); ``blur_sigma_px`` is the optics' blur."""

    light_power_mm2: float = 110.0
    vignetting: float = 3.0
    shot_noise: float = 4e-4
    read_noise: float = 1.5e-3
    blur_sigma_px: float = 0.6

    def __post_init__(self) -> None:
        if self.light_power_mm2 <= 0:
            raise ValueError(f"SensorModel.light_power_mm2 must be > 0, got {self.light_power_mm2}")
        for name in ("vignetting", "shot_noise", "read_noise", "blur_sigma_px"):
            if getattr(self, name) < 0:
                raise ValueError(f"SensorModel.{name} must be >= 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class RenderedView:
    """One eye's frame: ``bgr`` (H, W, 3) uint8, ``depth_mm`` (H, W) float32 z-depth (0 = no
    hit) and ``labels`` (H, W) uint8 classes; ``T_world_eye`` the eye's pose (4×4, mm)."""

    bgr: np.ndarray
    depth_mm: np.ndarray
    labels: np.ndarray
    T_world_eye: np.ndarray


@dataclass(frozen=True)
class RenderedStereo:
    """Both eyes at left-camera pose ``T_world_cam``."""

    left: RenderedView
    right: RenderedView
    T_world_cam: np.ndarray


class StereoRenderer:
    """Renders ``phantom`` through ``rig``; ``seed`` drives the sensor noise.

    Building the scene costs a fraction of a second; each `render` then costs tens of
    milliseconds. ``threads`` caps Open3D's ray-casting threads (None: all cores). Per-pixel
    work is done on the two eyes stacked into one (2H, W) image (left rows first) and on
    separate x, y, z component planes, which is what keeps numpy fast here.
    """

    def __init__(
        self,
        phantom: Phantom,
        rig: StereoRig,
        sensor: SensorModel | None = None,
        seed: int = 0,
        threads: int | None = None,
    ) -> None:
        if (rig.left.width, rig.left.height) != (rig.right.width, rig.right.height):
            raise ValueError("StereoRenderer needs two eyes of the same image size")
        self.phantom = phantom
        self.rig = rig
        self.sensor = sensor or SensorModel()
        self._threads = 0 if threads is None else int(threads)
        self._rng = np.random.default_rng(seed)
        h, w = rig.left.height, rig.left.width
        self._h, self._w = h, w
        self._rows = (slice(0, h), slice(h, 2 * h))

        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor(phantom.vertices.astype(np.float32)),
            o3d.core.Tensor(phantom.triangles.astype(np.uint32)),
        )
        # Per-triangle normal basis n(u, v) = n0 + u (n1 − n0) + v (n2 − n0) from the corners'
        # vertex normals, and labels; a last sentinel row (zeros, background) for missed rays.
        n0, n1, n2 = (phantom.vertex_normals[phantom.triangles[:, k]] for k in range(3))
        basis = np.concatenate([n0, n1 - n0, n2 - n0], axis=1)
        self._normal_basis = np.vstack([basis, np.zeros((1, 9))]).astype(np.float32)
        self._triangle_labels = np.append(phantom.triangle_labels, np.uint8(0))
        self._sentinel = len(phantom.triangles)

        # Camera-frame rays of both eyes as component planes (3, 2H, W).
        rays_cam = np.concatenate([rig.left.ray_directions(), rig.right.ray_directions()])
        self._rays_cam = np.ascontiguousarray(np.moveaxis(rays_cam, -1, 0), dtype=np.float32)
        self._z_of_ray = self._rays_cam[2]
        gain = self._z_of_ray ** np.float32(self.sensor.vignetting)
        self._gain = (gain * np.float32(self.sensor.light_power_mm2)).astype(np.float32)
        # The tip light sits midway between the eyes: its offset c from each eye (eye frame),
        # and per pixel c·d (d the unit ray), for the distance to the light.
        half = rig.T_left_right[:3, 3] / 2.0
        self._light_in_eye = (half, rig.T_right_left[:3, :3] @ half + rig.T_right_left[:3, 3])
        self._light_along_ray = np.empty_like(self._z_of_ray)
        for rows, c in zip(self._rows, self._light_in_eye, strict=True):
            self._light_along_ray[rows] = np.tensordot(c, self._rays_cam[:, rows], axes=1)
        self._light_offset2 = np.float32(half @ half)
        self._rays = np.empty((2 * h * w, 6), dtype=np.float32)
        self._noise_bank = self._rng.standard_normal(2 * 3 * 2 * h * w, dtype=np.float32)
        codes = np.arange(65536, dtype=np.float64) / 65535.0
        srgb = np.where(codes <= 0.0031308, 12.92 * codes, 1.055 * codes ** (1 / 2.4) - 0.055)
        self._tone = np.round(255.0 * srgb).astype(np.uint8)

    def render(self, T_world_cam: np.ndarray, exposure: float = 1.0) -> RenderedStereo:
        """Both eyes with the left camera at ``T_world_cam`` (4×4, mm); ``exposure`` scales the
        linear signal (1 = nominal, 2 = one stop over, 0.5 = one stop under)."""
        T_world_cam = np.asarray(T_world_cam, dtype=np.float64)
        if T_world_cam.shape != (4, 4):
            raise ValueError(f"T_world_cam must be 4×4, got shape {T_world_cam.shape}")
        if exposure <= 0:
            raise ValueError(f"exposure must be positive, got {exposure}")
        poses = (T_world_cam, T_world_cam @ self.rig.T_left_right)
        directions = np.empty_like(self._rays_cam)  # world frame, (3, 2H, W)
        origins = np.empty((3, 2 * self._h, 1), dtype=np.float32)
        for rows, T in zip(self._rows, poses, strict=True):
            directions[:, rows] = np.tensordot(
                T[:3, :3].astype(np.float32), self._rays_cam[:, rows], axes=1
            )
            origins[:, rows] = T[:3, 3, None, None]
        for k in range(3):
            self._rays[:, k] = np.broadcast_to(origins[k], directions[k].shape).reshape(-1)
            self._rays[:, 3 + k] = directions[k].reshape(-1)
        hits = self._scene.cast_rays(o3d.core.Tensor.from_numpy(self._rays), self._threads)

        shape = self._z_of_ray.shape
        t_hit = hits["t_hit"].numpy().reshape(shape)
        hit = np.isfinite(t_hit)
        triangle = np.minimum(hits["primitive_ids"].numpy(), self._sentinel).astype(np.intp)
        labels = np.take(self._triangle_labels, triangle).reshape(shape)
        depth = np.where(hit, t_hit * self._z_of_ray, np.float32(0.0))

        t = np.where(hit, t_hit, _MISS_T_MM)
        normals = self._normals(triangle, hits["primitive_uvs"].numpy(), shape)
        linear = self._shade(t, normals, directions, origins, labels, poses)
        bgr = self._expose(linear, exposure)
        views = [
            RenderedView(bgr[rows], depth[rows], labels[rows], T)
            for rows, T in zip(self._rows, poses, strict=True)
        ]
        return RenderedStereo(left=views[0], right=views[1], T_world_cam=T_world_cam)

    def _normals(self, triangle: np.ndarray, uv: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """Barycentric blend of the hit triangles' vertex normals, (3, 2H, W), not unit."""
        basis = np.take(self._normal_basis, triangle, axis=0)
        u, v = uv[:, 0], uv[:, 1]
        normals = np.empty((3, *shape), dtype=np.float32)
        for k in range(3):
            normals[k] = (basis[:, k] + u * basis[:, 3 + k] + v * basis[:, 6 + k]).reshape(shape)
        return normals

    def _shade(
        self,
        t: np.ndarray,
        normals: np.ndarray,
        directions: np.ndarray,
        origins: np.ndarray,
        labels: np.ndarray,
        poses: tuple[np.ndarray, np.ndarray],
    ) -> np.ndarray:
        """Linear BGR signal (2H, W, 3) at exposure 1 of hits ``t`` mm along unit world rays.

        With c the light's offset from the eye and d the ray, the light is at distance
        D = |c − t d|, D² = t² − 2 t (c·d) + c·c, and the light direction is l = (c − t d) / D;
        with v = −d every cosine below is then a per-pixel scalar expression.
        """
        one = np.float32(1.0)
        nx, ny, nz = normals
        n_dot_d = nx * directions[0] + ny * directions[1] + nz * directions[2]
        inv_length = one / (np.sqrt(nx * nx + ny * ny + nz * nz) + np.float32(1e-12))
        normals *= inv_length  # unit now; the sign does not matter below
        cos_view = np.abs(n_dot_d) * inv_length  # n·v with n turned to face the eye
        n_dot_c = np.empty_like(t)
        for rows, T, c in zip(self._rows, poses, self._light_in_eye, strict=True):
            cx, cy, cz = (T[:3, :3] @ c).astype(np.float32)
            n_dot_c[rows] = normals[0, rows] * cx + normals[1, rows] * cy + normals[2, rows] * cz
        n_dot_c *= -np.sign(n_dot_d)
        c_dot_d = self._light_along_ray
        inv_distance = one / np.sqrt(t * t - 2 * t * c_dot_d + self._light_offset2)
        cos_light = (n_dot_c + t * cos_view) * inv_distance  # n·l
        l_dot_v = (t - c_dot_d) * inv_distance
        cos_half = (cos_light + cos_view) / np.sqrt(2 * (one + l_dot_v) + np.float32(1e-12))
        np.clip(cos_half, 0.0, 1.0, out=cos_half)
        specular = np.exp(np.take(self.phantom.shininess, labels) * (cos_half - one))
        specular *= np.take(self.phantom.specular, labels)
        diffuse = np.maximum(cos_light, np.float32(0.0))
        specular *= diffuse > 0
        irradiance = self._gain * inv_distance * inv_distance
        points = origins + t * directions
        linear = self.phantom.albedo(points, normals, labels)
        linear *= (diffuse * irradiance)[..., None]
        linear += (specular * irradiance)[..., None]
        return linear

    def _expose(self, linear: np.ndarray, exposure: float) -> np.ndarray:
        """Exposure, sensor noise, sRGB curve, clipping and blur: linear signal → uint8 BGR."""
        linear *= np.float32(exposure)
        offset = int(self._rng.integers(0, self._noise_bank.size - linear.size))
        noise = self._noise_bank[offset : offset + linear.size].reshape(linear.shape)
        signal = np.maximum(linear[..., 1], np.float32(0.0))
        variance = np.float32(self.sensor.shot_noise) * signal
        variance += np.float32(self.sensor.read_noise**2)
        linear += noise * np.sqrt(variance)[..., None]
        np.clip(linear, 0.0, 1.0, out=linear)
        bgr = np.take(self._tone, (linear * np.float32(65535.0)).astype(np.uint16))
        if self.sensor.blur_sigma_px > 0:
            # blur each eye on its own so that the two images do not bleed into each other
            for rows in self._rows:
                bgr[rows] = cv2.GaussianBlur(bgr[rows], (0, 0), self.sensor.blur_sigma_px)
        return bgr
