"""The training recipe and its loop: the guarded time split, the default blocks on the README's
sessions, the validation figures, Depth Hints, the schedule, non-finite losses, the device
choice, the processes' reduction over a fixed key set, and resuming with unchanged options."""

from __future__ import annotations

import itertools
import json
import math
import os
import re
import shutil
import socket

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp
import torch.nn.functional as F
from torch import nn

from arthromap.cli import main
from capture.dataset import StereoPairDataset
from inference.errors import InferenceUsageError, TrainingDivergedError
from inference.losses.selfsup import self_supervised_loss
from inference.losses.warp import stereo_transform
from inference.stereo.sgbm import confident_disparity
from inference.train.config import DictConfig
from inference.train.data import split_by_time
from inference.train.depth_pose import DepthPoseConfig
from inference.train.distributed import Distributed
from inference.train.loop import LoopSettings, run_loop, schedule
from inference.train.seg import SegConfig


class _Timeline:
    """The part of a `StereoPairDataset` a time split reads: sessions' ``t_ns`` and pairs."""

    class _Session:
        def __init__(self, t_ns: np.ndarray) -> None:
            self.t_ns = t_ns

    def __init__(self, seconds: float, fps: float, stride: int) -> None:
        n = round(seconds * fps)
        self.sessions = [self._Session((np.arange(n) * 1e9 / fps).astype(np.int64))]
        self.pairs = [(0, i, i + stride) for i in range(n - stride)]

    def subset(self, pairs):
        out = _Timeline.__new__(_Timeline)
        out.sessions, out.pairs = self.sessions, list(pairs)
        return out


def test_the_time_split_keeps_a_guard_gap_of_the_smoothing_reach_and_the_stride():
    """Issue 21 item 8: with no gap, training pairs sat next to validation ones and their
    smoothed targets read poses inside validation blocks."""
    fps, stride, sigma_s = 25.0, 3, 0.15
    timeline = _Timeline(16.0, fps, stride)
    train, val = split_by_time(timeline, 3.0, 4, reach_s=3 * sigma_s)
    assert len(train.pairs) > 0 and len(val.pairs) > 0
    t = timeline.sessions[0].t_ns / 1e9
    val_frames = np.array([t[i] for _, a, b in val.pairs for i in (a, b)])
    guard = 3 * sigma_s + stride / fps
    nearest = min(np.abs(val_frames - t[i]).min() for _, a, b in train.pairs for i in (a, b))
    assert nearest >= guard - 1e-9
    # 16 s has one validation block ([9, 12) s): the guard costs a guard and a pair's span
    # on each side of it, and nothing elsewhere
    lost = len(timeline.pairs) - len(train.pairs) - len(val.pairs)
    assert lost <= 2 * (math.ceil(guard * fps) + stride + 1)


def test_the_default_blocks_give_the_readmes_sessions_a_validation_split():
    """Issue 21 item 9: the README's 16 s (and the cards' 12 s) sessions had no 5th block."""
    for config in (DepthPoseConfig(), SegConfig()):
        for seconds in (12.0, 16.0):
            timeline = _Timeline(seconds, 25.0, config.stride)
            train, val = split_by_time(timeline, config.val_block_s, config.val_every, reach_s=0.45)
            assert len(val.pairs) >= 2.5 * 25 - config.stride
            assert len(train.pairs) > len(val.pairs)


def test_classical_stereo_keeps_accurate_disparities_on_the_printed_look(printed_sessions):
    """SGBM with its left-right check keeps half the pixels of every frame, and their depth is
    within 6 % of the truth over the session (pooled: a frame's few gross mismatches near the
    camera move its own mean, 0.02-0.10 on the frames of one session)."""
    pairs = StereoPairDataset([printed_sessions[0]], stride=1, with_gt=True)
    rectifier = pairs.rectifier(0)
    fb = rectifier.K[0, 0] * rectifier.baseline_mm
    errors, shares = [], []
    for i in range(len(pairs)):
        sample = pairs[i]
        disparity = confident_disparity(sample.left_t, sample.right_t)
        ok = (disparity > 0) & (sample.depth_mm > 0)
        shares.append(ok.mean())
        errors.append(np.abs(fb / disparity[ok] - sample.depth_mm[ok]) / sample.depth_mm[ok])
    assert len(shares) >= 10 and min(shares) > 0.15
    assert np.concatenate(errors).mean() < 0.06
    with pytest.raises(ValueError, match="multiple of 16"):
        confident_disparity(sample.left_t, sample.right_t, max_disparity_px=40)


