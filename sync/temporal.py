"""Camera↔tracker time offset from a recording where the camera moves.

The EM sensor is rigidly fixed to the camera, so both see the same motion; a latency difference
shows as a time shift between a camera-side motion signal and the tracker's. The magnitude of
the angular velocity is the natural common signal: it does not depend on the (unknown, or not
yet calibrated) rotation between the sensor and the camera. Camera side: angular speed from
target poses (`solvePnP` on a calibration board in view), or the image-motion speed of
`image_motion_speed` (phase correlation between consecutive frames), which follows angular
speed (and, at close range, linear speed) — the tracker's `linear_speed` is the other choice.

`estimate_offset` finds the offset τ maximising the normalised cross-correlation ::

    NCC(τ) = corr( s_cam(t_i),  s_trk(t_i + τ) )       over the camera samples t_i

with `s_trk` interpolated linearly at the shifted times (so τ is continuous, not tied to either
stream's sample grid). It searches coarsely over ±`max_offset_ns`, refines on a fine grid
around the best coarse lag and fits a parabola through the three best fine points (sub-0.1 ms).
The uncertainty is a delete-one-chunk jackknife: the recording is cut into `chunks` pieces, the
refinement is redone without each, and the spread of those estimates is scaled to the standard
error of the full estimate. The sign is that of `Synchronizer.offset_ns`: the pose of a frame
stamped t is the tracker's pose at ``t + offset``.

Vector signals. A speed's magnitude throws away direction and sign, and image motion is not a
function of one speed. When the signals are vectors — the camera side's image-flow features
(`image_flow_features`: mean flow and its affine part) and the tracker's body-frame linear and
angular velocity (`body_velocity`) — the score is the *multiple correlation* ::

    R(τ) = sqrt(1 − |Y − [X(τ) 1]·B̂|² / |Y − Ȳ|²),   B̂ = least squares

of the camera features Y (N × k) regressed on the tracker's X(t_i + τ) (N × p) with an
intercept. Near a fixed scene depth the image motion field is linear in the camera's velocity
(Longuet-Higgins & Prazdny, 1980), and the camera's body-frame velocity is a fixed linear map of
the sensor's (rigid mount), so a lag that aligns the streams makes Y linear in X: neither the
hand-eye rotation nor the intrinsics need be known. For 1-D signals the score is the NCC.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation

from sync.errors import TemporalError


@dataclass(frozen=True)
class OffsetEstimate:
    """`offset_ns` (see the module docstring) ± `uncertainty_ns` (one standard error);
    `correlation`: NCC at the optimum; `lags_ns`, `scores`: the coarse search curve;
    `chunk_offsets_ns`: the jackknife's leave-one-out estimates; `fine_lags_ns`,
    `fine_scores`: the refinement's curve around the coarse optimum."""

    offset_ns: float
    uncertainty_ns: float
    correlation: float
    lags_ns: np.ndarray
    scores: np.ndarray
    chunk_offsets_ns: np.ndarray
    fine_lags_ns: np.ndarray = field(default_factory=lambda: np.zeros(0))
    fine_scores: np.ndarray = field(default_factory=lambda: np.zeros(0))


