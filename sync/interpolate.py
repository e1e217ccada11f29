"""The tracker pose at time t, interpolated between the two samples that bracket it.

Translation is interpolated linearly and rotation by SLERP (constant angular velocity about the
relative rotation's axis, scipy's `Rotation`)::

    α = (t − t₀) / (t₁ − t₀)
    p(t) = (1 − α)·p₀ + α·p₁
    R(t) = R₀ · exp(α · log(R₀⁻¹ R₁))

At a sample's own time the sample is returned unchanged (exactly, not through the formula).
Linear interpolation of a smooth path errs by at most ``|a|·Δt²/8`` (``a`` the acceleration,
``Δt`` the sample period): 0.02 mm for a 100 mm/s sweep of period 2 s at 40 Hz.

A pose is refused, with a `Refusal`, rather than guessed: when no sample precedes or follows
t, when a bracketing sample is not valid (MISSING, DISABLED) or is out of the field generator's
volume, or when the bracket is wider than `max_gap_ns` (default two Aurora periods and a
tenth, 52.5 ms — one lost sample is bridged, two are not).
"""

from __future__ import annotations

import enum

import numpy as np

from sync.errors import InterpolationError

TRACKER_PERIOD_NS = 25_000_000
# two periods — one lost sample is bridged, two are not — plus a tenth of a period so that
# drift and clock error (µs) do not refuse a bracket of exactly two periods
DEFAULT_MAX_GAP_NS = 2 * TRACKER_PERIOD_NS + TRACKER_PERIOD_NS // 10


class Refusal(enum.IntEnum):
    """Why there is no pose (OK: there is one). Stored as int8 in arrays."""

    OK = 0
    NO_SAMPLE_BEFORE = 1  # nothing at or before t (start of the stream, or evicted)
    NO_SAMPLE_AFTER = 2  # nothing at or after t (yet, or the tracker stalled past the wait)
    SAMPLE_INVALID = 3  # a bracketing sample is not VALID (missing, disabled)
    OUT_OF_VOLUME = 4  # a bracketing sample is flagged out of the measurement volume
    GAP_TOO_LONG = 5  # the bracketing samples are more than max_gap_ns apart


class SampleState(enum.IntEnum):
    """The usability of one tracker sample, as stored beside its pose."""

    VALID = 0
    INVALID = 1
    OUT_OF_VOLUME = 2


_REFUSAL_OF_STATE = np.array(
    [Refusal.OK, Refusal.SAMPLE_INVALID, Refusal.OUT_OF_VOLUME], dtype=np.int8
)


def interpolate_poses(
    t_query_ns: np.ndarray,
    t_ns: np.ndarray,
    T: np.ndarray,
    state: np.ndarray | None = None,
    *,
    max_gap_ns: int = DEFAULT_MAX_GAP_NS,
) -> tuple[np.ndarray, np.ndarray]:
    """Poses at `t_query_ns` (M,) from samples at `t_ns` (N,, strictly increasing) with poses
    `T` (N, 4, 4) and `state` (N,, `SampleState`; None: all valid).

    Returns ``(T_query, reasons)``: (M, 4, 4) float64 with NaN where refused, and (M,) int8
    `Refusal` codes.

    >>> T = np.stack([np.eye(4), np.eye(4)]); T[1, 0, 3] = 10.0
    >>> poses, why = interpolate_poses(np.array([5, 30]), np.array([0, 20]), T)
    >>> float(poses[0, 0, 3]), [Refusal(r).name for r in why]
    (2.5, ['OK', 'NO_SAMPLE_AFTER'])
    """
    t_query_ns = np.atleast_1d(np.asarray(t_query_ns, dtype=np.int64))
    t_ns = np.asarray(t_ns, dtype=np.int64)
    T = np.asarray(T, dtype=float)
    n = len(t_ns)
    if t_ns.ndim != 1 or T.shape != (n, 4, 4):
        raise InterpolationError(f"t_ns {t_ns.shape} and T {T.shape} must be (N,) and (N, 4, 4)")
    state = np.zeros(n, np.int8) if state is None else np.asarray(state, dtype=np.int8)
    if state.shape != (n,):
        raise InterpolationError(f"state {state.shape} must be ({n},)")
    if n > 1 and np.any(np.diff(t_ns) <= 0):
        raise InterpolationError("sample times t_ns must be strictly increasing")
    if max_gap_ns <= 0:
        raise InterpolationError(f"max_gap_ns must be > 0, got {max_gap_ns}")

    m = len(t_query_ns)
    out = np.full((m, 4, 4), np.nan)
    reasons = np.full(m, Refusal.NO_SAMPLE_BEFORE, dtype=np.int8)
    if n == 0 or m == 0:
        return out, reasons
    i0 = np.searchsorted(t_ns, t_query_ns, side="right") - 1  # last sample at or before t
    before = i0 >= 0
    exact = before & (t_ns[np.clip(i0, 0, n - 1)] == t_query_ns)
    i1 = i0 + 1
    after = i1 < n

    # exact hits: the sample itself
    idx = np.flatnonzero(exact)
    reasons[idx] = _REFUSAL_OF_STATE[state[i0[idx]]]
    ok = idx[reasons[idx] == Refusal.OK]
    out[ok] = T[i0[ok]]

    between = before & ~exact
    reasons[between & ~after] = Refusal.NO_SAMPLE_AFTER
    idx = np.flatnonzero(between & after)
    if len(idx):
        a, b = i0[idx], i1[idx]
        why = np.where(state[a] != 0, _REFUSAL_OF_STATE[state[a]], _REFUSAL_OF_STATE[state[b]])
        gap = t_ns[b] - t_ns[a]
        why = np.where((why == Refusal.OK) & (gap > max_gap_ns), Refusal.GAP_TOO_LONG, why)
        reasons[idx] = why
        good = why == Refusal.OK
        a, b, idx = a[good], b[good], idx[good]
        if len(idx):
            alpha = (t_query_ns[idx] - t_ns[a]) / (t_ns[b] - t_ns[a]).astype(float)
            out[idx] = _interpolate_pair(T[a], T[b], alpha)
    return out, reasons


