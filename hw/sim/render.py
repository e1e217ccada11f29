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
_RAYS_PER_CAST = 4_096  # ~1 ms of Embree per call, GIL held: see StereoRenderer.__init__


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

    Building the scene costs a fraction of a second; each `render` then costs a few tens of
    milliseconds, most of it the ray cast. ``threads`` caps Open3D's ray-casting threads (None:
    all cores). Everything that does not depend on the pose (camera-frame rays, vignetting, the
    light's offset along each ray, the ray buffer handed to Embree) is computed once here.
    Per-pixel work is done on the two eyes stacked into one (2H, W) image (left rows first),
    flattened to N = 2·H·W pixels, and on separate x, y, z component planes (3, N), which is
    what keeps numpy fast here.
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
        self._rows = (slice(0, h), slice(h, 2 * h))  # of the stacked (2H, W) image
        self._eyes = (slice(0, h * w), slice(h * w, 2 * h * w))  # of the flat N pixels

        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor(phantom.vertices.astype(np.float32)),
            o3d.core.Tensor(phantom.triangles.astype(np.uint32)),
        )
        # Per-triangle normal basis n(u, v) = n0 + u (n1 − n0) + v (n2 − n0) from the corners'
        # vertex normals, (T + 1, 9), and labels; a last sentinel row (zeros, background) for
        # missed rays.
        n0, n1, n2 = (phantom.vertex_normals[phantom.triangles[:, k]] for k in range(3))
        basis = np.concatenate([n0, n1 - n0, n2 - n0], axis=1)
        self._normal_basis = np.vstack([basis, np.zeros((1, 9))]).astype(np.float32)
        self._triangle_labels = np.append(phantom.triangle_labels, np.uint8(0))
        self._sentinel = np.uint32(len(phantom.triangles))

        # Camera-frame rays of both eyes, as rows (N, 3) and as component planes (3, N).
        rays_cam = np.concatenate([rig.left.ray_directions(), rig.right.ray_directions()])
        self._rays_cam = rays_cam.reshape(-1, 3).astype(np.float32)
        self._rays_cam_planes = np.ascontiguousarray(self._rays_cam.T)
        self._z_of_ray = self._rays_cam_planes[2].copy()
        gain = self._z_of_ray ** np.float32(self.sensor.vignetting)
        self._gain = (gain * np.float32(self.sensor.light_power_mm2)).astype(np.float32)
        # The tip light sits midway between the eyes: its offset c from each eye (eye frame),
        # and per pixel c·d (d the unit ray), for the distance to the light.
        half = rig.T_left_right[:3, 3] / 2.0
        self._light_in_eye = (half, rig.T_right_left[:3, :3] @ half + rig.T_right_left[:3, 3])
        self._light_along_ray = np.empty_like(self._z_of_ray)
        for eye, c in zip(self._eyes, self._light_in_eye, strict=True):
            self._light_along_ray[eye] = c.astype(np.float32) @ self._rays_cam_planes[:, eye]
        self._light_offset2 = np.float32(half @ half)
        # Embree reads its rays from this buffer (shared, not copied, with the tensor).
        self._rays = np.empty((len(self._rays_cam), 6), dtype=np.float32)
        # Cast in chunks: `cast_rays` holds the interpreter lock for the whole call, and a
        # whole stereo pair (~60 ms of CPU) would starve the process's other threads (the
        # tracker driver polls every 12.5 ms). A chunk costs about a millisecond (a thread
        # preempted by a busy machine while holding the lock holds it longer: keep it short).
        bounds = range(0, len(self._rays), _RAYS_PER_CAST)
        self._ray_chunks = [
            (start, o3d.core.Tensor.from_numpy(self._rays[start : start + _RAYS_PER_CAST]))
            for start in bounds
        ]
        self._t_hit = np.empty(len(self._rays), dtype=np.float32)
        self._primitive = np.empty(len(self._rays), dtype=np.uint32)
        self._uvs = np.empty((len(self._rays), 2), dtype=np.float32)
        self._noise_bank = self._rng.standard_normal(2 * 3 * len(self._rays), dtype=np.float32)
        codes = np.arange(65536, dtype=np.float64) / 65535.0
        srgb = np.where(codes <= 0.0031308, 12.92 * codes, 1.055 * codes ** (1 / 2.4) - 0.055)
        self._tone = np.round(255.0 * srgb).astype(np.uint8)

    def prepare(self) -> None:
        """Build the ray-casting acceleration structure now: the first cast does it (a few
        hundred ms holding the interpreter lock), which would otherwise stall the process's
        other threads at the first frame. Idempotent and cheap afterwards."""
        self._scene.cast_rays(self._ray_chunks[0][1][:1], self._threads)

    def render(self, T_world_cam: np.ndarray, exposure: float = 1.0) -> RenderedStereo:
        """Both eyes with the left camera at ``T_world_cam`` (4×4, mm); ``exposure`` scales the
        linear signal (1 = nominal, 2 = one stop over, 0.5 = one stop under)."""
        T_world_cam = np.asarray(T_world_cam, dtype=np.float64)
        if T_world_cam.shape != (4, 4):
            raise ValueError(f"T_world_cam must be 4×4, got shape {T_world_cam.shape}")
        if exposure <= 0:
            raise ValueError(f"exposure must be positive, got {exposure}")
        poses = (T_world_cam, T_world_cam @ self.rig.T_left_right)
        directions = np.empty_like(self._rays_cam_planes)  # world frame, (3, N)
        for eye, T in zip(self._eyes, poses, strict=True):
            R = T[:3, :3].astype(np.float32)
            np.matmul(R, self._rays_cam_planes[:, eye], out=directions[:, eye])
            np.matmul(self._rays_cam[eye], R.T, out=self._rays[eye, 3:])
            self._rays[eye, :3] = T[:3, 3]
        for start, chunk in self._ray_chunks:
            hits = self._scene.cast_rays(chunk, self._threads)
            end = start + len(chunk)
            self._t_hit[start:end] = hits["t_hit"].numpy()
            self._primitive[start:end] = hits["primitive_ids"].numpy()
            self._uvs[start:end] = hits["primitive_uvs"].numpy()

        t = self._t_hit.copy()
        hit = np.isfinite(t)
        triangle = np.minimum(self._primitive, self._sentinel).astype(np.intp)
        labels = np.take(self._triangle_labels, triangle)
        depth = t * self._z_of_ray
        depth[~hit] = 0.0
        t[~hit] = _MISS_T_MM

        normals = self._normals(triangle, self._uvs)
        linear = self._shade(t, normals, directions, labels, poses, np.float32(exposure))
        bgr = self._expose(linear)
        image = (2 * self._h, self._w)
        depth, labels = depth.reshape(image), labels.reshape(image)
        views = [
            RenderedView(bgr[rows], depth[rows], labels[rows], T)
            for rows, T in zip(self._rows, poses, strict=True)
        ]
        return RenderedStereo(left=views[0], right=views[1], T_world_cam=T_world_cam)

    def _normals(self, triangle: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """Barycentric blend of the hit triangles' vertex normals, (3, N), not unit."""
        # gather whole rows (fast), then one transpose to planes (cv2's is ~5× numpy's copy)
        basis = cv2.transpose(np.take(self._normal_basis, triangle, axis=0))
        u, v = cv2.transpose(uv)
        normals = basis[3:6] * u
        normals += basis[0:3]
        basis[6:9] *= v
        normals += basis[6:9]
        return normals

    def _shade(
        self,
        t: np.ndarray,
        normals: np.ndarray,
        directions: np.ndarray,
        labels: np.ndarray,
        poses: tuple[np.ndarray, np.ndarray],
        exposure: np.float32,
    ) -> np.ndarray:
        """Linear B, G, R signal planes (3, N) at ``exposure`` of hits ``t`` mm along unit world
        rays.

        With c the light's offset from the eye and d the ray, the light is at distance
        D = |c − t d|, D² = t² − 2 t (c·d) + c·c, and the light direction is l = (c − t d) / D;
        with v = −d every cosine below is then a per-pixel scalar expression.
        """
        one = np.float32(1.0)
        nx, ny, nz = normals
        n_dot_d = nx * directions[0]
        n_dot_d += ny * directions[1]
        n_dot_d += nz * directions[2]
        length2 = nx * nx
        length2 += ny * ny
        length2 += nz * nz
        inv_length = np.sqrt(length2, out=length2)
        inv_length += np.float32(1e-12)
        np.divide(one, inv_length, out=inv_length)
        normals *= inv_length  # unit now; the sign does not matter below
        n_dot_d *= inv_length
        cos_view = np.abs(n_dot_d)  # n·v with n turned to face the eye
        n_dot_c = np.empty_like(t)
        for eye, T, c in zip(self._eyes, poses, self._light_in_eye, strict=True):
            np.matmul((T[:3, :3] @ c).astype(np.float32), normals[:, eye], out=n_dot_c[eye])
        n_dot_c *= -np.sign(n_dot_d)
        c_dot_d = self._light_along_ray
        inv_distance = t - c_dot_d
        inv_distance -= c_dot_d
        inv_distance *= t
        inv_distance += self._light_offset2
        np.sqrt(inv_distance, out=inv_distance)
        np.divide(one, inv_distance, out=inv_distance)
        cos_light = t * cos_view
        cos_light += n_dot_c
        cos_light *= inv_distance  # n·l
        l_dot_v = t - c_dot_d
        l_dot_v *= inv_distance
        l_dot_v += one
        l_dot_v *= np.float32(2.0)
        l_dot_v += np.float32(1e-12)
        cos_half = cos_light + cos_view
        cos_half /= np.sqrt(l_dot_v, out=l_dot_v)
        np.clip(cos_half, 0.0, 1.0, out=cos_half)
        cos_half -= one
        cos_half *= np.take(self.phantom.shininess, labels)
        specular = np.exp(cos_half, out=cos_half)
        specular *= np.take(self.phantom.specular, labels)
        diffuse = np.maximum(cos_light, np.float32(0.0), out=cos_light)
        specular *= diffuse > 0
        irradiance = inv_distance * inv_distance
        irradiance *= self._gain
        irradiance *= exposure
        diffuse *= irradiance
        specular *= irradiance
        points = directions
        points *= t
        for eye, T in zip(self._eyes, poses, strict=True):
            points[:, eye] += T[:3, 3, None].astype(np.float32)
        planes = (3, 2 * self._h, self._w)
        origin = poses[0][:3, 3]
        albedo = self.phantom.albedo_planes(
            points.reshape(planes), normals.reshape(planes), labels.reshape(planes[1:]), origin
        )
        linear = albedo.reshape(3, -1)
        linear *= diffuse
        linear += specular
        return linear

    def _expose(self, linear: np.ndarray) -> np.ndarray:
        """Sensor noise, sRGB curve, clipping and blur: linear signal as planes (3, N) → uint8
        BGR (2H, W, 3)."""
        offset = int(self._rng.integers(0, self._noise_bank.size - linear.size))
        noise = self._noise_bank[offset : offset + linear.size].reshape(linear.shape)
        variance = np.maximum(linear[1], np.float32(0.0))
        variance *= np.float32(self.sensor.shot_noise)
        variance += np.float32(self.sensor.read_noise**2)
        linear += noise * np.sqrt(variance, out=variance)  # (never in place: the bank stays)
        np.clip(linear, 0.0, 1.0, out=linear)
        linear *= np.float32(65535.0)
        planes = np.take(self._tone, linear.astype(np.uint16)).reshape(3, 2 * self._h, self._w)
        bgr = cv2.merge(list(planes))
        if self.sensor.blur_sigma_px > 0:
            # blur each eye on its own so that the two images do not bleed into each other
            for rows in self._rows:
                bgr[rows] = cv2.GaussianBlur(bgr[rows], (0, 0), self.sensor.blur_sigma_px)
        return bgr
