"""Trajectory errors: hand-made cases, TUM round trips, and cross-checks against evo."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from capture.session_errors import SessionFormatError
from inference.errors import InferenceUsageError
from inference.evaluate.plots import plot_trajectory_axes
from inference.evaluate.trajectory import (
    align_rigid,
    align_trajectory,
    ate,
    chain_relative,
    chunked_ate,
    read_tum,
    relative_motions,
    rpe,
    write_tum,
)

PERIOD_NS = 40_000_000  # 25 fps


def _pose(rotvec: np.ndarray, t_mm: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t_mm
    return T


def _trajectory(n: int = 120, seed: int = 0) -> np.ndarray:
    """A smooth camera path in a knee-sized volume (tens of mm, tens of degrees)."""
    s = np.arange(n) / 10.0
    xyz = np.c_[30 * np.sin(s), 20 * np.cos(0.7 * s), 2.0 * s + 5 * np.sin(1.3 * s)] + 100.0
    rotvec = np.c_[0.4 * np.sin(0.5 * s), 0.3 * np.cos(0.8 * s), 0.2 * s / s.max() + 0.1]
    rng = np.random.default_rng(seed)
    rotvec += rng.normal(0, 0.002, rotvec.shape)
    return np.stack([_pose(r, t) for r, t in zip(rotvec, xyz, strict=True)])


def _noisy(T: np.ndarray, seed: int = 1, mm: float = 0.8, rad: float = 0.01) -> np.ndarray:
    rng = np.random.default_rng(seed)
    noise = np.stack([_pose(rng.normal(0, rad, 3), rng.normal(0, mm, 3)) for _ in range(len(T))])
    return T @ noise


def _times(n: int) -> np.ndarray:
    return 1_700_000_000 * 10**9 + np.arange(n, dtype=np.int64) * PERIOD_NS


# -- alignment and ATE --------------------------------------------------------------------------
def test_align_rigid_recovers_a_known_similarity():
    rng = np.random.default_rng(3)
    src = rng.normal(0, 20, (40, 3))
    T_true = _pose(np.array([0.3, -0.5, 1.1]), np.array([10.0, -4.0, 7.0]))
    dst = src @ T_true[:3, :3].T + T_true[:3, 3]
    np.testing.assert_allclose(align_rigid(src, dst), T_true, atol=1e-10)
    scaled = 2.5 * dst
    T_scaled = align_rigid(src, scaled, with_scale=True)
    np.testing.assert_allclose(T_scaled[:3, :3], 2.5 * T_true[:3, :3], atol=1e-10)
    np.testing.assert_allclose(T_scaled[:3, 3], 2.5 * T_true[:3, 3], atol=1e-9)
    # a mirrored target: the rotation stays proper
    assert np.linalg.det(align_rigid(src, src * [1, 1, -1])[:3, :3]) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="at least 2"):
        align_rigid(src[:1], dst[:1])


def test_ate_is_zero_after_alignment_and_the_offset_without():
    gt = _trajectory()
    offset = _pose(np.zeros(3), np.array([3.0, 4.0, 0.0]))
    est = offset @ gt  # the whole trajectory shifted 5 mm in the world
    r = ate(est, gt, align=False)
    for key in ("rmse_mm", "mean_mm", "median_mm", "min_mm", "max_mm"):
        assert r[key] == pytest.approx(5.0, abs=1e-12), key
    assert r["std_mm"] == pytest.approx(0.0, abs=1e-12)
    assert r["rot_rmse_deg"] == pytest.approx(0.0, abs=1e-6)
    assert r["n"] == len(gt)
    moved = _pose(np.array([0.2, 0.1, -0.4]), np.array([-20.0, 5.0, 12.0])) @ gt
    assert ate(moved, gt)["rmse_mm"] == pytest.approx(0.0, abs=1e-9)
    assert ate(moved, gt)["rot_rmse_deg"] == pytest.approx(0.0, abs=1e-6)
    turned = _pose(np.array([0.0, 0.0, np.radians(10.0)]), np.zeros(3)) @ gt
    # a world rotation of 10° is 10° at every frame (conjugation keeps the angle)
    assert ate(turned, gt, align=False)["rot_rmse_deg"] == pytest.approx(10.0, abs=1e-9)


def test_ate_with_scale_removes_a_scale_error():
    gt = _trajectory()
    est = gt.copy()
    est[:, :3, 3] *= 0.4  # a mono net with the wrong scale
    assert ate(est, gt)["rmse_mm"] > 10.0
    r = ate(est, gt, with_scale=True)
    assert r["rmse_mm"] == pytest.approx(0.0, abs=1e-9)
    assert r["scale"] == pytest.approx(2.5)
    aligned, scale = align_trajectory(est, gt, with_scale=True)
    np.testing.assert_allclose(aligned, gt, atol=1e-9)
    assert scale == pytest.approx(2.5)


def test_inputs_are_checked():
    gt = _trajectory(10)
    with pytest.raises(InferenceUsageError, match="associate"):  # also a ValueError
        ate(gt[:9], gt)
    with pytest.raises(ValueError, match=r"\(N, 4, 4\)"):
        ate(gt[:, :3], gt)
    bad = gt.copy()
    bad[4, 3, 0] = 1.0
    with pytest.raises(ValueError, match=r"T_est\[4\]"):
        ate(bad, gt)
    with pytest.raises(ValueError, match="delta"):
        rpe(gt, gt, delta=0)


# -- RPE and relative motions -------------------------------------------------------------------
def test_rpe_of_a_known_speed_error():
    n = 10
    gt = np.stack([_pose(np.zeros(3), np.array([1.0 * i, 0, 0])) for i in range(n)])
    est = np.stack([_pose(np.zeros(3), np.array([1.1 * i, 0, 0])) for i in range(n)])
    r1 = rpe(est, gt)
    assert r1["rmse_mm"] == pytest.approx(0.1) and r1["n"] == n - 1
    assert r1["rmse_deg"] == pytest.approx(0.0, abs=1e-9)
    r2 = rpe(est, gt, delta=2)
    assert r2["rmse_mm"] == pytest.approx(0.2) and r2["n"] == 4  # (0,2) (2,4) (4,6) (6,8)
    assert rpe(est, gt, delta=2, all_pairs=True)["n"] == n - 2
    turn = np.stack([_pose(np.array([0, 0, np.radians(2.0 * i)]), np.zeros(3)) for i in range(n)])
    r = rpe(est @ turn, gt)
    assert r["rmse_deg"] == pytest.approx(2.0)


def test_rpe_does_not_depend_on_the_world_frame():
    gt = _trajectory()
    est = _noisy(gt)
    moved = _pose(np.array([1.0, -0.3, 0.5]), np.array([50.0, 0.0, -30.0])) @ est
    a, b = rpe(est, gt, delta=3), rpe(moved, gt, delta=3)
    for key in ("rmse_mm", "max_mm", "rmse_deg"):
        assert b[key] == pytest.approx(a[key], abs=1e-9)
    assert a["rmse_mm"] > 0.5


def test_chain_relative_round_trip():
    T = _trajectory(30)
    X = relative_motions(T)
    assert X.shape == (29, 4, 4)
    for t in range(29):
        np.testing.assert_allclose(X[t], np.linalg.inv(T[t]) @ T[t + 1], atol=1e-12)
    chained = chain_relative(X, T[0])
    np.testing.assert_allclose(chained, T, atol=1e-9)
    assert chain_relative(np.zeros((0, 4, 4)), T[0]).shape == (1, 4, 4)
    # a motion along the camera's own z moves the world position along its optical axis
    step = _pose(np.zeros(3), np.array([0.0, 0.0, 2.0]))
    path = chain_relative(np.stack([step] * 3), T[0])
    np.testing.assert_allclose(path[3, :3, 3], T[0, :3, 3] + 6.0 * T[0, :3, 2], atol=1e-12)


# -- chunks ---------------------------------------------------------------------------------------
def test_chunked_ate_of_a_constant_drift():
    gt = _trajectory(250)
    drift_per_frame = np.array([0.3, 0.0, -0.4])  # 0.5 mm a frame, in the world
    est = gt.copy()
    est[:, :3, 3] += np.arange(250)[:, None] * drift_per_frame
    r = chunked_ate(est, gt, chunk=100)
    assert r["start"] == [0, 100, 200] and r["length"] == [100, 100, 50]
    # drift measured from each chunk's own first pose: 0.5 mm × (length − 1)
    assert r["drift_mm"] == pytest.approx([0.5 * 99, 0.5 * 99, 0.5 * 49])
    assert r["drift_deg"] == pytest.approx([0.0] * 3, abs=1e-6)
    assert r["max_drift_mm"] == pytest.approx(49.5)
    assert r["mean_drift_mm"] == pytest.approx(0.5 * (99 + 99 + 49) / 3)
    assert r["n_chunks"] == 3 and r["skipped_frames"] == 0
    short = chunked_ate(est[:205], gt[:205], chunk=100)
    assert short["n_chunks"] == 2 and short["skipped_frames"] == 5


def test_chunked_ate_aligns_each_chunk_alone():
    gt = _trajectory(300)
    est = gt.copy()
    for k, s in enumerate(range(0, 300, 100)):  # each chunk moved rigidly by its own motion
        motion = _pose(np.array([0.1 * k, -0.2, 0.3]), np.array([10.0 * k, 5.0, -3.0]))
        est[s : s + 100] = motion @ gt[s : s + 100]
    r = chunked_ate(est, gt, chunk=100)
    assert r["rmse_mm"] == pytest.approx([0.0] * 3, abs=1e-9)
    assert r["drift_mm"] == pytest.approx([0.0] * 3, abs=1e-9)
    assert ate(est, gt)["rmse_mm"] > 5.0  # the whole, aligned once, is not
    with pytest.raises(ValueError, match="min_chunk"):
        chunked_ate(est[:5], gt[:5])


# -- TUM files ------------------------------------------------------------------------------------
def test_tum_round_trip(tmp_path):
    T = _trajectory(20)
    t_ns = _times(20) + 7  # nanoseconds survive exactly
    path = write_tum(tmp_path / "p.tum", t_ns, T)
    t_back, T_back = read_tum(path)
    assert t_back.dtype == np.int64
    np.testing.assert_array_equal(t_back, t_ns)
    np.testing.assert_allclose(T_back, T, atol=1e-6)
    with pytest.raises(ValueError, match="integer times"):
        write_tum(tmp_path / "q.tum", t_ns.astype(float), T)


def test_read_tum_skips_comments_ignores_a_torn_line_and_names_bad_lines(tmp_path):
    good = "# t_s tx ty tz qx qy qz qw\n1.5 1 2 3 0 0 0 1\n2.25 4 5 6 0 0 0.7071068 0.7071068\n"
    path = tmp_path / "a.tum"
    path.write_text(good + "3.0 7 8")  # torn: no newline
    t_ns, T = read_tum(path)
    np.testing.assert_array_equal(t_ns, [1_500_000_000, 2_250_000_000])
    np.testing.assert_allclose(T[0, :3, 3], [1, 2, 3])
    np.testing.assert_allclose(T[1, :3, 3], [4, 5, 6])
    np.testing.assert_allclose(T[1, :3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-6)
    for bad in ("3.0 7 8 9 0 0 0", "3.0 7 8 9 0 0 0 2", "3.0 7 x 9 0 0 0 1"):
        path.write_text(good + bad + "\n")
        with pytest.raises(SessionFormatError, match="line 4"):
            read_tum(path)
    path.write_text("# nothing yet\n")
    t_none, T_none = read_tum(path)
    assert t_none.shape == (0,) and T_none.shape == (0, 4, 4)


# -- evo ------------------------------------------------------------------------------------------
@pytest.fixture
def tum_pair(tmp_path) -> tuple[Path, Path]:
    gt = _trajectory(150)
    est = _pose(np.array([0.4, -0.2, 0.9]), np.array([15.0, -8.0, 4.0])) @ _noisy(gt)
    t_ns = _times(150)
    return write_tum(tmp_path / "gt.tum", t_ns, gt), write_tum(tmp_path / "est.tum", t_ns, est)


def _evo_pair(gt_path: Path, est_path: Path):
    from evo.core import sync
    from evo.tools import file_interface

    ref = file_interface.read_tum_trajectory_file(str(gt_path))
    est = file_interface.read_tum_trajectory_file(str(est_path))
    ref, est = sync.associate_trajectories(ref, est)
    assert ref.num_poses == est.num_poses == 150
    return ref, est


@pytest.mark.parametrize("align", [True, False])
def test_ate_agrees_with_evo_ape(tum_pair, align):
    from evo.core import metrics

    ref, est = _evo_pair(*tum_pair)
    if align:
        est.align(ref, correct_scale=False)
    evo = {}
    for relation in (
        metrics.PoseRelation.translation_part,
        metrics.PoseRelation.rotation_angle_deg,
    ):
        ape = metrics.APE(relation)
        ape.process_data((ref, est))
        evo[relation] = ape.get_all_statistics()
    ours = ate(read_tum(tum_pair[1])[1], read_tum(tum_pair[0])[1], align=align)
    trans = evo[metrics.PoseRelation.translation_part]
    for key in ("rmse", "mean", "median", "std", "min", "max"):
        assert ours[f"{key}_mm"] == pytest.approx(trans[key], abs=1e-6), key
    rot = evo[metrics.PoseRelation.rotation_angle_deg]
    assert ours["rot_rmse_deg"] == pytest.approx(rot["rmse"], abs=1e-6)
    assert ours["rot_max_deg"] == pytest.approx(rot["max"], abs=1e-6)
    assert ours["rmse_mm"] > 0.5  # the noise is there: a real comparison


@pytest.mark.parametrize("delta", [1, 3])
def test_rpe_agrees_with_evo_rpe(tum_pair, delta):
    from evo.core import metrics

    ref, est = _evo_pair(*tum_pair)
    ours = rpe(read_tum(tum_pair[1])[1], read_tum(tum_pair[0])[1], delta=delta)
    for relation, unit in (
        (metrics.PoseRelation.translation_part, "mm"),
        (metrics.PoseRelation.rotation_angle_deg, "deg"),
    ):
        metric = metrics.RPE(relation, delta=delta, delta_unit=metrics.Unit.frames)
        metric.process_data((ref, est))
        stats = metric.get_all_statistics()
        for key in ("rmse", "mean", "median", "std", "min", "max"):
            assert ours[f"{key}_{unit}"] == pytest.approx(stats[key], abs=1e-6), (unit, key)
        assert ours["n"] == len(metric.error)


def _evo_cli(tmp_path: Path, tool: str, *args: str) -> dict[str, float]:
    exe = shutil.which(tool, path=str(Path(sys.executable).parent)) or shutil.which(tool)
    assert exe is not None, f"{tool} not found (evo is a dev dependency)"
    env = {**os.environ, "HOME": str(tmp_path)}  # evo writes its settings under ~/.evo
    out = subprocess.run(
        [exe, "tum", *args, "--no_warnings"], capture_output=True, text=True, env=env, timeout=120
    )
    assert out.returncode == 0, out.stderr
    return {k: float(v) for k, v in re.findall(r"^\s*(\w+)\s+([-\d.e+]+)\s*$", out.stdout, re.M)}


def test_ate_and_rpe_agree_with_the_evo_command_line(tum_pair, tmp_path):
    gt_path, est_path = tum_pair
    _, gt = read_tum(gt_path)
    _, est = read_tum(est_path)
    printed = _evo_cli(tmp_path, "evo_ape", str(gt_path), str(est_path), "-a")
    ours = ate(est, gt)
    for key in ("rmse", "mean", "median", "std", "min", "max"):
        assert ours[f"{key}_mm"] == pytest.approx(printed[key], abs=1e-6), key  # printed %.6f
    printed = _evo_cli(
        tmp_path, "evo_rpe", str(gt_path), str(est_path), "--delta", "1", "--delta_unit", "f"
    )
    ours = rpe(est, gt, delta=1)
    for key in ("rmse", "mean", "max"):
        assert ours[f"{key}_mm"] == pytest.approx(printed[key], abs=1e-6), key


# -- figure ---------------------------------------------------------------------------------------
def test_plot_trajectory_axes_writes_a_png(tmp_path):
    import matplotlib.image

    gt = _trajectory(80)
    est = _noisy(gt)
    t_s = np.arange(80) * PERIOD_NS / 1e9
    out = plot_trajectory_axes(t_s, est, gt, tmp_path / "traj.png", align=True, dpi=50)
    assert out == tmp_path / "traj.png" and out.stat().st_size > 0
    image = matplotlib.image.imread(out)
    assert image.shape[:2] == (10 * 50, 12 * 50)
    assert image[..., :3].std() > 0.01
    with pytest.raises(ValueError, match="t_s"):
        plot_trajectory_axes(t_s[:-1], est, gt, tmp_path / "bad.png")
