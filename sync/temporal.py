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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation


class TemporalError(ValueError):
    """The signals cannot give an offset (too short, flat, mismatched)."""


@dataclass(frozen=True)
class OffsetEstimate:
    """`offset_ns` (see the module docstring) ± `uncertainty_ns` (one standard error);
    `correlation`: NCC at the optimum; `lags_ns`, `scores`: the coarse search curve;
    `chunk_offsets_ns`: the jackknife's leave-one-out estimates."""

    offset_ns: float
    uncertainty_ns: float
    correlation: float
    lags_ns: np.ndarray
    scores: np.ndarray
    chunk_offsets_ns: np.ndarray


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
    """The offset τ maximising NCC(s_cam(t), s_trk(t + τ)) (see the module docstring).

    Noisy signals: smooth the velocity vectors first (`linear_speed(..., smooth_ns=80e6)`):
    a symmetric kernel moves no peak, and an Aurora's 0.5 mm / 0.3° per sample is ~28 mm/s /
    17°/s of finite-difference noise at 40 Hz."""
    t_cam = np.asarray(t_cam_ns, dtype=np.int64)
    t_trk = np.asarray(t_trk_ns, dtype=np.int64)
    s_cam = np.asarray(s_cam, dtype=float)
    s_trk = np.asarray(s_trk, dtype=float)
    if t_cam.shape != s_cam.shape or t_trk.shape != s_trk.shape or t_cam.ndim != 1:
        raise TemporalError("times and signals must be equal 1-D arrays per stream")
    if len(t_cam) < 4 * chunks or len(t_trk) < 4:
        raise TemporalError(f"too few samples: {len(t_cam)} camera, {len(t_trk)} tracker")
    if np.any(np.diff(t_trk) <= 0):
        raise TemporalError("tracker times must be strictly increasing")
    if np.std(s_cam) == 0 or np.std(s_trk) == 0:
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
    offset, peak = _refine(tc, s_cam, tt, s_trk, best, coarse_step_ns, fine_step_ns, everything)

    # jackknife over contiguous chunks of the camera samples
    edges = np.linspace(0, len(tc), chunks + 1).astype(int)
    loo = []
    for k in range(chunks):
        keep = np.ones(len(tc), bool)
        keep[edges[k] : edges[k + 1]] = False
        loo.append(_refine(tc, s_cam, tt, s_trk, offset, coarse_step_ns, fine_step_ns, keep)[0])
    loo_arr = np.asarray(loo)
    uncertainty = float(np.sqrt((chunks - 1) / chunks * np.sum((loo_arr - loo_arr.mean()) ** 2)))
    return OffsetEstimate(offset, uncertainty, peak, lags, scores, loo_arr)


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
        a = sc[m] - sc[m].mean()
        b = st(tq[m]) if callable(st) else np.interp(tq[m], tt, st)
        b -= b.mean()
        denom = np.sqrt(np.dot(a, a) * np.dot(b, b))
        if denom > 0:
            out[i] = np.dot(a, b) / denom
    return out


def _refine(
    tc: np.ndarray, sc: np.ndarray, tt: np.ndarray, st: np.ndarray, centre: float,
    half_width: float, step: float, mask: np.ndarray,
) -> tuple[float, float]:  # fmt: skip
    lags = centre + np.arange(-half_width, half_width + step / 2, step)
    scores = _ncc(tc, sc, tt, st, lags, mask)
    if not np.any(np.isfinite(scores)):
        return centre, float("nan")
    i = int(np.nanargmax(scores))
    if 0 < i < len(lags) - 1 and np.all(np.isfinite(scores[i - 1 : i + 2])):
        y0, y1, y2 = scores[i - 1 : i + 2]
        curvature = y0 - 2 * y1 + y2
        if curvature < 0:
            shift = 0.5 * (y0 - y2) / curvature
            return float(lags[i] + shift * step), float(y1 - 0.25 * (y0 - y2) * shift)
    return float(lags[i]), float(scores[i])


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
    "estimate_offset",
    "image_motion_speed",
    "linear_speed",
]