def test_depth_hints_pull_only_where_they_warp_better(printed_sessions):
    pairs = StereoPairDataset([printed_sessions[0]], stride=1, with_gt=True)
    rectifier = pairs.rectifier(0)
    sample = pairs[0]
    to = lambda image: torch.from_numpy(image[..., ::-1].copy()).permute(2, 0, 1)[None] / 255.0  # noqa: E731
    left, right = to(sample.left_t), to(sample.right_t)
    hint = torch.from_numpy(confident_disparity(sample.left_t, sample.right_t))[None, None]
    K = torch.tensor(rectifier.K, dtype=torch.float32)[None]
    fb = float(rectifier.K[0, 0] * rectifier.baseline_mm)
    d_min, d_max = 1.0, 80.0
    to_disparity = lambda sigma: d_min + (d_max - d_min) * sigma  # noqa: E731
    to_depth = lambda sigma: fb / to_disparity(sigma)  # noqa: E731
    motion = [stereo_transform(torch.tensor([rectifier.baseline_mm], dtype=torch.float32))]

    def terms(disparity_px: torch.Tensor):
        sigma = ((disparity_px - d_min) / (d_max - d_min)).clamp(1e-4, 1)
        return self_supervised_loss(
            left, [right], motion, [sigma], to_depth, K, hint_disparity=hint,
            hint_source=0, disparity_from_sigma=to_disparity, focal_baseline=fb,
        )  # fmt: skip

    true_disparity = torch.from_numpy(
        np.where(sample.depth_mm > 0, fb / np.maximum(sample.depth_mm, 1e-3), 10.0)
    )[None, None].float()
    wrong = terms(torch.full_like(hint, 3.0))  # a flat, far surface: hints warp better
    right_depth = terms(true_disparity)  # the truth: hints rarely warp better
    assert float(wrong.hint_share) > 0.5 * float((hint > 0).float().mean())
    assert float(right_depth.hint_share) < 0.5 * float(wrong.hint_share)
    assert float(right_depth.hints) < 0.2 * float(wrong.hints)
    assert math.isclose(
        float(wrong.total), float(wrong.photometric + 1e-3 * wrong.smoothness + wrong.hints),
        rel_tol=1e-6,
    )  # fmt: skip


def test_the_cosine_schedule_warms_up_then_decays_to_zero():
    net = nn.Linear(2, 1)
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-3)
    config = DepthPoseConfig(schedule="cosine", warmup_steps=10, epochs=2, lr=1e-3)
    scheduler = schedule(optimizer, config, steps_per_epoch=50)
    lrs = []
    for _ in range(100):
        lrs.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        scheduler.step()
    assert lrs[0] == pytest.approx(1e-4)
    assert lrs[9] == pytest.approx(1e-3)
    assert lrs[54] == pytest.approx(0.5e-3, rel=0.05)
    assert lrs[-1] < 1e-5
    assert all(a >= b for a, b in itertools.pairwise(lrs[9:]))


@pytest.mark.parametrize("config_cls", [DepthPoseConfig, SegConfig])
def test_cuda_is_refused_where_torch_sees_no_gpu(config_cls):
    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU: the refusal is for machines without one")
    with pytest.raises(InferenceUsageError, match="--device cuda: torch sees no CUDA GPU"):
        Distributed.from_env("cuda")
    with pytest.raises(InferenceUsageError, match="--device must be one of"):
        config_cls(device="tpu")
    assert Distributed.from_env(config_cls().device).device.type == "cpu"


