"""Depth+pose training, the paper's recipe: ``L_tot = L_self + L_pose`` (see `inference.losses`),
Adam, batch 18, 30 epochs, colour jitter with p = 0.5; the `stereo` variant warps the right
image (known baseline) and the next left image, `mono` only the next left image; the
self-supervised-only baseline drops ``L_pose`` (its pose errors are still logged).

Beyond the paper (each a config field, the paper's setting in brackets): the angle terms of
the pose loss on a 20 mm lever arm (`angle_lever_mm`, [1]: see `inference.losses.pose`), Depth
Hints from classical stereo (`hints`, [off]), a warm-up + cosine learning-rate schedule
(`schedule`, [step]), optionally every scale judged at the input size (`full_resolution`, as
Monodepth2) and a supervised depth term where a training session keeps true depth
(`depth_truth`, its weight, [0]: a printed phantom's model rendered at the tracked pose gives
it in a lab; the self-supervised sessions' truth is never read for training).

The pose stage (`pose_only`, beyond the paper). A depth+pose step costs ~1 s on 2 CPU cores,
nearly all of it the depth net and the warping; the pose net alone costs ~1/20 of that
(`bench/train.py`: 11.3 against 0.51 steps/s at batch 8 on one loaded thread). Its
supervised loss needs neither, so after a joint run a pose stage trains the pose net alone on
``L_pose`` from the joint run's checkpoint (`init`, whose depth net it keeps unchanged) or
from scratch (no `init`: the checkpoint's depth net is then untrained, and only its pose net is
exported or scored), optionally with each pair also taken backwards (`reversed_pairs`, see
`inference.train.data.DepthPoseData`): thousands of pose steps in the time of a few joint ones,
where the joint run's few pose steps left the pose net little better than predicting no motion.

Logged per epoch (train and validation): ``total``, ``photometric``, ``smoothness``,
``hints`` (and ``hint_share``), ``depth_truth`` (the supervised depth term, where it is on),
``translation`` and ``angle`` (the paper's ``L_Trl``, ``L_Ang`` against the supervision
targets) and ``pose`` (their sum, weighted as the total adds it), ``trans_err_mm`` /
``rot_err_deg`` (RMS against the same targets) and, where the sessions keep true poses,
``trans_err_true_mm`` / ``rot_err_true_deg`` with the error of predicting no motion beside
them (``trans_no_motion_mm`` / ``rot_no_motion_deg``); where they keep true depth (validation),
``depth_abs_rel`` and ``depth_a1`` (δ < 1.25), metric, without median scaling.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import torch
from torch import nn

from inference.errors import InferenceUsageError
from inference.losses import self_supervised_loss, supervised_pose_loss
from inference.losses.warp import stereo_transform
from inference.nets.depth import DepthNet
from inference.nets.pose import PoseNet
from inference.nets.profiles import PROFILES, build_depth_net, build_pose_net
from inference.train.augment import jitter_batch
from inference.train.config import DEVICES, SCHEDULES, DictConfig

KIND = "depth-pose"


@dataclass(frozen=True)
class DepthPoseConfig(DictConfig):
    """Every setting of a depth+pose run, with its default (the paper's where it gives one).

    `stride`: frames between t and t+1 of a pair; `pose_filter_s`: the Gaussian (s) the tracker
    trajectory is smoothed with for the pose targets (see `inference.train.data`); validation:
    every `val_every`-th block of `val_block_s` seconds of each session, or whole sessions
    named in `val_sessions`; `encoder_weights`: a torchvision ResNet state dict for the depth and
    pose encoders (``paper`` profile); `max_steps`: batches per epoch (None: all);
    `self_supervised_sessions`: sessions (folder names among the data) that give
    self-supervised samples only — every frame pair, posed or not, and no pose loss (the
    target domain's video without poses or truth); `init`: a depth-pose checkpoint whose nets
    start the run (fine-tuning, with a new optimiser and schedule); `pose_only`: train the pose
    net alone on the supervised pose loss, keeping `init`'s depth net (the pose stage, see
    module; without `init`, the pose net starts from scratch and the depth net is never
    trained: `inference.train.checkpoint.depth_net_trained`), and `reversed_pairs` (pose stage
    only) adds every pair backwards;
    `stereo_input`: the depth net sees both rectified eyes (`inference.nets.stereo_encoder`)
    instead of the left one alone; `pose_input_scale`: the factor the pose net resizes its
    pair by before its encoder (None: the profile's, `DepthPoseProfile.pose_input_scale`).
    """

    profile: str = "realtime"
    stereo: bool = True
    stereo_input: bool = False
    supervised: bool = True
    epochs: int = 30
    batch_size: int = 18
    lr: float = 1e-4
    lr_step_epochs: int = 15
    schedule: str = "step"
    warmup_steps: int = 0
    seed: int = 0
    stride: int = 3
    pose_input_scale: float | None = None
    pose_filter_s: float = 0.15
    angle_lever_mm: float = 20.0
    hints: bool = False
    full_resolution: bool = False
    depth_truth: float = 0.0
    jitter_p: float = 0.5
    self_supervised_sessions: tuple[str, ...] = ()
    init: str | None = None
    pose_only: bool = False
    reversed_pairs: bool = False
    val_block_s: float = 3.0
    val_every: int = 4
    val_sessions: tuple[str, ...] = ()
    encoder_weights: str | None = None
    max_steps: int | None = None
    device: str = "auto"

    def __post_init__(self) -> None:
        def check(name: str, ok: bool, wanted: str) -> None:
            if not ok:
                raise InferenceUsageError(
                    f"--{name.replace('_', '-')} must be {wanted}, got {getattr(self, name)!r}"
                )

        check("profile", self.profile in PROFILES, f"one of {PROFILES}")
        check("epochs", self.epochs >= 1, ">= 1")
        check("batch_size", self.batch_size >= 1, ">= 1")
        check("lr", self.lr > 0, "> 0")
        check("lr_step_epochs", self.lr_step_epochs >= 1, ">= 1")
        check("schedule", self.schedule in SCHEDULES, f"one of {SCHEDULES}")
        check("warmup_steps", self.warmup_steps >= 0, ">= 0")
        check("angle_lever_mm", self.angle_lever_mm > 0, "> 0")
        check("depth_truth", self.depth_truth >= 0, ">= 0")
        check("hints", not self.hints or self.stereo, "off for --mono (hints are stereo)")
        check(
            "stereo_input",
            not self.stereo_input or self.stereo,
            "off for --mono (the stereo depth net sees the right image, so training loads it)",
        )
        check("device", self.device in DEVICES, f"one of {DEVICES}")
        check("stride", self.stride >= 1, ">= 1")
        check(
            "pose_input_scale",
            self.pose_input_scale is None or 0 < self.pose_input_scale <= 1,
            "in (0, 1]",
        )
        check("pose_filter_s", self.pose_filter_s >= 0, ">= 0")
        check("jitter_p", 0 <= self.jitter_p <= 1, "in [0, 1]")
        check("val_block_s", self.val_block_s > 0, "> 0")
        check("val_every", self.val_every >= 2, ">= 2")
        check("max_steps", self.max_steps is None or self.max_steps >= 1, "None or >= 1")
        check(
            "reversed_pairs",
            self.pose_only or not self.reversed_pairs,
            "off without --pose-only (a reversed pair has no right image, hint or truth)",
        )
        if self.pose_only:
            stage = "--pose-only trains the pose net alone on the supervised pose loss"
            refused = {
                "--self-supervised-only": not self.supervised,
                "--hints": self.hints,
                "--full-resolution": self.full_resolution,
                "--depth-truth": self.depth_truth > 0,
                "--self-supervised-sessions": bool(self.self_supervised_sessions),
            }
            given = [flag for flag, on in refused.items() if on]
            if given:
                raise InferenceUsageError(
                    f"{stage}: drop {', '.join(given)} (they train the depth net)"
                )

    @property
    def variant(self) -> str:
        if self.pose_only:
            return "pose stage (the pose net alone, supervised)"
        mode = "stereo" if self.stereo else "mono"
        return f"self-supervised {mode}" if not self.supervised else f"supervised {mode}"

    @property
    def metric(self) -> bool:
        """Whether the depth scale is observable: the stereo baseline or metric poses fix it."""
        return self.stereo or self.supervised


def _rms_rotation_deg(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    from inference.nets.pose import euler_xyz_to_matrix

    R = euler_xyz_to_matrix(a).transpose(1, 2) @ euler_xyz_to_matrix(b)
    cos = ((R.diagonal(dim1=1, dim2=2).sum(1) - 1) / 2).clamp(-1, 1)
    return torch.rad2deg(torch.sqrt((torch.arccos(cos) ** 2).mean()))


class DepthPoseObjective(nn.Module):
    """The two nets and the loss of one step (see module)."""

    LOGGED = (
        "total", "photometric", "smoothness", "automask", "hints", "hint_share", "depth_truth",
        "translation", "angle", "pose", "trans_err_mm", "rot_err_deg", "trans_err_true_mm",
        "rot_err_true_deg", "trans_no_motion_mm", "rot_no_motion_deg", "depth_abs_rel",
        "depth_a1",
    )  # fmt: skip

    def __init__(self, depth_net: DepthNet, pose_net: PoseNet, config: DepthPoseConfig) -> None:
        super().__init__()
        self.depth_net, self.pose_net, self.config = depth_net, pose_net, config
        if config.pose_only:  # frozen: no optimiser step, and DDP syncs no gradient of it
            depth_net.requires_grad_(False)

    def nets(self) -> dict[str, nn.Module]:
        return {"depth": self.depth_net, "pose": self.pose_net}

    def trained_parameters(self) -> list[nn.Parameter]:
        """What the optimiser steps: the pose net's alone in the pose stage."""
        return [p for p in self.parameters() if p.requires_grad]

    def forward(self, batch: dict[str, torch.Tensor], epoch: int) -> dict[str, torch.Tensor]:
        c = self.config
        left_t, left_t1 = batch["left_t"], batch["left_t1"]
        stereo_input = self.depth_net.eyes == 2 and not c.pose_only
        seen = [left_t, left_t1, *([batch["right_t"]] if stereo_input else [])]
        if self.training and c.jitter_p > 0:  # a sample's images get one jitter
            seen = jitter_batch(seen, batch["index"], seed=c.seed, epoch=epoch, p=c.jitter_p)
        net_t, net_t1 = seen[0], seen[1]
        pose, X = self.pose_net(net_t, net_t1)
        out = self._pose_figures(pose, batch)
        if c.pose_only:
            out["total"] = out.get("pose", pose.sum() * 0.0)  # a batch without targets: 0
            return out
        # the stereo net sees the right image beside the left; the loss warps them as recorded
        depth, *sigmas = self.depth_net(torch.cat([net_t, seen[2]], 1) if stereo_input else net_t)
        sources, motions = [left_t1], [torch.linalg.inv(X)]
        if c.stereo:
            sources.append(batch["right_t"])
            motions.append(stereo_transform(batch["baseline_mm"]))
        net = self.depth_net
        terms = self_supervised_loss(
            left_t,
            sources,
            motions,
            sigmas,
            net.depth_from_sigma,
            batch["K"],
            full_resolution=c.full_resolution,
            hint_disparity=batch.get("hint_px") if c.hints else None,
            disparity_from_sigma=net.disparity_from_sigma,
            focal_baseline=net.focal_baseline,
        )
        out.update(
            photometric=terms.photometric, smoothness=terms.smoothness, automask=terms.automask
        )
        total = terms.total
        if c.supervised and "pose" in out:
            total = total + out["pose"]
        if c.depth_truth > 0 and "depth_true" in batch:
            supervised = batch["depth_true"] * batch["truth_supervises"].view(-1, 1, 1, 1)
            term = log_depth_l1(depth, supervised)
            if term is not None:
                out["depth_truth"] = term
                total = total + c.depth_truth * term
        out["total"] = total
        if terms.hints is not None:
            out["hints"], out["hint_share"] = terms.hints, terms.hint_share
        if "depth_true" in batch:
            out.update(depth_figures(depth.detach(), batch["depth_true"]))
        return out

    def _pose_figures(
        self, pose: torch.Tensor, batch: dict[str, torch.Tensor]
    ) -> dict[str, torch.Tensor]:
        """The pose loss against the targets (``pose``: weighted by the batch's share of pairs
        with targets, the term the total adds), its terms and errors, and the errors against
        the truth with predicting no motion's beside them, over the pairs that have each."""
        out: dict[str, torch.Tensor] = {}
        target = batch["pose"]
        has_target = ~torch.isnan(target[:, 0])
        if has_target.any():
            p, t = pose[has_target], target[has_target]
            terms = supervised_pose_loss(p, t, angle_lever_mm=self.config.angle_lever_mm)
            out["pose"] = terms["pose"] * has_target.float().mean()
            out["translation"], out["angle"] = terms["translation"], terms["angle"]
            out["trans_err_mm"] = (p[:, 3:] - t[:, 3:]).norm(dim=1).pow(2).mean().sqrt()
            out["rot_err_deg"] = _rms_rotation_deg(p[:, :3].detach(), t[:, :3])
        true = batch["pose_true"]
        ok = ~torch.isnan(true[:, 0])
        if ok.any():
            p, t = pose[ok].detach(), true[ok]
            out["trans_err_true_mm"] = (p[:, 3:] - t[:, 3:]).norm(dim=1).pow(2).mean().sqrt()
            out["rot_err_true_deg"] = _rms_rotation_deg(p[:, :3], t[:, :3])
            out["trans_no_motion_mm"] = t[:, 3:].norm(dim=1).pow(2).mean().sqrt()
            out["rot_no_motion_deg"] = _rms_rotation_deg(torch.zeros_like(t[:, :3]), t[:, :3])
        return out


def log_depth_l1(depth_mm: torch.Tensor, true_mm: torch.Tensor) -> torch.Tensor | None:
    """Mean |log pred − log true| over the pixels with truth (true > 0): scale errors cost
    alike at every distance; None when no pixel has truth."""
    ok = true_mm > 0
    if not ok.any():
        return None
    return (torch.log(depth_mm[ok].clamp(min=1e-3)) - torch.log(true_mm[ok])).abs().mean()


def depth_figures(depth_mm: torch.Tensor, true_mm: torch.Tensor) -> dict[str, torch.Tensor]:
    """``depth_abs_rel`` and ``depth_a1`` (δ < 1.25) of a batch's metric depth (mm) over the
    pixels with truth (true > 0), no median scaling; empty when no pixel has truth."""
    ok = true_mm > 0
    if not ok.any():
        return {}
    pred, true = depth_mm[ok], true_mm[ok]
    ratio = pred / true
    return {
        "depth_abs_rel": ((pred - true).abs() / true).mean(),
        "depth_a1": (torch.maximum(ratio, 1 / ratio) < 1.25).float().mean(),
    }


def _initialise(
    depth_net: DepthNet, pose_net: PoseNet, path: Path, profile: str, *, pose_only: bool
) -> None:
    """The nets' weights from the depth-pose checkpoint at `path` (`init`), refusing one of
    another profile or one made for another rectified camera. A stereo run from a mono
    checkpoint starts its depth net from the mono one (not in the pose stage, which keeps the
    init's depth net as it is)."""
    from inference.train.checkpoint import depth_net_trained, load_checkpoint, load_weights

    state = load_checkpoint(path, kind=KIND, profile=profile)
    if not depth_net_trained(state):
        raise InferenceUsageError(
            f"--init {path}: its depth net was never trained (a pose stage without --init); "
            "start from a checkpoint with a trained depth net, or --resume that run"
        )
    focal = float(state["rectified"]["K"][0][0])
    if abs(focal - float(depth_net.focal_px)) > 0.01 * float(depth_net.focal_px):
        raise InferenceUsageError(
            f"--init {path}: trained for a rectified focal length of {focal:.6g} px, these "
            f"sessions have {float(depth_net.focal_px):.6g} px"
        )
    init_eyes = 2 if state["config"].get("stereo_input", False) else 1
    warm_start = init_eyes == 1 and depth_net.eyes == 2 and not pose_only
    if init_eyes != depth_net.eyes and not warm_start:
        flag = "add --stereo-input" if init_eyes == 2 else "drop --stereo-input"
        raise InferenceUsageError(
            f"--init {path}: its depth net sees {init_eyes} eye(s), this run's "
            f"{depth_net.eyes}; {flag}"
            + (" (the pose stage keeps the depth net as it is)" if pose_only else "")
        )
    if warm_start:  # the stereo net begins as the mono one (`DepthNet.start_from_mono`)
        mono = build_depth_net(
            profile, focal_px=float(depth_net.focal_px), baseline_mm=float(depth_net.baseline_mm)
        )
        load_weights(path, state, "depth", mono)
        depth_net.start_from_mono(mono)
    else:
        load_weights(path, state, "depth", depth_net)
    load_weights(path, state, "pose", pose_net)


def build_nets(
    config: DepthPoseConfig, *, focal_px: float, baseline_mm: float
) -> tuple[DepthNet, PoseNet]:
    """The profile's nets, with the ImageNet encoder weights when the config names a file."""
    from inference.nets.resnet import ResNetEncoder, load_encoder_weights

    depth_net = build_depth_net(
        config.profile,
        focal_px=focal_px,
        baseline_mm=baseline_mm,
        eyes=2 if config.stereo_input else 1,
    )
    pose_net = build_pose_net(config.profile, input_scale=config.pose_input_scale)
    if config.encoder_weights:
        for encoder in (depth_net.encoder, pose_net.encoder):
            if not isinstance(encoder, ResNetEncoder):
                raise InferenceUsageError(
                    f"--encoder-weights loads torchvision ResNet weights; the {config.profile} "
                    "profile's encoders are not ResNets"
                )
            load_encoder_weights(encoder, config.encoder_weights)
    return depth_net, pose_net


def train_depth_pose(
    config: DepthPoseConfig,
    sessions: Sequence[str | Path],
    out: Path,
    *,
    resume: dict[str, Any] | None = None,
    log: TextIO | None = None,
) -> list[dict[str, Any]]:
    """Train on `sessions` into the run folder `out` (made ready by the caller, see
    `inference.train.run`); `resume`: the run's loaded checkpoint. Returns the history."""
    log = sys.stderr if log is None else log  # the stderr of now, not of import time
    from inference.train.data import DepthPoseData, sessions_for_training, split_pairs
    from inference.train.distributed import Distributed
    from inference.train.loop import start_run

    dist = Distributed.from_env(config.device)
    torch.manual_seed(config.seed)
    unposed = config.self_supervised_sessions
    names = [Path(s).name for s in sessions]
    unknown = sorted(set(unposed) - set(names))
    if unknown:
        raise InferenceUsageError(
            f"--self-supervised-sessions {unknown} are not among the --data sessions {names}"
        )
    opened = [  # self-supervised sessions need no tracker poses
        sessions_for_training([str(s)], need_poses=Path(s).name not in unposed,
                              need_labels=False)[0]
        for s in sessions
    ]  # fmt: skip
    train_pairs, val_pairs = split_pairs(
        opened,
        config.val_sessions,
        stride=config.stride,
        block_s=config.val_block_s,
        every=config.val_every,
        smoothing_s=config.pose_filter_s,
        unposed=unposed,
    )
    if config.pose_only:  # the pose net sees left frames only, and no depth is scored
        train = DepthPoseData(train_pairs, pose_filter_s=config.pose_filter_s, stereo=False,
                              reversed_pairs=config.reversed_pairs)  # fmt: skip
        val = DepthPoseData(val_pairs, pose_filter_s=config.pose_filter_s, stereo=False)
    else:
        settings = {"pose_filter_s": config.pose_filter_s, "stereo": config.stereo,
                    "unposed": unposed, "hints": config.hints}  # fmt: skip
        train = DepthPoseData(train_pairs, **settings, truth=config.depth_truth > 0)
        val = DepthPoseData(val_pairs, **settings, truth=True, validation=True)
    if dist.is_main:
        error = train.target_error()
        if error is not None:
            print(
                f"pose targets vs truth ({error.pairs} pairs, stride {config.stride}, filter "
                f"{config.pose_filter_s} s): {error.translation_mm:.3f} mm, "
                f"{error.rotation_deg:.3f}° RMS; true motion {error.motion_mm:.3f} mm a pair",
                file=log,
            )
        print(
            f"{config.variant}, profile {config.profile}: {len(train)} training and "
            f"{len(val)} validation pairs",
            file=log,
        )
    depth_net, pose_net = build_nets(
        config, focal_px=float(train.K[0, 0]), baseline_mm=train.baseline_mm
    )
    if config.init and resume is None:
        _initialise(
            depth_net, pose_net, Path(config.init), config.profile, pose_only=config.pose_only
        )
    objective = DepthPoseObjective(depth_net, pose_net, config)
    optimizer = torch.optim.Adam(objective.trained_parameters(), lr=config.lr)
    rectified = {"K": train.K.tolist(), "baseline_mm": train.baseline_mm, "metric": config.metric}
    return start_run(
        objective,
        optimizer,
        train,
        val,
        config=config,
        kind=KIND,
        sessions=opened,
        out=out,
        dist=dist,
        resume=resume,
        header={"rectified": rectified},
        log=log,
    )
