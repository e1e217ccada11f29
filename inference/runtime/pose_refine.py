"""Photometric refinement of a relative pose: direct image alignment of two frames through the
first frame's depth, started from the pose net's motion.

The arthroscope carries its own light, so a surface point does not keep its brightness as the
camera moves: its image is ``albedo · cos(n, l) · E / d² · V(p)`` (linear signal), with ``d`` the
distance from the tip light to the point, ``cos(n, l)`` the angle between the surface normal and
the direction to the light, and ``V(p) = cos(θ)^k`` the lens vignetting at pixel p (`hw.sim.render`
renders it so; real scopes have a tip light too). The residual compares what stays put, the log
albedo::

    r(p) = A_b(P_b, π(P_b)) − A_a(P_a, p) + β
    A(P, q) = log Y(q) − log V(q) + 2 log |P − L| − log cos(n, L − P)

``Y`` the linear luminance (the sRGB curve undone), ``P_a = D_a(p) K⁻¹ [u, v, 1]`` the point of
frame a's pixel p at its depth, ``P_b = T_a_b⁻¹ P_a`` the same point in frame b's camera, ``L``
the light between the eyes (``(B/2, 0, 0)`` in the left camera), ``n`` the normal of the depth
map smoothed over `RefinerConfig.normal_smoothing_px` (in frame b: turned by the motion), and
``β`` one log exposure gain between the frames. The shading term (the cosine) matters most on
the cadaver look, whose tissue has little texture, so that its image is mostly shading: on 37
pairs of the held-out knee hc2 it took the rotation error from 0.57× to 0.36× that of
assuming no motion.

Gauss-Newton with Huber weights (``huber`` in log units) on the 6 motion parameters and ``β``
minimises the sum of the weighted squared residuals plus a prior on the offset ξ from the pose
net's motion, ``Σ ξᵢ² / σᵢ²`` (σ: ``prior_rotation_rad`` per rotation axis,
``prior_translation_mm`` per translation axis), which holds the motion where the images say
little (a smooth, far surface). The prior's spread was chosen on knees that neither trained
the nets nor score them (cadaver k105, k117, k129; printed t169, t174, t178). Each step is
composed onto the motion on the right (``T_a_b ← T_a_b · exp(δ)``), coarse to fine over
`RefinerConfig.levels` (downsampling factors of the 256² frames); the Jacobian takes the image
gradient and the light's fall-off, and holds the cosine fixed within a step (it moves slowly
with the pose). Pixels take part where the depth is valid, both luminances lie inside
``(dark, bright)`` (no crushed shadows, no saturated highlights), the surface faces the light
(cosine above ``min_cos`` in both frames) and the point lands inside frame b in front of it.

The refined motion is kept only when it lowers the robust cost at the finest level and moves
the pose net's motion by less than ``max_rotation_rad`` / ``max_translation_mm``; otherwise the
net's motion comes back unchanged (`Refinement.accepted` false).

Units: mm, rad, pixels of the rectified 256² left camera; poses 4×4 float64 ``T_a_b`` (maps
points of b's camera into a's).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from inference.errors import InferenceUsageError

_SRGB_TO_LINEAR = np.array(
    [c / 12.92 if c <= 0.04045 else ((c + 0.055) / 1.055) ** 2.4 for c in np.arange(256) / 255],
    dtype=np.float32,
)
_LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)  # of R, G, B (linear)
_ROW = 1024  # points per row of the maps given to cv2.remap (it takes < 2¹⁵ columns)


@dataclass(frozen=True)
class RefinerConfig:
    """Settings of `PoseRefiner` (module docstring). `levels`: downsampling factors of the
    frames, coarse to fine; `iterations`: Gauss-Newton steps per level; `huber`: the Huber
    threshold of the log-radiance residual; `vignetting`: the exponent k of ``cos(θ)^k``;
    `dark`, `bright`: the linear luminance a pixel must lie between; `normal_smoothing_px`: the
    Gaussian σ (pixels of the level) the depth is smoothed by before its normals are taken;
    `min_cos`: the least cosine between a normal and the light; `prior_rotation_rad`,
    `prior_translation_mm`: the spread of the prior on the offset from the pose net's motion
    (per axis); `min_pixels`: the fewest pixels a level solves with; `max_rotation_rad`,
    `max_translation_mm`: the largest offset kept."""

    levels: tuple[int, ...] = (2,)
    iterations: int = 5
    huber: float = 0.05
    vignetting: float = 3.0
    dark: float = 0.004
    bright: float = 0.9
    normal_smoothing_px: float = 3.0
    min_cos: float = 0.2
    prior_rotation_rad: float = 0.0125
    prior_translation_mm: float = 0.36
    min_pixels: int = 200
    max_rotation_rad: float = 0.05
    max_translation_mm: float = 5.0

    def __post_init__(self) -> None:
        if not self.levels or any(int(s) != s or s < 1 or 256 % s for s in self.levels):
            raise InferenceUsageError(
                f"RefinerConfig.levels must be divisors of 256, got {self.levels!r}"
            )
        for name in ("iterations", "huber", "normal_smoothing_px", "min_cos",
                     "prior_rotation_rad", "prior_translation_mm", "min_pixels",
                     "max_rotation_rad", "max_translation_mm"):  # fmt: skip
            if getattr(self, name) <= 0:
                raise InferenceUsageError(
                    f"RefinerConfig.{name} must be > 0, got {getattr(self, name)!r}"
                )
        if not 0 <= self.dark < self.bright <= 1:
            raise InferenceUsageError(
                f"RefinerConfig needs 0 <= dark < bright <= 1, got {self.dark}, {self.bright}"
            )


@dataclass(frozen=True)
class Refinement:
    """What `PoseRefiner.refine` did: `T_a_b` the motion it returns (the refined one when
    `accepted`, else the one it was given); `cost_before` / `cost_after` the mean robust
    cost at the finest level (NaN where too few pixels took part); `pixels` how many did."""

    T_a_b: np.ndarray
    accepted: bool
    cost_before: float
    cost_after: float
    pixels: int


class PoseRefiner:
    """Refines ``T_a_b`` by direct alignment (module docstring) for one rectified camera: `K`
    (3×3, px, of the 256² frames) and the stereo `baseline_mm` (the light sits halfway between
    the eyes)."""

    def __init__(
        self, K: np.ndarray, baseline_mm: float, config: RefinerConfig | None = None
    ) -> None:
        self.K = np.asarray(K, dtype=np.float64)
        if self.K.shape != (3, 3):
            raise InferenceUsageError(f"PoseRefiner: K must be 3×3, got {self.K.shape}")
        self.config = config or RefinerConfig()
        self.light = np.array([baseline_mm / 2, 0.0, 0.0])

    def refine(
        self, left_a: np.ndarray, left_b: np.ndarray, depth_a_mm: np.ndarray, T_a_b: np.ndarray
    ) -> Refinement:
        """Refine the motion `T_a_b` (4×4) between the frames `left_a` and `left_b` (RGB uint8
        (256, 256, 3)) with `depth_a_mm` (256, 256) the z-depth of frame a (0: unknown)."""
        T0 = np.asarray(T_a_b, dtype=np.float64)
        lum_a, lum_b = _luminance(left_a), _luminance(left_b)
        depth = np.asarray(depth_a_mm, dtype=np.float32)
        T = T0.copy()
        costs: tuple[float, float, int] = (np.nan, np.nan, 0)
        for level in self.config.levels:
            frame = _Level(lum_a, lum_b, depth, self.K, level, self.light, self.config)
            T, costs = frame.solve(T, T0)
        cost_before, cost_after, pixels = costs
        delta = np.linalg.inv(T0) @ T
        rotation = float(np.linalg.norm(cv2.Rodrigues(delta[:3, :3])[0]))
        accepted = bool(
            pixels >= self.config.min_pixels
            and cost_after < cost_before
            and rotation < self.config.max_rotation_rad
            and np.linalg.norm(delta[:3, 3]) < self.config.max_translation_mm
        )
        return Refinement(T if accepted else T0, accepted, cost_before, cost_after, pixels)


def _luminance(rgb: np.ndarray) -> np.ndarray:
    """RGB uint8 (H, W, 3) → linear luminance float32 (H, W)."""
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise InferenceUsageError(
            f"PoseRefiner: frames must be RGB uint8 (H, W, 3), got {rgb.dtype} {rgb.shape}"
        )
    return _SRGB_TO_LINEAR[rgb] @ _LUMA


class _Level:
    """One level of the pyramid: frame a's points (3, N), normals and log albedo; frame b's log
    radiance, its gradients and where it is usable, as one 4-channel image; the solve."""

    def __init__(
        self,
        lum_a: np.ndarray,
        lum_b: np.ndarray,
        depth: np.ndarray,
        K: np.ndarray,
        factor: int,
        light: np.ndarray,
        config: RefinerConfig,
    ) -> None:
        self.config, self.light = config, light[:, None].astype(np.float32)
        self.prior = np.repeat([config.prior_rotation_rad**-2, config.prior_translation_mm**-2], 3)
        size = lum_a.shape[1] // factor, lum_a.shape[0] // factor
        lum_a, lum_b = (cv2.resize(x, size, interpolation=cv2.INTER_AREA) for x in (lum_a, lum_b))
        known = (depth > 0).astype(np.float32)
        weight = cv2.resize(known, size, interpolation=cv2.INTER_AREA)
        depth = cv2.resize(depth, size, interpolation=cv2.INTER_AREA) / np.maximum(weight, 1e-6)
        K = K.copy()
        K[:2] /= factor
        K[:2, 2] = (K[:2, 2] * factor + 0.5) / factor - 0.5  # pixel centres of the mean pooling
        self.K = K
        h, w = lum_a.shape
        v, u = np.mgrid[0:h, 0:w].astype(np.float32)
        x, y = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
        log_vignetting = -0.5 * config.vignetting * np.log1p(x * x + y * y)
        log_b = np.log(np.maximum(lum_b, 1e-4)) - log_vignetting
        usable_b = ((lum_b > config.dark) & (lum_b < config.bright)).astype(np.float32)
        grad_v, grad_u = np.gradient(log_b)
        self.image_b = cv2.merge([c.astype(np.float32) for c in (log_b, grad_u, grad_v, usable_b)])
        normals = _normals(depth, weight, x, y, config.normal_smoothing_px)
        use = (weight > 0.999) & (lum_a > config.dark) & (lum_a < config.bright)
        z = depth[use].astype(np.float32)
        P_a = np.stack([x[use] * z, y[use] * z, z]).astype(np.float32)  # (3, N) mm
        n_a = normals[use].T.astype(np.float32)
        cos_a = _cos_to_light(n_a, self.light - P_a)
        n_a *= np.sign(cos_a)  # the side that faces the camera's light
        faces = np.abs(cos_a) > config.min_cos
        self.P_a, self.n_a = P_a[:, faces], n_a[:, faces]
        self.target = (
            np.log(lum_a[use][faces]) - log_vignetting[use][faces]
            + np.log(_squared_norm(self.P_a - self.light)) - np.log(np.abs(cos_a[faces]))
        ).astype(np.float32)  # fmt: skip
        self.size = (w, h)

    def solve(
        self, T: np.ndarray, T_prior: np.ndarray
    ) -> tuple[np.ndarray, tuple[float, float, int]]:
        """Gauss-Newton from `T` (T_a_b) with the prior `T_prior` → (the refined T_a_b, (cost
        at the start, cost at the end, pixels at the end))."""
        gain, start = 0.0, np.nan
        for iteration in range(self.config.iterations + 1):
            r, J = self._linearise(T, gain, jacobian=iteration < self.config.iterations)
            cost = self._cost(r)
            if iteration == 0:
                start = cost
            if J is None or len(r) < self.config.min_pixels:
                break
            delta = self._step(r, J, T, T_prior)
            T = T @ _exp_se3(delta[:6])
            gain += delta[6]
        if len(r) < self.config.min_pixels:
            return T, (np.nan, np.nan, len(r))
        return T, (start, cost, len(r))

    def _linearise(
        self, T: np.ndarray, gain: float, *, jacobian: bool
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """The residuals (N,) of the pixels that take part at the motion `T` and, with
        `jacobian`, their Jacobian (N, 7) in (ω, t, β)."""
        R_b_a = T[:3, :3].T.astype(np.float32)
        P_b = R_b_a @ self.P_a - (R_b_a @ T[:3, 3].astype(np.float32))[:, None]
        x, y, z = P_b
        front = z > 1e-3
        z_safe = np.where(front, z, 1.0)
        fx, fy, cx, cy = (np.float32(k) for k in self.K[[0, 1, 0, 1], [0, 1, 2, 2]])
        u = fx * x / z_safe + cx
        v = fy * y / z_safe + cy
        to_light = P_b - self.light
        cos_b = _cos_to_light(R_b_a @ self.n_a, -to_light)
        w, h = self.size
        ok = (
            front
            & (u >= 0)
            & (u <= w - 1)
            & (v >= 0)
            & (v <= h - 1)
            & (cos_b > self.config.min_cos)
        )
        sampled = _sample(self.image_b, u[ok], v[ok])
        usable = sampled[:, 3] > 0.999
        keep = np.flatnonzero(ok)[usable]
        sampled, P_b, to_light = sampled[usable], P_b[:, keep], to_light[:, keep]
        distance2 = _squared_norm(to_light)
        r = (
            sampled[:, 0] + np.log(distance2) - np.log(cos_b[keep]) + np.float32(gain)
            - self.target[keep]
        )  # fmt: skip
        if not jacobian:
            return r, None
        x, y, z = P_b
        gu, gv = sampled[:, 1], sampled[:, 2]
        # d r / d P_b: through the projection, and through the light's fall-off
        dr = np.stack([gu * fx / z, gv * fy / z, -(gu * fx * x + gv * fy * y) / z**2])
        dr += 2 * to_light / distance2
        # P_b(δ) = exp(δ)⁻¹ P_b ≈ P_b + P_b × ω − t: dr/dω = dr × P_b, dr/dt = −dr
        J = np.empty((len(r), 7), np.float32)
        J[:, 0] = dr[1] * z - dr[2] * y
        J[:, 1] = dr[2] * x - dr[0] * z
        J[:, 2] = dr[0] * y - dr[1] * x
        J[:, 3:6] = -dr.T
        J[:, 6] = 1.0
        return r, J

    def _cost(self, r: np.ndarray) -> float:
        """The mean Huber cost of the residuals `r` (NaN for none)."""
        if len(r) == 0:
            return np.nan
        a, k = np.abs(r), self.config.huber
        return float(np.mean(np.where(a <= k, 0.5 * r * r, k * (a - 0.5 * k))))

    def _step(self, r: np.ndarray, J: np.ndarray, T: np.ndarray, T_prior: np.ndarray) -> np.ndarray:
        """The Gauss-Newton step (δω, δt, δβ) with the Huber weights and the prior."""
        a = np.abs(r)
        weight = np.where(a <= self.config.huber, 1.0, self.config.huber / np.maximum(a, 1e-12))
        Jw = J * weight[:, None]
        H = (Jw.T @ J).astype(np.float64) + 1e-6 * np.eye(7)
        g = (Jw.T @ r).astype(np.float64)
        # the prior: the motion's offset from the pose net's, in the same parameters
        offset = np.linalg.inv(T_prior) @ T
        xi = np.concatenate([cv2.Rodrigues(offset[:3, :3])[0][:, 0], offset[:3, 3]])
        H[:6, :6] += np.diag(self.prior)
        g[:6] += self.prior * xi
        return -np.linalg.solve(H, g)


def _sample(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The channels (N, C) of `image` (H, W, C) float32 bilinearly at the points (u, v) (pixels)."""
    n = len(u)
    if n == 0:
        return np.empty((0, image.shape[2]), np.float32)
    rows = -(-n // _ROW)
    maps = np.zeros((2, rows * _ROW), np.float32)
    maps[0, :n], maps[1, :n] = u, v
    shape = (rows, _ROW)
    out = cv2.remap(image, maps[0].reshape(shape), maps[1].reshape(shape), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)  # fmt: skip
    return out.reshape(-1, image.shape[2])[:n]


def _squared_norm(P: np.ndarray) -> np.ndarray:
    """(N,) squared lengths of the columns of `P` (3, N)."""
    return P[0] * P[0] + P[1] * P[1] + P[2] * P[2]


def _normals(
    depth: np.ndarray, known: np.ndarray, x: np.ndarray, y: np.ndarray, sigma_px: float
) -> np.ndarray:
    """(H, W, 3) unit normals of the depth map (mm, z-depth at the normalised image
    coordinates `x`, `y`; `known` the share of each pixel with a depth), smoothed first by a
    Gaussian of `sigma_px` over the known depth only; either sign."""

    def blur(image: np.ndarray) -> np.ndarray:
        return cv2.GaussianBlur(image, (0, 0), sigma_px)

    z = blur(depth * known) / np.maximum(blur(known), 1e-6)
    P = np.stack([x * z, y * z, z], axis=-1)
    n = np.cross(np.gradient(P, axis=1), np.gradient(P, axis=0))
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)


def _cos_to_light(normals: np.ndarray, to_light: np.ndarray) -> np.ndarray:
    """(N,) cosine between each normal (3, N) and its vector towards the light (3, N)."""
    dot = normals[0] * to_light[0] + normals[1] * to_light[1] + normals[2] * to_light[2]
    return dot / np.sqrt(_squared_norm(to_light))


def _exp_se3(delta: np.ndarray) -> np.ndarray:
    """(ω rad, t mm) → 4×4 ``[R(ω) | t]`` (rotation vector; the translation as given)."""
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(delta[:3], dtype=np.float64))[0]
    T[:3, 3] = delta[3:]
    return T