class _Regression(nn.Module):
    """A small real objective for the loop: a linear fit whose loss is NaN on chosen steps."""

    LOGGED = ("total", "mse")

    def __init__(self, nan_steps: set[int]) -> None:
        super().__init__()
        self.net = nn.Linear(3, 1)
        self.nan_steps, self.calls = nan_steps, 0

    def nets(self) -> dict[str, nn.Module]:
        return {"net": self.net}

    def forward(self, batch, epoch):
        x, y = batch
        loss = ((self.net(x) - y) ** 2).mean()
        if self.training:
            if self.calls in self.nan_steps:
                loss = loss * float("nan")
            self.calls += 1
        return {"total": loss, "mse": loss}


@pytest.mark.parametrize("nan_steps", [{3}, set(range(40))])
def test_non_finite_steps_are_not_taken_counted_and_a_diverged_run_stops(nan_steps, tmp_path):
    """Issue 21 item 11: non-finite losses were silently dropped from the history, and their
    backward turned every weight into NaN."""
    g = torch.Generator().manual_seed(0)
    x = torch.randn(64, 3, generator=g)
    data = torch.utils.data.TensorDataset(x, x @ torch.tensor([[1.0], [2.0], [3.0]]))
    objective = _Regression(nan_steps)
    optimizer = torch.optim.SGD(objective.parameters(), lr=0.05)
    settings = LoopSettings(2, 8, 0, "seg", "realtime", logged=_Regression.LOGGED)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, 10)
    run = lambda: run_loop(  # noqa: E731
        objective, optimizer, scheduler, data, data, settings=settings, out=tmp_path,
        dist=Distributed.from_env("cpu"), header={"config": {}, "run_id": "x", "data": []},
    )  # fmt: skip
    if len(nan_steps) > 1:
        with pytest.raises(TrainingDivergedError, match=r"not finite on 8 of 8 steps \(lr 0.05\)"):
            run()
        return
    history = run()
    assert [h["train"]["nonfinite_steps"] for h in history] == [1.0, 0.0]
    assert all(torch.isfinite(p).all() for p in objective.parameters())
    assert history[-1]["val"]["mse"] < history[0]["val"]["mse"]
    saved = json.loads((tmp_path / "history.json").read_text())
    assert saved[0]["train"]["nonfinite_steps"] == 1.0


def _reduce_on_two_processes(rank: int, port: int, results) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE="2", LOCAL_RANK=str(rank))  # fmt: skip
    dist = Distributed.from_env("cpu")
    try:
        # rank 0 saw truth in its share and one finite angle; rank 1 neither
        sums = (
            {"total": (4.0, 2), "trans_err_true_mm": (3.0, 1)} if rank == 0 else {"total": (2.0, 2)}
        )
        results[rank] = dist.all_mean(sums, ("angle", "total", "trans_err_true_mm"))
    finally:
        dist.close()