def angular_speed(
    t_ns: np.ndarray, T: np.ndarray, *, smooth_ns: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Angular speed (rad/s) between consecutive poses (N, 4, 4), at the midpoints' times.

    The body-frame angular velocity *vectors* ``log(R_i⁻¹ R_{i+1}) / Δt`` are smoothed by a
    Gaussian of σ = `smooth_ns` before their norm is taken: a linear filter on the vectors
    averages a noisy tracker's jitter away (consecutive differences of noise cancel), where
    smoothing the norms would only average a biased, rectified noise. Body-frame vectors of
    two rigidly joined frames differ by a constant rotation, so their norms agree."""
    t_ns, T = _check_poses(t_ns, T)
    R = Rotation.from_matrix(T[:, :3, :3])
    dt = np.diff(t_ns).astype(float) / 1e9
    omega = (R[:-1].inv() * R[1:]).as_rotvec() / dt[:, None]
    return (t_ns[:-1] + np.diff(t_ns) // 2), _smoothed_norm(omega, t_ns, smooth_ns)


def linear_speed(
    t_ns: np.ndarray, T: np.ndarray, *, smooth_ns: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Linear speed (mm/s) between consecutive poses, at the midpoints' times; velocity vectors
    smoothed by a Gaussian of σ = `smooth_ns` first (see `angular_speed`)."""
    t_ns, T = _check_poses(t_ns, T)
    dt = np.diff(t_ns).astype(float) / 1e9
    velocity = np.diff(T[:, :3, 3], axis=0) / dt[:, None]
    return (t_ns[:-1] + np.diff(t_ns) // 2), _smoothed_norm(velocity, t_ns, smooth_ns)


def _smoothed_norm(vectors: np.ndarray, t_ns: np.ndarray, smooth_ns: float) -> np.ndarray:
    if smooth_ns > 0:
        from scipy.ndimage import gaussian_filter1d

        sigma = smooth_ns / float(np.median(np.diff(t_ns)))
        vectors = gaussian_filter1d(vectors, sigma, axis=0, mode="nearest")
    return np.linalg.norm(vectors, axis=1)


def image_motion_speed(
    t_ns: np.ndarray, grey: list[np.ndarray] | np.ndarray, *, downsample: int = 2
) -> tuple[np.ndarray, np.ndarray]:
    """Image-motion speed (px/s) between consecutive grey frames by phase correlation, at the
    midpoints' times. A camera-side motion signal when no target is in view."""
    import cv2

    t_ns = np.asarray(t_ns, dtype=np.int64)
    if len(t_ns) != len(grey) or len(t_ns) < 2:
        raise TemporalError(f"need ≥ 2 frames with one time each, got {len(grey)} / {len(t_ns)}")
    window = None
    previous = None
    speeds = []
    for image in grey:
        img = np.asarray(image, dtype=np.float32)
        if img.ndim == 3:
            img = img.mean(axis=2)
        if downsample > 1:
            img = img[::downsample, ::downsample].copy()
        if window is None:
            window = cv2.createHanningWindow(img.shape[::-1], cv2.CV_32F)
        if previous is not None:
            (dx, dy), _ = cv2.phaseCorrelate(previous, img, window)
            speeds.append(np.hypot(dx, dy) * downsample)
        previous = img
    dt = np.diff(t_ns).astype(float) / 1e9
    return t_ns[:-1] + np.diff(t_ns) // 2, np.asarray(speeds) / dt


def image_flow_features(
    t_ns: np.ndarray, grey: list[np.ndarray] | np.ndarray, *, size: int = 192
) -> tuple[np.ndarray, np.ndarray]:
    """Dense optical flow (Farnebäck, OpenCV) between consecutive grey frames resized to
    `size`², summarised as 6 features per frame pair, in px/s of the original image, at the
    midpoints' times: the mean flow (u, v) and its first moments about the image centre
    (x·u, y·u, x·v, y·v with x, y in [−½, ½]: the affine part — divergence, curl, shear).
    Returns ``(t_mid_ns (N−1,), features (N−1, 6))``.

    The flow is linear in the camera's velocity only while the motion between frames is small
    (a few px) and the depth does not change much; beyond that the vector score of
    `estimate_offset` drops and the offset loses precision."""
    import cv2

    t_ns = np.asarray(t_ns, dtype=np.int64)
    if len(t_ns) != len(grey) or len(t_ns) < 2:
        raise TemporalError(f"need ≥ 2 frames with one time each, got {len(grey)} / {len(t_ns)}")
    if np.any(np.diff(t_ns) <= 0):
        raise TemporalError("frame times must be strictly increasing")
    ys, xs = (np.mgrid[0:size, 0:size] + 0.5) / size - 0.5
    previous = None
    features = []
    scale = 1.0
    for image in grey:
        img = np.asarray(image)
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        scale = img.shape[1] / size
        img = cv2.resize(img.astype(np.uint8), (size, size), interpolation=cv2.INTER_AREA)
        if previous is not None:
            flow = cv2.calcOpticalFlowFarneback(previous, img, None, 0.5, 3, 15, 3, 5, 1.2, 0)
            u, v = flow[..., 0], flow[..., 1]
            features.append([u.mean(), v.mean(), (xs * u).mean(), (ys * u).mean(),
                             (xs * v).mean(), (ys * v).mean()])  # fmt: skip
        previous = img
    dt = np.diff(t_ns).astype(float) / 1e9
    return t_ns[:-1] + np.diff(t_ns) // 2, np.asarray(features) * scale / dt[:, None]


def body_velocity(
    t_ns: np.ndarray, T: np.ndarray, *, smooth_ns: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Body-frame linear (mm/s) and angular (rad/s) velocity between consecutive poses (N, 4, 4),
    at the midpoints' times, smoothed by a Gaussian of σ = `smooth_ns`: ``(t_mid (N−1,),
    (N−1, 6))``. Rigidly joined frames have body velocities related by a fixed linear map (up
    to the small ω × r lever-arm term), which is what the vector score of `estimate_offset`
    relies on."""
    t_ns, T = _check_poses(t_ns, T)
    R = Rotation.from_matrix(T[:, :3, :3])
    dt = np.diff(t_ns).astype(float) / 1e9
    omega = (R[:-1].inv() * R[1:]).as_rotvec() / dt[:, None]
    half = Rotation.from_rotvec(omega * dt[:, None] / 2)  # the mid-interval orientation
    velocity = (R[:-1] * half).inv().apply(np.diff(T[:, :3, 3], axis=0) / dt[:, None])
    out = np.concatenate([velocity, omega], axis=1)
    if smooth_ns > 0:
        from scipy.ndimage import gaussian_filter1d

        out = gaussian_filter1d(out, smooth_ns / float(np.median(np.diff(t_ns))), axis=0,
                                mode="nearest")  # fmt: skip
    return t_ns[:-1] + np.diff(t_ns) // 2, out


def estimate_offset(
    t_cam_ns: np.ndarray,
    s_cam: np.ndarray,
    t_trk_ns: np.ndarray,
    s_trk: np.ndarray,
    *,
    max_offset_ns: float = 200e6,
    coarse_step_ns: float = 5e6,
    fine_step_ns: float = 0.1e6,
    chunks: int = 8,
) -> OffsetEstimate:
    """The offset τ maximising NCC(s_cam(t), s_trk(t + τ)) (see the module docstring); `s_cam`
    (N,) or (N, k), `s_trk` (M,) or (M, p): with vectors, the multiple correlation.

    Noisy signals: smooth the velocity vectors first (`linear_speed(..., smooth_ns=80e6)`):
    a symmetric kernel moves no peak, and an Aurora's 0.5 mm / 0.3° per sample is ~28 mm/s /
    17°/s of finite-difference noise at 40 Hz."""
    t_cam = np.asarray(t_cam_ns, dtype=np.int64)
    t_trk = np.asarray(t_trk_ns, dtype=np.int64)
    s_cam = np.asarray(s_cam, dtype=float)
    s_trk = np.asarray(s_trk, dtype=float)
    if (t_cam.ndim != 1 or t_trk.ndim != 1 or s_cam.shape[:1] != t_cam.shape
            or s_trk.shape[:1] != t_trk.shape or s_cam.ndim > 2 or s_trk.ndim > 2):  # fmt: skip
        raise TemporalError(
            f"signals must be (N,) or (N, k) with one time each: camera {s_cam.shape} at "
            f"{t_cam.shape}, tracker {s_trk.shape} at {t_trk.shape}"
        )
    if len(t_cam) < 4 * chunks or len(t_trk) < 4:
        raise TemporalError(f"too few samples: {len(t_cam)} camera, {len(t_trk)} tracker")
    if np.any(np.diff(t_trk) <= 0):
        raise TemporalError("tracker times must be strictly increasing")
    if np.all(np.std(s_cam, axis=0) == 0) or np.all(np.std(s_trk, axis=0) == 0):
        raise TemporalError("a motion signal is constant: the camera did not move")
    origin = t_cam[0]
    tc = (t_cam - origin).astype(float)
    tt = (t_trk - origin).astype(float)
    s_trk = CubicSpline(tt, s_trk)  # smooth between samples: no bias from where a lag falls

    lags = np.arange(-max_offset_ns, max_offset_ns + coarse_step_ns / 2, coarse_step_ns)
    everything = np.ones(len(tc), bool)
    scores = _ncc(tc, s_cam, tt, s_trk, lags, everything)
    if not np.any(np.isfinite(scores)):
        raise TemporalError("the streams do not overlap within the search range")
    best = float(lags[np.nanargmax(scores)])
    offset, peak, fine_lags, fine_scores = _refine(
        tc, s_cam, tt, s_trk, best, coarse_step_ns, fine_step_ns, everything
    )

    # jackknife over contiguous chunks of the camera samples
    edges = np.linspace(0, len(tc), chunks + 1).astype(int)
    loo = []
    for k in range(chunks):
        keep = np.ones(len(tc), bool)
        keep[edges[k] : edges[k + 1]] = False
        loo.append(_refine(tc, s_cam, tt, s_trk, offset, coarse_step_ns, fine_step_ns, keep)[0])
    loo_arr = np.asarray(loo)
    uncertainty = float(np.sqrt((chunks - 1) / chunks * np.sum((loo_arr - loo_arr.mean()) ** 2)))
    return OffsetEstimate(
        offset, uncertainty, peak, lags, scores, loo_arr, fine_lags + 0.0, fine_scores
    )


def _ncc(
    tc: np.ndarray, sc: np.ndarray, tt: np.ndarray, st: np.ndarray, lags: np.ndarray,
    mask: np.ndarray,
) -> np.ndarray:  # fmt: skip
    out = np.full(len(lags), np.nan)
    for i, lag in enumerate(lags):
        tq = tc + lag
        m = mask & (tq >= tt[0]) & (tq <= tt[-1])
        if m.sum() < 8:
            continue
        b = st(tq[m]) if callable(st) else np.interp(tq[m], tt, st)
        if sc.ndim == 1 and b.ndim == 1:
            a = sc[m] - sc[m].mean()
            b -= b.mean()
            denom = np.sqrt(np.dot(a, a) * np.dot(b, b))
            if denom > 0:
                out[i] = np.dot(a, b) / denom
        else:
            out[i] = _multiple_correlation(sc[m], b)
    return out


def _multiple_correlation(y: np.ndarray, x: np.ndarray) -> float:
    y = y.reshape(len(y), -1)
    x = x.reshape(len(x), -1)
    y = y - y.mean(axis=0)
    x = x - x.mean(axis=0)  # centred: the intercept is implicit
    total = float(np.sum(y**2))
    if total == 0:
        return float("nan")
    coef, *_ = np.linalg.lstsq(x, y, rcond=None)
    explained = 1.0 - float(np.sum((y - x @ coef) ** 2)) / total
    return float(np.sqrt(max(explained, 0.0)))


def _refine(
    tc: np.ndarray, sc: np.ndarray, tt: np.ndarray, st: np.ndarray, centre: float,
    half_width: float, step: float, mask: np.ndarray,
) -> tuple[float, float, np.ndarray, np.ndarray]:  # fmt: skip
    """(offset, peak NCC, the fine lags, their scores)."""
    lags = centre + np.arange(-half_width, half_width + step / 2, step)
    scores = _ncc(tc, sc, tt, st, lags, mask)
    if not np.any(np.isfinite(scores)):
        return centre, float("nan"), lags, scores
    i = int(np.nanargmax(scores))
    if 0 < i < len(lags) - 1 and np.all(np.isfinite(scores[i - 1 : i + 2])):
        y0, y1, y2 = scores[i - 1 : i + 2]
        curvature = y0 - 2 * y1 + y2
        if curvature < 0:
            shift = 0.5 * (y0 - y2) / curvature
            peak = float(y1 - 0.25 * (y0 - y2) * shift)
            return float(lags[i] + shift * step), peak, lags, scores
    return float(lags[i]), float(scores[i]), lags, scores


def _check_poses(t_ns: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    t_ns = np.asarray(t_ns, dtype=np.int64)
    T = np.asarray(T, dtype=float)
    if t_ns.ndim != 1 or T.shape != (len(t_ns), 4, 4) or len(t_ns) < 2:
        raise TemporalError(f"need (N,) times and (N, 4, 4) poses, N ≥ 2; got {T.shape}")
    if np.any(np.diff(t_ns) <= 0):
        raise TemporalError("pose times must be strictly increasing")
    return t_ns, T


__all__ = [
    "OffsetEstimate",
    "TemporalError",
    "angular_speed",
    "body_velocity",
    "estimate_offset",
    "image_flow_features",
    "image_motion_speed",
    "linear_speed",
]
