"""`arthromap train seg` and `arthromap evaluate` end to end on small recorded sessions: the
figures file, the TUM trajectories, the plots, and the refusals."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from arthromap.cli import main
from inference.evaluate.trajectory import ate, read_tum

TINY = ["--epochs", "1", "--batch-size", "2", "--max-steps", "2"]


@pytest.fixture(scope="module")
def checkpoints(trained_runs):
    return tuple(run / "checkpoint.pt" for run in trained_runs)


@pytest.mark.slow
def test_evaluate_writes_figures_trajectories_and_plots(checkpoints, cadaver_sessions, tmp_path):
    dp, seg = checkpoints
    out = tmp_path / "eval"
    session = cadaver_sessions[0]
    args = ["evaluate", "--data", str(session), "--depth-pose", str(dp), "--seg", str(seg),
            "--out", str(out), "--chunk", "6"]  # fmt: skip
    assert main(args) == 0
    figures = json.loads((out / "figures.json").read_text())
    (s,) = figures["sessions"]
    assert s["depth"]["pixels"] > 10_000 and 0 < s["depth"]["abs_rel"] < 10
    # the same pixels, refined by stereo around the net's depth
    assert s["depth_refined"]["pixels"] == s["depth"]["pixels"]
    assert 0 <= s["seg"]["miou"] <= 1 and len(s["seg"]["confusion"]) == 5
    pose = s["pose"]
    assert pose["stride"] == 3 and pose["poses"] >= 3
    # the figure is what the TUM files say (evo reads the same files)
    t_est, T_est = read_tum(out / session.name / "estimated.tum")
    t_gt, T_gt = read_tum(out / session.name / "truth.tum")
    np.testing.assert_array_equal(t_est, t_gt)
    assert ate(T_est, T_gt)["rmse_mm"] == pytest.approx(pose["ate"]["rmse_mm"], abs=1e-6)
    # assuming no motion errs by the true motion between the poses
    steps = np.linalg.norm((np.linalg.inv(T_gt[:-1]) @ T_gt[1:])[:, :3, 3], axis=1)
    still = np.sqrt(np.mean(steps**2))
    assert pose["rpe_no_motion"]["rmse_mm"] == pytest.approx(still, rel=1e-6)
    # the refined motions, chained and scored alike, are what refined.tum says
    refined = s["pose_refined"]
    assert refined["pairs"] == pose["poses"] - 1 and 0 <= refined["kept"] <= refined["pairs"]
    _, T_refined = read_tum(out / session.name / "refined.tum")
    assert ate(T_refined, T_gt)["rmse_mm"] == pytest.approx(refined["ate"]["rmse_mm"], abs=1e-6)
    # the tracker, scored the same way, is within its simulated noise of the truth
    assert pose["tracker_ate"]["rmse_mm"] < 1.0
    for png in ("depth.png", "confusion.png", "trajectory.png", "trajectory_refined.png"):
        assert (out / session.name / png).stat().st_size > 1000
    assert {"photometric", "trans_err_true_mm"} <= set(s["losses"])
    # the labels averaged over each image and its mirror image: the same pixels, other labels
    flipped = tmp_path / "eval_flip"
    args = ["evaluate", "--data", str(session), "--seg", str(seg), "--seg-flip-average",
            "--out", str(flipped)]  # fmt: skip
    assert main(args) == 0
    figures = json.loads((flipped / "figures.json").read_text())
    confusion, plain = (np.asarray(f["seg"]["confusion"]) for f in (figures["sessions"][0], s))
    assert figures["seg_flip_average"] and confusion.sum() == plain.sum()
    assert not np.array_equal(confusion, plain)


@pytest.mark.parametrize(
    "case",
    [
        "no-checkpoint",
        "flip-without-seg",
        "vertical-alone",
        "no-truth",
        "existing-out",
        "wrong-kind",
    ],
)
def test_evaluate_refuses_bad_input_with_one_line(case, checkpoints, cadaver_sessions, tmp_path,
                                                  capsys):  # fmt: skip
    dp, seg = checkpoints
    out, session = tmp_path / "eval", cadaver_sessions[0]
    args = ["--depth-pose", str(dp)]
    if case == "no-checkpoint":
        args, match = [], "give --depth-pose"
    elif case == "flip-without-seg":
        args, match = [*args, "--seg-flip-average"], "--seg-flip-average needs --seg"
    elif case == "vertical-alone":
        args = ["--seg", str(seg), "--seg-flip-vertical"]
        match = "--seg-flip-vertical needs --seg-flip-average"
    elif case == "no-truth":
        session = tmp_path / "c0"
        shutil.copytree(cadaver_sessions[0], session)
        (session / "gt" / "poses.tum").unlink()
        match = "no true camera poses"
    elif case == "existing-out":
        out.mkdir()
        (out / "mine.txt").write_text("keep")
        match = "not an empty folder"
    else:
        args, match = ["--depth-pose", str(seg)], "a seg checkpoint, not depth-pose"
    code = main(["evaluate", "--data", str(session), *args, "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and match in err, err
    assert len(err.strip().splitlines()) == 1
    if case == "existing-out":
        assert (out / "mine.txt").read_text() == "keep"


def test_seg_training_refuses_sessions_without_labels(cadaver_sessions, tmp_path, capsys):
    copy = tmp_path / "c0"
    shutil.copytree(cadaver_sessions[0], copy)
    shutil.rmtree(copy / "gt" / "left" / "labels")
    code = main(["train", "seg", "--data", str(copy), str(cadaver_sessions[1]), "--out",
                 str(tmp_path / "run"), "--val-sessions", "c1", *TINY])  # fmt: skip
    assert code == 2 and "no ground-truth labels" in capsys.readouterr().err
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


def test_an_explicit_pair_without_tracker_poses_still_reads(cadaver_sessions):
    """Evaluation chains the pose net over frames with true poses, posed by the tracker or not
    (a refused frame is no reason to stop the chain)."""
    from capture.dataset import Session, StereoPairDataset

    session = Session(cadaver_sessions[0])
    session.T_world_cam[2] = np.nan  # as a frame the synchroniser refused
    sample = StereoPairDataset([session], pairs=[(0, 2, 5)], with_gt=True)[0]
    assert np.isnan(sample.euler_xyz).all() and np.isnan(sample.T_t_t1).any()
    assert sample.T_t_t1_gt is not None and not np.isnan(sample.T_t_t1_gt).any()