def _interpolate_pair(T0: np.ndarray, T1: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    # SLERP on unit quaternions in plain numpy (scipy's Rotation costs ~0.5 ms per call, which
    # is most of a frame's synchronisation): q(α) = q₀ · (q₀⁻¹ q₁)^α along the shorter arc.
    q0 = _quat_from_matrix(T0[:, :3, :3])
    q1 = _quat_from_matrix(T1[:, :3, :3])
    rel = _quat_mul(q0 * np.array([-1.0, -1.0, -1.0, 1.0]), q1)
    rel *= np.where(rel[:, 3:] < 0, -1.0, 1.0)  # the shorter way round
    sin_half = np.linalg.norm(rel[:, :3], axis=1)
    half = np.arctan2(sin_half, rel[:, 3])  # half the relative angle
    small = sin_half < 1e-12
    ratio = np.where(small, alpha, np.sin(alpha * half) / np.where(small, 1.0, sin_half))
    step = np.concatenate([rel[:, :3] * ratio[:, None], np.cos(alpha * half)[:, None]], axis=1)
    pose = np.zeros((len(alpha), 4, 4))
    pose[:, :3, :3] = _matrix_from_quat(_quat_mul(q0, step))
    pose[:, :3, 3] = (1.0 - alpha)[:, None] * T0[:, :3, 3] + alpha[:, None] * T1[:, :3, 3]
    pose[:, 3, 3] = 1.0
    return pose


def _quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices → (N, 4) unit quaternions (x, y, z, w), Shepperd's method:
    the largest of the four candidates is computed from the diagonal, the others from it."""
    m = R
    trace = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    choice = np.argmax(np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2], trace], axis=1), axis=1)
    q = np.empty((len(R), 4))
    for k in range(4):
        rows = np.flatnonzero(choice == k)
        if not len(rows):
            continue
        a = m[rows]
        if k == 3:
            q[rows, 3] = 1.0 + trace[rows]
            q[rows, 0] = a[:, 2, 1] - a[:, 1, 2]
            q[rows, 1] = a[:, 0, 2] - a[:, 2, 0]
            q[rows, 2] = a[:, 1, 0] - a[:, 0, 1]
        else:
            i, j, k2 = k, (k + 1) % 3, (k + 2) % 3
            q[rows, i] = 1.0 - trace[rows] + 2.0 * a[:, i, i]
            q[rows, j] = a[:, j, i] + a[:, i, j]
            q[rows, k2] = a[:, k2, i] + a[:, i, k2]
            q[rows, 3] = a[:, k2, j] - a[:, j, k2]
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _quat_mul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    px, py, pz, pw = p.T
    qx, qy, qz, qw = q.T
    return np.stack([
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
        pw * qw - px * qx - py * qy - pz * qz,
    ], axis=1)  # fmt: skip


def _matrix_from_quat(q: np.ndarray) -> np.ndarray:
    x, y, z, w = (q / np.linalg.norm(q, axis=1, keepdims=True)).T
    return np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], axis=1).reshape(-1, 3, 3)  # fmt: skip


def pose_at(
    t_query_ns: int,
    t_ns: np.ndarray,
    T: np.ndarray,
    state: np.ndarray | None = None,
    *,
    max_gap_ns: int = DEFAULT_MAX_GAP_NS,
) -> tuple[np.ndarray | None, Refusal]:
    """One pose: ``(T_world_sensor, Refusal.OK)`` or ``(None, why)``."""
    poses, reasons = interpolate_poses(
        np.array([t_query_ns]), t_ns, T, state, max_gap_ns=max_gap_ns
    )
    reason = Refusal(int(reasons[0]))
    return (poses[0] if reason is Refusal.OK else None), reason


def pose_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation error (mm) and rotation error angle (rad) between pose arrays (..., 4, 4)."""
    T_est = np.asarray(T_est, dtype=float).reshape(-1, 4, 4)
    T_true = np.asarray(T_true, dtype=float).reshape(-1, 4, 4)
    trans = np.linalg.norm(T_est[:, :3, 3] - T_true[:, :3, 3], axis=1)
    from scipy.spatial.transform import Rotation  # scoring only: recording never loads scipy

    R_rel = np.einsum("nji,njk->nik", T_true[:, :3, :3], T_est[:, :3, :3])
    return trans, Rotation.from_matrix(R_rel).magnitude()


__all__ = [
    "DEFAULT_MAX_GAP_NS",
    "TRACKER_PERIOD_NS",
    "InterpolationError",
    "Refusal",
    "SampleState",
    "interpolate_poses",
    "pose_at",
    "pose_error",
]
