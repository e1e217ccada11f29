"""`arthromap train` on small recorded sessions: losses fall, checkpoints resume bit-exactly,
the DDP path runs on two CPU processes, and bad input is refused before any training."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from arthromap.cli import main
from inference.errors import InferenceUsageError
from inference.train.checkpoint import load_checkpoint
from inference.train.data import DepthPoseData, smooth_trajectory
from inference.train.depth_pose import DepthPoseConfig, DepthPoseObjective, build_nets

TINY = ["--epochs", "1", "--batch-size", "2", "--max-steps", "2", "--val-sessions", "p1"]


def train(sessions, out, *extra: str) -> int:
    return main(
        ["train", "depth-pose", "--data", *map(str, sessions), "--out", str(out), *TINY, *extra]
    )


def test_smoothing_reduces_tracker_noise_and_keeps_a_straight_line():
    rng = np.random.default_rng(0)
    t_ns = np.arange(200) * 40_000_000
    T = np.tile(np.eye(4), (200, 1, 1))
    T[:, 0, 3] = np.arange(200) * 0.2  # 5 mm/s along x
    smooth = smooth_trajectory(t_ns, T, 0.2)
    np.testing.assert_allclose(smooth[20:-20, :3, 3], T[20:-20, :3, 3], atol=1e-9)
    noisy = T.copy()
    noisy[:, :3, 3] += rng.normal(0, 0.3, (200, 3))
    filtered = smooth_trajectory(t_ns, noisy, 0.2)
    step_error = lambda P: np.diff(P[20:-20, :3, 3] - T[20:-20, :3, 3], axis=0).std()  # noqa: E731
    assert step_error(filtered) < 0.1 * step_error(noisy)


def fit(data: DepthPoseData, config: DepthPoseConfig, steps: int) -> list[dict[str, float]]:
    """`steps` Adam steps on the first two pairs; the losses of each step."""
    torch.manual_seed(0)
    depth, pose = build_nets(config, focal_px=float(data.K[0, 0]), baseline_mm=data.baseline_mm)
    objective = DepthPoseObjective(depth, pose, config)
    batch = torch.utils.data.default_collate([data[i] for i in range(2)])
    optimizer = torch.optim.Adam(objective.parameters(), lr=1e-3)
    history = []
    for _ in range(steps):
        losses = objective(batch, 0)
        optimizer.zero_grad()
        losses["total"].backward()
        optimizer.step()
        history.append({k: float(v.detach()) for k, v in losses.items()})
    return history


@pytest.mark.parametrize("supervised", [True, False])
def test_losses_fall_when_fitting_a_few_pairs(printed_sessions, supervised):
    from capture.dataset import StereoPairDataset

    data = DepthPoseData(
        StereoPairDataset(printed_sessions[:1], stride=3), pose_filter_s=0.2, stereo=True
    )
    steps = 10 if supervised else 20
    history = fit(data, DepthPoseConfig(jitter_p=0.0, supervised=supervised), steps)
    if supervised:  # the pose terms dominate the total
        assert history[-1]["total"] < 0.7 * history[0]["total"]
        assert history[-1]["translation"] < history[0]["translation"]
    else:  # the total is the photometric + smoothness term alone. Step to step it swings
        # by up to 40 % at this learning rate, and its fall varies with the recorded pairs
        # (2-25 % in 10 steps; after 20, the best of the last 10 steps fell 20-35 % over 18
        # sessions, strides and offsets), so the test bounds the best of the last 10 steps
        photometric = [h["photometric"] for h in history]
        assert min(photometric[-10:]) < 0.9 * photometric[0]
        assert min(h["total"] for h in history[-10:]) < history[0]["total"]


def test_the_depth_truth_term_learns_only_from_the_posed_sessions_truth(printed_sessions):
    """`--depth-truth`: a training set holds no true depth of a self-supervised session (its
    video is unlabelled), a validation set keeps it to score it; the term pulls the depth
    towards the truth of the other sessions."""
    from capture.dataset import StereoPairDataset

    pairs = StereoPairDataset(printed_sessions, stride=3)
    unposed = [printed_sessions[1].name]
    train = DepthPoseData(pairs, pose_filter_s=0.2, stereo=True, truth=True, unposed=unposed)
    val = DepthPoseData(pairs, pose_filter_s=0.2, stereo=True, truth=True, unposed=unposed,
                        validation=True)  # fmt: skip
    held = [i for i, (k, _, _) in enumerate(pairs.pairs) if k == 1]
    posed = [i for i, (k, _, _) in enumerate(pairs.pairs) if k == 0]
    assert held and posed
    assert all(float(train[i]["depth_true"].max()) == 0 for i in held)
    assert all(float(train[i]["truth_supervises"]) == 0 for i in held)
    assert float(val[held[0]]["depth_true"].max()) > 0  # scored, not learnt from
    assert float(val[held[0]]["truth_supervises"]) == 0
    assert float(train[posed[0]]["depth_true"].max()) > 0
    assert float(train[posed[0]]["truth_supervises"]) == 1
    with_truth = fit(train, DepthPoseConfig(jitter_p=0.0, depth_truth=1.0), 10)
    assert with_truth[-1]["depth_truth"] < 0.8 * with_truth[0]["depth_truth"]
    assert with_truth[-1]["depth_abs_rel"] < with_truth[0]["depth_abs_rel"]
    without = fit(train, DepthPoseConfig(jitter_p=0.0), 1)
    assert "depth_truth" not in without[0]


@pytest.mark.slow
def test_a_run_writes_its_folder_and_resumes_bit_exactly(printed_sessions, tmp_path):
    straight, split = tmp_path / "straight", tmp_path / "split"
    assert train(printed_sessions, straight, "--epochs", "2", "--seed", "3") == 0
    assert train(printed_sessions, split, "--epochs", "1", "--seed", "3") == 0
    assert main(["train", "depth-pose", "--resume", str(split), "--epochs", "2"]) == 0
    a = load_checkpoint(straight / "checkpoint.pt", kind="depth-pose")
    b = load_checkpoint(split / "checkpoint.pt", kind="depth-pose")
    assert a["epoch"] == b["epoch"] == 2 and a["step"] == b["step"] == 4
    for name in ("depth", "pose"):
        for key, value in a["models"][name].items():
            assert torch.equal(value, b["models"][name][key]), (name, key)
    assert [h["train"]["total"] for h in a["history"]] == [
        h["train"]["total"] for h in b["history"]
    ]
    best = load_checkpoint(straight / "best.pt", kind="depth-pose")
    totals = [h["val"]["total"] for h in a["history"]]
    assert best["epoch"] == 1 + totals.index(min(totals))
    for name in (
        "command.txt",
        "config.json",
        "data.json",
        "versions.json",
        "history.json",
        "loss_curves.png",
    ):
        assert (straight / name).stat().st_size > 0, name
    data = json.loads((straight / "data.json").read_text())
    assert [d["name"] for d in data] == ["p0", "p1"] and all(len(d["sha256"]) == 64 for d in data)
    assert json.loads((straight / "config.json").read_text())["seed"] == 3
    assert "val" in a["history"][-1] and "trans_err_true_mm" in a["history"][-1]["val"]
    # the run's config is kept on resume
    assert main(["train", "depth-pose", "--resume", str(split), "--epochs", "3", "--lr", "1"]) == 2


@pytest.mark.slow
def test_two_processes_train_through_ddp_on_gloo(printed_sessions, tmp_path):
    out = tmp_path / "ddp"
    # TMPDIR: torchrun's per-run log folder goes under tmp_path, not into the machine's /tmp
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MASTER_PORT": "29517", "TMPDIR": str(tmp_path)}
    command = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node",
        "2",
        "--master_port",
        "29517",
        "-m",
        "arthromap",
        "train",
        "depth-pose",
        "--data",
        *map(str, printed_sessions),
        "--out",
        str(out),
        *TINY,
    ]
    result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    state = load_checkpoint(out / "checkpoint.pt", kind="depth-pose")
    assert state["epoch"] == 1 and state["step"] == 2  # two steps per process, in lockstep
    assert len(json.loads((out / "history.json").read_text())) == 1
    assert result.stdout.count("run folder:") == 2  # both ranks finish; only rank 0 wrote
    assert sorted(p.name for p in out.iterdir() if p.name.startswith(".")) == []


def no_training(capsys) -> str:
    return capsys.readouterr().err


@pytest.mark.parametrize(
    "case",
    [
        "no-poses",
        "empty-split",
        "existing-out",
        "bad-value",
        "missing-session",
        "other-kind",
        "other-profile",
    ],
)
def test_bad_input_is_refused_before_training(
    case, printed_sessions, trained_runs, tmp_path, capsys
):
    out = tmp_path / "run"
    sessions = list(printed_sessions)
    extra: list[str] = []
    if case == "no-poses":
        copy = tmp_path / "p0"
        shutil.copytree(printed_sessions[0], copy)
        (copy / "sync.csv").write_text((copy / "sync.csv").read_text().splitlines()[0] + "\n")
        sessions, extra = [copy, printed_sessions[1]], []
        match = "p0: 0 of"
    elif case == "empty-split":
        extra, match = ["--val-sessions", "p0", "p1"], "training split is empty"
    elif case == "existing-out":
        out.mkdir()
        (out / "keep.txt").write_text("mine")
        match = "not an empty folder"
    elif case == "bad-value":  # argparse refuses it, before anything is read
        with pytest.raises(SystemExit) as refused:
            main(["train", "depth-pose", "--data", *map(str, sessions), "--out", str(out),
                  "--stride", "0"])  # fmt: skip
        assert refused.value.code == 2
        assert "--stride: '0': must be an integer >= 1" in no_training(capsys)
        assert not out.exists()
        return
    elif case == "missing-session":
        sessions, match = [tmp_path / "nowhere"], "nowhere: cannot open"
    else:
        run, _ = trained_runs
        if case == "other-kind":
            args = ["train", "seg", "--resume", str(run)]
        else:
            args = ["train", "depth-pose", "--resume", str(run), "--profile", "paper"]
        assert main(args) == 2
        err = no_training(capsys)
        assert (
            "a depth-pose checkpoint, not seg" if case == "other-kind" else "cannot change"
        ) in err
        return
    code = main(
        [
            "train",
            "depth-pose",
            "--data",
            *map(str, sessions),
            "--out",
            str(out),
            *(TINY[:-2] if extra[:1] == ["--val-sessions"] else TINY),
            *extra,
        ]
    )
    err = no_training(capsys)
    assert code == 2 and match in err, err
    assert "epoch 1" not in err
    assert not (out / "checkpoint.pt").exists()
    if case == "existing-out":
        assert (out / "keep.txt").read_text() == "mine"


def test_a_reversed_pair_swaps_the_frames_and_inverts_the_motion(printed_sessions):
    from capture.dataset import StereoPairDataset
    from inference.nets.pose import pose_vector_to_matrix

    pairs = StereoPairDataset(printed_sessions[:1], stride=3)
    data = DepthPoseData(pairs, pose_filter_s=0.2, stereo=False, reversed_pairs=True)
    n = len(pairs)
    assert len(data) == 2 * n
    for i in (0, n // 2, n - 1):
        forward, backward = data[i], data[n + i]
        assert torch.equal(backward["left_t"], forward["left_t1"])
        assert torch.equal(backward["left_t1"], forward["left_t"])
        for key in ("pose", "pose_true"):
            there = pose_vector_to_matrix(forward[key][None].double())[0]
            back = pose_vector_to_matrix(backward[key][None].double())[0]
            assert float(forward[key][3:].norm()) > 0.05  # the pair moves
            np.testing.assert_allclose((there @ back).numpy(), np.eye(4), atol=1e-5)
    assert data.target_error().pairs == n  # the forward pairs' targets only
    with pytest.raises(InferenceUsageError, match="left-only"):
        DepthPoseData(pairs, pose_filter_s=0.2, stereo=True, reversed_pairs=True)


def test_the_pose_stage_trains_the_pose_net_alone_from_the_init_run(
    printed_sessions, trained_runs, tmp_path
):
    """`--pose-only`: the depth net is --init's, bit for bit; the pose net moves (here at the
    full 256² input, from an init that ran at the profile's 128²); validation logs the pose
    errors against truth beside no motion's, and no photometric term."""
    from inference.train.checkpoint import load_depth_pose

    run, _ = trained_runs
    init = run / "checkpoint.pt"
    out = tmp_path / "pose"
    assert train(printed_sessions, out, "--pose-only", "--init", str(init),
                 "--reversed-pairs", "--lr", "1e-3", "--pose-input-scale", "1") == 0  # fmt: skip
    before = load_checkpoint(init, kind="depth-pose")["models"]
    after = load_checkpoint(out / "checkpoint.pt", kind="depth-pose")
    for key, value in before["depth"].items():
        assert torch.equal(value, after["models"]["depth"][key]), key
    moved = [k for k, v in before["pose"].items() if not torch.equal(v, after["models"]["pose"][k])]
    assert moved
    val = after["history"][-1]["val"]
    assert val["trans_no_motion_mm"] > 0.1 and val["trans_err_true_mm"] > 0
    assert "photometric" not in val and "photometric" not in after["history"][-1]["train"]
    assert after["config"]["pose_only"] and after["config"]["reversed_pairs"]
    assert load_depth_pose(init)[2].input_scale == 0.5
    assert load_depth_pose(out / "checkpoint.pt")[2].input_scale == 1.0