def test_processes_average_over_a_fixed_key_set_when_their_keys_differ():
    """Issue 21 item 10: each rank reduced its own keys (a truth-only key, a non-finite value
    dropped on one rank): the collectives mismatched or averaged the wrong figures."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    results = mp.Manager().dict()
    mp.start_processes(_reduce_on_two_processes, args=(port, results), nprocs=2,
                       start_method="spawn", join=True)  # fmt: skip
    for rank in (0, 1):
        assert results[rank] == {"total": 1.5, "trans_err_true_mm": 3.0}
    single = Distributed(0, 1, torch.device("cpu"))
    with pytest.raises(InferenceUsageError, match=r"logged keys \['extra'\]"):
        single.all_mean({"extra": (1.0, 1)}, ("total",))


def test_a_run_logs_the_figures_that_matter_and_resumes_with_unchanged_options(
    trained_runs, tmp_path
):
    """Validation logs metric depth error and the pose error beside the no-motion error; seg
    logs mIoU. Issue 21 item 12: ``--resume`` refused an unchanged ``--val-sessions`` (a list in
    the checkpoint against a tuple on the command line)."""
    dp, seg = trained_runs
    val = json.loads((dp / "history.json").read_text())[-1]["val"]
    for key in ("depth_abs_rel", "depth_a1", "trans_err_true_mm", "trans_no_motion_mm",
                "rot_err_true_deg", "rot_no_motion_deg"):  # fmt: skip
        assert math.isfinite(val[key]), key
    assert val["depth_abs_rel"] > 0 and 0 <= val["depth_a1"] <= 1
    assert val["trans_no_motion_mm"] > 0.1  # the sweep moves: no motion is an error
    seg_val = json.loads((seg / "history.json").read_text())[-1]["val"]
    assert 0 <= seg_val["miou"] <= 1 and "iou_cartilage" in seg_val
    assert not any(k.startswith(("inter_", "union_")) for k in seg_val)
    copy = tmp_path / "seg"
    shutil.copytree(seg, copy)
    assert main(["train", "seg", "--resume", str(copy), "--val-sessions", "c1",
                 "--epochs", "2"]) == 0  # fmt: skip
    assert len(json.loads((copy / "history.json").read_text())) == 2


def test_a_seg_run_fine_tunes_another_runs_net_with_its_batch_norm_frozen(
    trained_runs, cadaver_sessions, tmp_path, capsys
):
    """``train seg --init CKPT --freeze-batch-norm``: the net starts as the checkpoint's (with a
    learning rate of 1e-12 its weights are still the checkpoint's after 3 steps); its BatchNorm
    statistics are estimated once over the training samples (here fewer than
    `BATCH_NORM_SAMPLES`: all of them, in batches of 2) and no training step updates them. A
    depth-pose checkpoint is refused before any training, and no run folder is left. With
    ``--dice-weight 0.5`` the loss minimised is the cross-entropy plus half the soft Dice loss,
    both logged."""
    from inference.train.checkpoint import load_checkpoint
    from inference.train.seg import BATCH_NORM_SAMPLES

    dp, seg = trained_runs
    data = ["--data", *map(str, cadaver_sessions), "--val-sessions", "c1", "--epochs", "1",
            "--batch-size", "2", "--max-steps", "3"]  # fmt: skip
    tuned = tmp_path / "tuned"
    assert main(["train", "seg", *data, "--out", str(tuned), "--init", str(seg / "best.pt"),
                 "--freeze-batch-norm", "--lr", "1e-12", "--dice-weight", "0.5"]) == 0  # fmt: skip
    before = load_checkpoint(seg / "best.pt", kind="seg")["models"]["seg"]
    state = load_checkpoint(tuned / "checkpoint.pt", kind="seg")
    after = state["models"]["seg"]
    weights = [k for k, v in before.items() if v.is_floating_point() and "running" not in k]
    assert len(weights) > 20
    for key in weights:
        torch.testing.assert_close(after[key], before[key], rtol=0, atol=1e-9)
    samples = int(re.search(r"(\d+) training samples", capsys.readouterr().err).group(1))
    estimate_batches = math.ceil(min(samples, BATCH_NORM_SAMPLES) / 2)
    counts = {int(v) for k, v in after.items() if k.endswith("num_batches_tracked")}
    assert counts == {estimate_batches}  # the estimate's batches, none of the 3 training steps
    means = [k for k in after if k.endswith("running_mean")]
    assert means and all(not torch.equal(after[k], before[k]) for k in means)
    assert state["config"]["init"] == str(seg / "best.pt") and state["config"]["freeze_batch_norm"]
    (epoch,) = json.loads((tuned / "history.json").read_text())
    for split in ("train", "val"):
        figures = epoch[split]
        assert 0 < figures["dice"] < 1
        assert figures["total"] == pytest.approx(figures["ce"] + 0.5 * figures["dice"], rel=1e-5)
    wrong = tmp_path / "wrong"
    assert main(["train", "seg", *data, "--out", str(wrong), "--init", str(dp / "best.pt")]) == 2
    assert "a depth-pose checkpoint, not seg" in capsys.readouterr().err
    assert not wrong.exists()


def test_the_soft_dice_loss_scores_the_overlap_of_the_tissues():
    from inference.train.seg import soft_dice_loss

    labels = torch.zeros(2, 8, 8, dtype=torch.long)
    labels[:, :4, :4], labels[:, 4:, 4:] = 1, 2  # two tissues; classes 3 and 4 absent
    exact = F.one_hot(labels, 5).permute(0, 3, 1, 2).float() * 40.0
    assert soft_dice_loss(exact, labels) == pytest.approx(0.0, abs=1e-3)
    # uniform probabilities: each present tissue overlaps 32 · 0.2 of 128 · 0.2 + 32 pixels,
    # each absent one scores (0 + 1) / (25.6 + 1)
    uniform = torch.zeros(2, 5, 8, 8, requires_grad=True)
    present = (2 * 6.4 + 1) / (25.6 + 32 + 1)
    absent = 1 / (25.6 + 1)
    loss = soft_dice_loss(uniform, labels)
    assert loss.item() == pytest.approx(1 - (2 * present + 2 * absent) / 4, rel=1e-5)
    loss.backward()
    assert uniform.grad.abs().sum() > 0


def test_batch_norm_statistics_are_estimated_over_the_batches_given():
    from inference.train.seg import estimate_batch_norm

    torch.manual_seed(0)
    net = nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4, momentum=0.1))
    batches = [torch.rand(2, 3, 8, 8) * (1 + k) for k in range(3)]
    estimate_batch_norm(net, batches)
    with torch.no_grad():
        features = [net[0](b) for b in batches]
    bn = net[1]
    torch.testing.assert_close(
        bn.running_mean, torch.stack([f.mean((0, 2, 3)) for f in features]).mean(0)
    )
    torch.testing.assert_close(
        bn.running_var, torch.stack([f.var((0, 2, 3)) for f in features]).mean(0)
    )
    assert bn.momentum == 0.1 and not net.training and int(bn.num_batches_tracked) == 3


def test_configs_read_back_the_lists_json_keeps():
    config = DepthPoseConfig(val_sessions=("p1",))
    assert isinstance(config, DictConfig)
    assert DepthPoseConfig.from_dict(json.loads(json.dumps(config.as_dict()))) == config


def test_fine_tuning_on_unlabelled_target_video_starts_from_a_checkpoint(
    trained_runs, printed_sessions, cadaver_sessions, tmp_path, capsys
):
    """``--init`` starts from a run's nets; ``--self-supervised-sessions`` takes every frame
    pair of those sessions, posed or not, with no pose loss (the cadaver look's video)."""
    dp, _ = trained_runs
    out = tmp_path / "tuned"
    cadaver = cadaver_sessions[0]
    args = ["train", "depth-pose", "--data", str(printed_sessions[0]), str(cadaver),
            "--self-supervised-sessions", cadaver.name, "--init", str(dp / "checkpoint.pt"),
            "--val-sessions", printed_sessions[0].name, "--epochs", "1", "--batch-size", "2",
            "--max-steps", "2", "--out", str(out)]  # fmt: skip
    assert main(args) == 0
    from capture.dataset import Session
    from inference.train.checkpoint import load_checkpoint, load_depth_pose

    unposed_pairs = len(Session(cadaver)) - 3
    assert f"{unposed_pairs} training" in capsys.readouterr().err
    start = load_checkpoint(dp / "checkpoint.pt", kind="depth-pose")["models"]["depth"]
    _, tuned, _ = load_depth_pose(out / "checkpoint.pt")
    moved = [k for k, v in tuned.state_dict().items() if k in start and v.dtype.is_floating_point
             and not torch.equal(v, start[k])]  # fmt: skip
    assert moved  # it trained from the run's weights...
    _, fresh, _ = load_depth_pose(dp / "checkpoint.pt")
    first = next(iter(k for k in fresh.state_dict() if k.endswith("weight")))
    assert torch.allclose(tuned.state_dict()[first], fresh.state_dict()[first], atol=0.05)
    bad = [*args[:-1], str(tmp_path / "bad")]
    bad[bad.index(cadaver.name, bad.index("--self-supervised-sessions"))] = "nowhere"
    assert main(bad) == 2
    assert "--self-supervised-sessions ['nowhere'] are not among" in capsys.readouterr().err
