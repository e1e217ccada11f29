"""Segmentation training, the paper's recipe: the spectral U-Net (`inference.nets.segnet`,
RGB → 36 bands inside the graph) with softmax cross-entropy, SGD, and the 6× augmentation of
`inference.train.data.SegData`. Trained in-distribution (cadaver-like sessions) as in the paper;
``init``: a seg checkpoint whose net the run starts from (fine-tuning on more sessions).

``freeze_batch_norm``: the BatchNorm layers normalise with fixed statistics, estimated once at the
start over `BATCH_NORM_SAMPLES` training samples (`estimate_batch_norm`), and stay in eval mode
while the other weights train, so that the net trains as it will run. Without it, the running
statistics follow the last ~10 batches (momentum 0.1), and the validation mIoU of a run swung by
0.1–0.2 from one epoch to the next while the training mIoU (batch statistics) held at 0.85 and
the learning rate was near 0.

``dice_weight``: adds that weight times a soft Dice loss over the four tissues (one minus
the mean, over the classes, of 2·Σ p·t / (Σ p + Σ t) on the batch's softmax p and one-hot
labels t), a term on the overlap the mIoU scores, which a thin class (the meniscus) moves as
much as a large one; 0 (the paper): cross-entropy alone.

Logged per epoch: ``ce``, ``dice`` (with ``dice_weight``), ``total``, ``accuracy`` (pixel
accuracy), ``miou`` (the mean IoU of the four tissues, background left out, as the model cards
give it) and ``iou_<class>``, train and validation; the IoUs come from intersection and union
counts summed over the epoch, not from per-batch ratios.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import torch
import torch.nn.functional as F
from torch import nn

from hw.classes import CLASS_NAMES
from inference.errors import InferenceUsageError
from inference.nets.profiles import PROFILES
from inference.train.config import DEVICES, SCHEDULES, DictConfig

KIND = "seg"
BATCH_NORM_SAMPLES = 1024


@dataclass(frozen=True)
class SegConfig(DictConfig):
    """Every setting of a segmentation run, with its default."""

    profile: str = "realtime"
    epochs: int = 30
    batch_size: int = 8
    lr: float = 0.05
    momentum: float = 0.9
    lr_step_epochs: int = 20
    schedule: str = "step"
    warmup_steps: int = 0
    seed: int = 0
    stride: int = 1
    augment: bool = True
    val_block_s: float = 3.0
    val_every: int = 4
    val_sessions: tuple[str, ...] = ()
    max_steps: int | None = None
    device: str = "auto"
    init: str | None = None
    freeze_batch_norm: bool = False
    dice_weight: float = 0.0

    def __post_init__(self) -> None:
        for name, ok, wanted in (
            ("profile", self.profile in PROFILES, f"one of {PROFILES}"),
            ("epochs", self.epochs >= 1, ">= 1"),
            ("batch_size", self.batch_size >= 1, ">= 1"),
            ("lr", self.lr > 0, "> 0"),
            ("momentum", 0 <= self.momentum < 1, "in [0, 1)"),
            ("lr_step_epochs", self.lr_step_epochs >= 1, ">= 1"),
            ("schedule", self.schedule in SCHEDULES, f"one of {SCHEDULES}"),
            ("warmup_steps", self.warmup_steps >= 0, ">= 0"),
            ("device", self.device in DEVICES, f"one of {DEVICES}"),
            ("stride", self.stride >= 1, ">= 1"),
            ("val_block_s", self.val_block_s > 0, "> 0"),
            ("val_every", self.val_every >= 2, ">= 2"),
            ("max_steps", self.max_steps is None or self.max_steps >= 1, "None or >= 1"),
            ("dice_weight", self.dice_weight >= 0, ">= 0"),
        ):
            if not ok:
                raise InferenceUsageError(
                    f"--{name.replace('_', '-')} must be {wanted}, got {getattr(self, name)!r}"
                )


class SegObjective(nn.Module):
    LOGGED = (
        "total",
        "ce",
        "dice",
        "accuracy",
        *(f"{part}_{c}" for c in range(1, len(CLASS_NAMES)) for part in ("inter", "union")),
    )

    def __init__(
        self, net: nn.Module, *, freeze_batch_norm: bool = False, dice_weight: float = 0.0
    ) -> None:
        super().__init__()
        self.net = net
        self.freeze_batch_norm, self.dice_weight = freeze_batch_norm, dice_weight

    def train(self, mode: bool = True) -> SegObjective:
        """As `nn.Module.train`; with `freeze_batch_norm` the BatchNorm layers stay in eval
        mode (their statistics fixed, their scale and shift still trained)."""
        super().train(mode)
        if self.freeze_batch_norm:
            for layer in _batch_norms(self.net):
                layer.eval()
        return self

    @staticmethod
    def finish_epoch(stats: dict[str, float]) -> dict[str, float]:
        """The epoch's means → the logged figures: ``miou`` and ``iou_<class>`` from the
        intersection/union counts (dropped), the rest as they are."""
        out = {k: v for k, v in stats.items() if not k.startswith(("inter_", "union_"))}
        ious = []
        for c in range(1, len(CLASS_NAMES)):
            union = stats.get(f"union_{c}", 0.0)
            if union > 0:
                ious.append(stats.get(f"inter_{c}", 0.0) / union)
                out[f"iou_{CLASS_NAMES[c]}"] = ious[-1]
        if ious:
            out["miou"] = sum(ious) / len(ious)
        return out

    def nets(self) -> dict[str, nn.Module]:
        return {"seg": self.net}

    def forward(
        self, batch: tuple[torch.Tensor, torch.Tensor], epoch: int
    ) -> dict[str, torch.Tensor]:
        images, labels = batch
        logits = self.net(images)
        ce = F.cross_entropy(logits, labels)
        predicted = logits.detach().argmax(1)
        out = {"total": ce, "ce": ce, "accuracy": (predicted == labels).float().mean()}
        if self.dice_weight > 0:
            out["dice"] = soft_dice_loss(logits, labels)
            out["total"] = ce + self.dice_weight * out["dice"]
        for c in range(1, len(CLASS_NAMES)):
            p, t = predicted == c, labels == c
            out[f"inter_{c}"] = (p & t).float().sum()
            out[f"union_{c}"] = (p | t).float().sum()
        return out


def soft_dice_loss(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """One minus the mean soft Dice of the tissues (classes 1…, background left out) over the
    batch: `logits` (B, C, H, W), `labels` (B, H, W) int64. A class absent from both the batch's
    labels and its probabilities counts as a perfect overlap."""
    probs = torch.softmax(logits, dim=1)[:, 1:]
    truth = F.one_hot(labels, logits.shape[1]).permute(0, 3, 1, 2)[:, 1:].to(probs.dtype)
    overlap = (probs * truth).sum(dim=(0, 2, 3))
    size = probs.sum(dim=(0, 2, 3)) + truth.sum(dim=(0, 2, 3))
    return 1 - ((2 * overlap + 1.0) / (size + 1.0)).mean()


def build_seg_net(profile: str) -> nn.Module:
    from inference.nets.segnet import SegNet

    return SegNet(profile)


def _batch_norms(net: nn.Module) -> list[nn.modules.batchnorm._BatchNorm]:
    return [m for m in net.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]


def estimate_batch_norm(net: nn.Module, batches: Iterable[torch.Tensor]) -> None:
    """Replace the running statistics of `net`'s BatchNorm layers by their averages over
    `batches` (B, 3, H, W) (a cumulative average of each batch's mean and variance, the
    weights untouched); `net` is left in eval mode."""
    layers = _batch_norms(net)
    momenta = [m.momentum for m in layers]
    for m in layers:
        m.reset_running_stats()
        m.momentum = None
    net.train()
    with torch.no_grad():
        for images in batches:
            net(images)
    for m, momentum in zip(layers, momenta, strict=True):
        m.momentum = momentum
    net.eval()


def _initialise(net: nn.Module, path: Path, profile: str) -> None:
    """The net's weights from the seg checkpoint at `path` (`init`: fine-tuning), refusing one
    of another profile."""
    from inference.train.checkpoint import load_checkpoint, load_weights

    state = load_checkpoint(path, kind=KIND, profile=profile)
    load_weights(path, state, "seg", net)


def train_seg(
    config: SegConfig,
    sessions: Sequence[str | Path],
    out: Path,
    *,
    resume: dict[str, Any] | None = None,
    log: TextIO | None = None,
) -> list[dict[str, Any]]:
    """Train on `sessions` (with ground-truth labels) into the run folder `out`."""
    log = sys.stderr if log is None else log  # the stderr of now, not of import time
    from inference.train.data import SegData, sessions_for_training, split_pairs
    from inference.train.distributed import Distributed
    from inference.train.loop import start_run

    dist = Distributed.from_env(config.device)
    torch.manual_seed(config.seed)
    opened = sessions_for_training([str(s) for s in sessions], need_poses=False, need_labels=True)
    train_pairs, val_pairs = split_pairs(
        opened,
        config.val_sessions,
        stride=config.stride,
        block_s=config.val_block_s,
        every=config.val_every,
        with_gt=True,
        need_poses=False,
    )
    train = SegData(train_pairs, augment=config.augment, seed=config.seed)
    val = SegData(val_pairs, augment=False, seed=config.seed)
    if dist.is_main:
        print(
            f"segmentation, profile {config.profile}: {len(train)} training samples "
            f"({len(train_pairs)} frames), {len(val)} validation frames",
            file=log,
        )
    net = build_seg_net(config.profile)
    if config.init and resume is None:
        _initialise(net, Path(config.init), config.profile)
    if config.freeze_batch_norm and resume is None:
        picked = torch.randperm(len(train), generator=torch.Generator().manual_seed(config.seed))
        picked = picked[:BATCH_NORM_SAMPLES].tolist()
        estimate_batch_norm(
            net,
            (
                torch.stack([train[i][0] for i in picked[k : k + config.batch_size]])
                for k in range(0, len(picked), config.batch_size)
            ),
        )
    objective = SegObjective(net, freeze_batch_norm=config.freeze_batch_norm,
                             dice_weight=config.dice_weight)  # fmt: skip
    optimizer = torch.optim.SGD(objective.parameters(), lr=config.lr, momentum=config.momentum)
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
        log=log,
    )
