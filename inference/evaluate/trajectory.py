"""Trajectory errors of estimated camera poses against ground truth (pure numpy + scipy).

Poses are (N, 4, 4) float64 ``T_world_cam`` (`docs/conventions.md`: maps points from the
camera into the world, translations in mm), one per frame, estimate and ground truth already
associated row by row (the same frames in the same order); times are int64 ns.

- `ate`: absolute trajectory error of the positions after a rigid (optionally similarity)
  alignment of the estimate onto the ground truth — the numbers `evo_ape tum gt.tum est.tum -a`
  prints for its default translation part (rmse, mean, median, std, min, max), plus the RMS
  rotation error after the same alignment (what evo reports with ``-r angle_deg``).
- `rpe`: relative pose error over frame pairs `delta` apart, as `evo_rpe ... --delta D
  --delta_unit f` (translation part, and rotation angle).
- `chunked_ate`: ATE and drift per consecutive chunk of frames.
- `chain_relative` / `relative_motions`: between absolute poses and the pose net's relative
  motions X_{t→t+1}; `chained_keys`: the key frames a chain at a stride scores.
- `write_tum` / `read_tum`: TUM files (t_s tx ty tz qx qy qz qw, mm) as arrays, through
  `capture.layout.tum_line` and `capture.layout.read_tum`, the format's owner.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from capture.layout import read_tum as read_tum_rows
from capture.layout import tum_line
from inference.errors import InferenceUsageError

__all__ = [
    "align_rigid",
    "align_trajectory",
    "ate",
    "chain_relative",
    "chunked_ate",
    "read_tum",
    "relative_motions",
    "rpe",
    "write_tum",
]


def _poses(name: str, T: np.ndarray) -> np.ndarray:
    """`T` as an (N, 4, 4) float64 array of finite rigid transforms, or InferenceUsageError."""
    a = np.asarray(T, dtype=np.float64)
    if a.ndim != 3 or a.shape[1:] != (4, 4):
        raise InferenceUsageError(f"{name}: (N, 4, 4) poses expected, got shape {np.shape(T)}")
    if not np.all(np.isfinite(a)):
        raise InferenceUsageError(f"{name}: poses contain NaN or infinity")
    bottom = np.abs(a[:, 3, :] - (0.0, 0.0, 0.0, 1.0)).max(axis=1)
    if np.any(bottom > 1e-9):
        i = int(np.argmax(bottom))
        raise InferenceUsageError(f"{name}[{i}]: last row {a[i, 3].tolist()} is not [0, 0, 0, 1]")
    return a


def _pair(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    est, gt = _poses("T_est", T_est), _poses("T_gt", T_gt)
    if len(est) != len(gt):
        raise InferenceUsageError(
            f"T_est has {len(est)} poses, T_gt {len(gt)}: associate them first"
        )
    return est, gt


def _inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4)."""
    R = T[..., :3, :3]
    out = np.zeros_like(T)
    out[..., :3, :3] = np.swapaxes(R, -1, -2)
    out[..., :3, 3] = -np.einsum("...ji,...j->...i", R, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def _angles_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angle (deg, 0..180) of each rotation matrix in (..., 3, 3)."""
    flat = R.reshape(-1, 3, 3)
    return np.degrees(Rotation.from_matrix(flat).magnitude()).reshape(R.shape[:-2])


def _stats(errors: np.ndarray, unit: str) -> dict[str, float]:
    return {
        f"rmse_{unit}": float(np.sqrt(np.mean(errors**2))),
        f"mean_{unit}": float(np.mean(errors)),
        f"median_{unit}": float(np.median(errors)),
        f"std_{unit}": float(np.std(errors)),
        f"min_{unit}": float(np.min(errors)),
        f"max_{unit}": float(np.max(errors)),
    }


# -- alignment ----------------------------------------------------------------------------------
def align_rigid(src_xyz: np.ndarray, dst_xyz: np.ndarray, with_scale: bool = False) -> np.ndarray:
    """The least-squares transform ``T_dst_src`` (4×4) with ``dst ≈ s·R·src + t``
    (Umeyama 1991; Horn's closed form).

    `src_xyz`, `dst_xyz`: (N, 3) corresponding points (mm), N >= 2. Without scale, s = 1 and
    the result is a rigid transform; with scale, the upper-left block is s·R. The rotation is
    a proper one (det +1) even when a reflection would fit better.
    """
    src = np.asarray(src_xyz, dtype=np.float64)
    dst = np.asarray(dst_xyz, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape:
        raise InferenceUsageError(
            f"align_rigid: two (N, 3) arrays of one shape expected, got {src.shape} and {dst.shape}"
        )
    if len(src) < 2:
        raise InferenceUsageError(f"align_rigid: at least 2 points needed, got {len(src)}")
    mu_src, mu_dst = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - mu_src, dst - mu_dst
    cov = b.T @ a / len(src)  # Σ_dst_src
    U, d, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    scale = 1.0
    if with_scale:
        var_src = float(np.mean(np.sum(a * a, axis=1)))
        if var_src <= 0.0:
            raise InferenceUsageError(
                "align_rigid: the source points coincide, the scale is undefined"
            )
        scale = float(np.sum(d * np.diag(S))) / var_src
    T = np.eye(4)
    T[:3, :3] = scale * R
    T[:3, 3] = mu_dst - scale * R @ mu_src
    return T


def align_trajectory(
    T_est: np.ndarray, T_gt: np.ndarray, with_scale: bool = False
) -> tuple[np.ndarray, float]:
    """The estimate aligned onto the ground truth, and the scale applied.

    The alignment (`align_rigid` of the estimated onto the true positions) maps each
    estimated pose to ``[R·R_est, s·R·t_est + t]``: positions move by the similarity,
    orientations by its rotation only. Returns ((N, 4, 4) aligned T_world_cam, s).
    """
    est, gt = _pair(T_est, T_gt)
    T_align = align_rigid(est[:, :3, 3], gt[:, :3, 3], with_scale=with_scale)
    sR = T_align[:3, :3]
    scale = float(np.cbrt(np.linalg.det(sR)))
    R = sR / scale
    out = est.copy()
    out[:, :3, :3] = R @ est[:, :3, :3]
    out[:, :3, 3] = est[:, :3, 3] @ sR.T + T_align[:3, 3]
    return out, scale


# -- errors ---------------------------------------------------------------------------------------
def ate(
    T_est: np.ndarray, T_gt: np.ndarray, align: bool = True, with_scale: bool = False
) -> dict[str, float | int]:
    """Absolute trajectory error of the camera positions (mm), after aligning the estimate onto
    the ground truth (rigid; similarity with `with_scale`, as evo's ``-as``) unless `align` is
    False.

    Returns ``rmse_mm, mean_mm, median_mm, std_mm, min_mm, max_mm`` of the per-frame distances
    ||t_gt − t_est|| (std: population, as evo), ``rot_rmse_deg, rot_mean_deg, rot_max_deg`` of
    the per-frame angle of R_gtᵀ·R_est after the same alignment, ``scale`` (1 without scale)
    and ``n`` (frames).
    """
    est, gt = _pair(T_est, T_gt)
    scale = 1.0
    if align:
        est, scale = align_trajectory(est, gt, with_scale=with_scale)
    errors = np.linalg.norm(gt[:, :3, 3] - est[:, :3, 3], axis=1)
    rot = _angles_deg(np.swapaxes(gt[:, :3, :3], 1, 2) @ est[:, :3, :3])
    return {
        **_stats(errors, "mm"),
        "rot_rmse_deg": float(np.sqrt(np.mean(rot**2))),
        "rot_mean_deg": float(np.mean(rot)),
        "rot_max_deg": float(np.max(rot)),
        "scale": scale,
        "n": len(est),
    }


def rpe(
    T_est: np.ndarray, T_gt: np.ndarray, delta: int = 1, all_pairs: bool = False
) -> dict[str, float | int]:
    """Relative pose error over frame pairs (i, i + delta).

    For each pair, E = (T_gt_i⁻¹·T_gt_j)⁻¹ · (T_est_i⁻¹·T_est_j); its translation norm (mm)
    and rotation angle (deg) are the errors. Pairs are (0, δ), (δ, 2δ), ... as evo takes them,
    or every (i, i + δ) with `all_pairs` (evo's ``--all_pairs``). No alignment is needed: a
    relative motion does not depend on the world frame.

    Returns ``rmse_mm, mean_mm, median_mm, std_mm, min_mm, max_mm`` (translation),
    ``rmse_deg, mean_deg, median_deg, std_deg, min_deg, max_deg`` (rotation), ``n`` (pairs)
    and ``delta``.
    """
    est, gt = _pair(T_est, T_gt)
    if int(delta) != delta or delta < 1:
        raise InferenceUsageError(f"rpe: delta must be a positive integer (frames), got {delta!r}")
    delta = int(delta)
    i = np.arange(len(est) - delta) if all_pairs else np.arange(0, len(est), delta)[:-1]
    i = i[i + delta < len(est)]
    if len(i) == 0:
        raise InferenceUsageError(f"rpe: {len(est)} poses hold no pair {delta} frames apart")
    j = i + delta
    rel_gt = _inverse(gt[i]) @ gt[j]
    rel_est = _inverse(est[i]) @ est[j]
    E = _inverse(rel_gt) @ rel_est
    trans = np.linalg.norm(E[:, :3, 3], axis=1)
    rot = _angles_deg(E[:, :3, :3])
    return {**_stats(trans, "mm"), **_stats(rot, "deg"), "n": len(i), "delta": delta}


def relative_motions(T_world_cam: np.ndarray) -> np.ndarray:
    """The motions X_{t→t+1} = T_world_t⁻¹ · T_world_t+1 (the pose of frame t+1 in frame t),
    (N − 1, 4, 4), as the pose net predicts them."""
    T = _poses("T_world_cam", T_world_cam)
    return _inverse(T[:-1]) @ T[1:]


def chain_relative(T_rel: np.ndarray, T_start: np.ndarray) -> np.ndarray:
    """Absolute poses (N, 4, 4) from N − 1 relative motions X_{t→t+1} (mm) and the first pose:
    T_world_0 = T_start, T_world_t+1 = T_world_t · X_{t→t+1}. The inverse of
    `relative_motions`."""
    rel = _poses("T_rel", T_rel) if np.size(T_rel) else np.zeros((0, 4, 4))
    start = _poses("T_start", np.asarray(T_start)[None])[0]
    out = np.empty((len(rel) + 1, 4, 4))
    out[0] = start
    for t, X in enumerate(rel):
        out[t + 1] = out[t] @ X
    return out


def chained_keys(has_pose: np.ndarray, stride: int) -> list[int]:
    """The rows 0, `stride`, 2·`stride`, ... of the first that has a pose (`has_pose`, (N,)
    bool), up to the first gap: the key frames a chain of relative motions at that stride is
    scored on (empty when no row has a pose)."""
    rows = [r for r in range(0, len(has_pose), stride) if has_pose[r]]
    keep = rows[:1]
    for r in rows[1:]:  # a chain stops at the first gap in the truth
        if r != keep[-1] + stride:
            break
        keep.append(r)
    return keep


def chunked_ate(
    T_est: np.ndarray, T_gt: np.ndarray, chunk: int = 100, min_chunk: int = 10
) -> dict[str, object]:
    """ATE and drift per consecutive chunk of `chunk` frames: [0, chunk), [chunk, 2·chunk), ...

    A last chunk shorter than `min_chunk` frames is skipped (its frames are counted in
    ``skipped_frames``); a shorter last chunk that is at least `min_chunk` long is scored.

    Per chunk:

    - ``rmse_mm``: the ATE RMSE after a rigid alignment of that chunk alone;
    - ``drift_mm`` / ``drift_deg``: the end-point error with only the chunk's first pose
      aligned — the estimate re-anchored as T_gt_0 · T_est_0⁻¹ · T_est_k, so that its first
      pose is the ground truth's — as the translation distance (mm) and the rotation angle
      (deg) of the chunk's last pose.

    Returns ``rmse_mm, drift_mm, drift_deg, start, length`` (lists, one entry per chunk),
    ``mean_rmse_mm, max_rmse_mm, mean_drift_mm, max_drift_mm, n_chunks, skipped_frames``.
    """
    est, gt = _pair(T_est, T_gt)
    if min_chunk < 2 or chunk < min_chunk:
        raise InferenceUsageError(
            f"chunked_ate: need 2 <= min_chunk <= chunk, got {min_chunk}, {chunk}"
        )
    starts = [s for s in range(0, len(est), chunk) if min(chunk, len(est) - s) >= min_chunk]
    if not starts:
        raise InferenceUsageError(
            f"chunked_ate: {len(est)} poses are fewer than min_chunk={min_chunk}"
        )
    rmse, drift_mm, drift_deg, lengths = [], [], [], []
    for s in starts:
        e, g = est[s : s + chunk], gt[s : s + chunk]
        rmse.append(ate(e, g, align=True)["rmse_mm"])
        anchored = g[0] @ _inverse(e[0]) @ e[-1]
        drift_mm.append(float(np.linalg.norm(anchored[:3, 3] - g[-1][:3, 3])))
        drift_deg.append(float(_angles_deg(g[-1][:3, :3].T @ anchored[:3, :3])))
        lengths.append(len(e))
    return {
        "rmse_mm": rmse,
        "drift_mm": drift_mm,
        "drift_deg": drift_deg,
        "start": starts,
        "length": lengths,
        "mean_rmse_mm": float(np.mean(rmse)),
        "max_rmse_mm": float(np.max(rmse)),
        "mean_drift_mm": float(np.mean(drift_mm)),
        "max_drift_mm": float(np.max(drift_mm)),
        "n_chunks": len(starts),
        "skipped_frames": len(est) - sum(lengths),
    }


# -- TUM files ------------------------------------------------------------------------------------
def write_tum(path: str | Path, t_ns: np.ndarray, T: np.ndarray) -> Path:
    """Write poses (N, 4, 4) T_world_cam (mm) at times `t_ns` (int ns) as a TUM file, one
    ``capture.layout.tum_line`` per pose; returns the path."""
    times = np.asarray(t_ns)
    poses = _poses("T", T)
    if times.shape != (len(poses),) or not np.issubdtype(times.dtype, np.integer):
        raise InferenceUsageError(
            f"write_tum: {len(poses)} integer times (ns) expected, got {times.dtype} {times.shape}"
        )
    if np.any(times < 0):
        raise InferenceUsageError(f"write_tum: negative time {int(times.min())} ns")
    path = Path(path)
    path.write_text("".join(tum_line(int(t), p) for t, p in zip(times, poses, strict=True)))
    return path


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM file (``t_s tx ty tz qx qy qz qw`` per line, mm, quaternion scalar-last) with
    the format owner's reader, `capture.layout.read_tum`: ``#`` lines are comments, a torn last
    line (no newline) is dropped, stamps are exact ns, and a bad row is a SessionFormatError
    naming the file and line. Returns (t_ns int64 (N,), T_world_cam float64 (N, 4, 4)) in file
    order."""
    rows = read_tum_rows(Path(path))
    t_ns = np.asarray([row.t_ns for row in rows], dtype=np.int64)
    return t_ns, np.asarray([row.T for row in rows], dtype=np.float64).reshape(-1, 4, 4)