def test_a_pose_stage_from_scratch_gives_its_pose_net_alone(
    printed_sessions, trained_runs, tmp_path, capsys
):
    """`--pose-only` without --init: the pose net learns from scratch and its depth net stays
    untrained, so export gives the pose net only, evaluate scores the pose net alone (no
    depth, no motions refined through that depth) and --init refuses the checkpoint."""
    from inference.evaluate.run import evaluate
    from inference.export.onnx_export import nets_of_checkpoint
    from inference.train.checkpoint import depth_net_trained

    out = tmp_path / "scratch"
    assert train(printed_sessions, out, "--pose-only", "--lr", "1e-3") == 0
    checkpoint = out / "checkpoint.pt"
    state = load_checkpoint(checkpoint, kind="depth-pose")
    assert not depth_net_trained(state)
    assert depth_net_trained(load_checkpoint(trained_runs[0] / "checkpoint.pt"))
    val = state["history"][-1]["val"]
    assert val["trans_no_motion_mm"] > 0.1 and val["trans_err_true_mm"] > 0
    with pytest.raises(InferenceUsageError, match=r"depth net was never trained.*--net pose"):
        nets_of_checkpoint(checkpoint)
    assert [e.kind for e in nets_of_checkpoint(checkpoint, "pose")] == ["pose"]
    figures = evaluate(printed_sessions[1:], tmp_path / "scored", depth_pose_ckpt=checkpoint,
                       seg_ckpt=None, chunk=4)["sessions"][0]  # fmt: skip
    assert "depth" not in figures and "pose_refined" not in figures
    rpe, still = figures["pose"]["rpe"], figures["pose"]["rpe_no_motion"]
    assert rpe["rmse_mm"] > 0 and still["rmse_mm"] > 0.1
    capsys.readouterr()
    assert train(printed_sessions, tmp_path / "on", "--pose-only", "--init", str(checkpoint)) == 2
    assert "its depth net was never trained" in no_training(capsys)


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        (["--pose-only", "--init", "{init}", "--hints", "--depth-truth", "1"],
         "drop --hints, --depth-truth"),
        (["--pose-only", "--init", "{init}", "--self-supervised-only"],
         "drop --self-supervised-only"),
        (["--reversed-pairs"], "--reversed-pairs must be off without --pose-only"),
        (["--pose-input-scale", "1.5"], "--pose-input-scale must be in (0, 1], got 1.5"),
    ],
)  # fmt: skip
def test_the_pose_stage_refuses_what_trains_depth(
    extra, match, printed_sessions, trained_runs, tmp_path, capsys
):
    refused_before_training(extra, match, printed_sessions, trained_runs, tmp_path, capsys)


def refused_before_training(extra, match, sessions, trained_runs, tmp_path, capsys) -> None:
    """A tiny run with `extra` (``{init}``: the trained run's checkpoint) fails with `match`
    before any epoch, and leaves no run folder."""
    init = trained_runs[0] / "checkpoint.pt"
    out = tmp_path / "run"
    assert train(sessions, out, *[e.format(init=init) for e in extra]) == 2
    err = no_training(capsys)
    assert match in err, err
    assert "epoch 1" not in err and not out.exists()
