"""Segmentation training, the paper's recipe: the spectral U-Net (`inference.nets.segnet`,
RGB → 36 bands inside the graph) with softmax cross-entropy, SGD, and the 6× augmentation of
`inference.train.data.SegData`. Trained in-distribution (cadaver-like sessions) as in the paper.

Logged per epoch: ``ce`` (= ``total``) and ``accuracy`` (pixel accuracy), train and validation.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import torch
import torch.nn.functional as F
from torch import nn

from inference.errors import InferenceUsageError
from inference.nets.profiles import PROFILES
from inference.train.config import DictConfig

KIND = "seg"


@dataclass(frozen=True)
class SegConfig(DictConfig):
    """Every setting of a segmentation run, with its default."""

    profile: str = "realtime"
    epochs: int = 30
    batch_size: int = 8
    lr: float = 0.05
    momentum: float = 0.9
    lr_step_epochs: int = 20
    seed: int = 0
    stride: int = 1
    augment: bool = True
    val_block_s: float = 4.0
    val_every: int = 5
    val_sessions: tuple[str, ...] = ()
    max_steps: int | None = None

    def __post_init__(self) -> None:
        for name, ok, wanted in (
            ("profile", self.profile in PROFILES, f"one of {PROFILES}"),
            ("epochs", self.epochs >= 1, ">= 1"),
            ("batch_size", self.batch_size >= 1, ">= 1"),
            ("lr", self.lr > 0, "> 0"),
            ("momentum", 0 <= self.momentum < 1, "in [0, 1)"),
            ("lr_step_epochs", self.lr_step_epochs >= 1, ">= 1"),
            ("stride", self.stride >= 1, ">= 1"),
            ("val_block_s", self.val_block_s > 0, "> 0"),
            ("val_every", self.val_every >= 2, ">= 2"),
            ("max_steps", self.max_steps is None or self.max_steps >= 1, "None or >= 1"),
        ):
            if not ok:
                raise InferenceUsageError(
                    f"--{name.replace('_', '-')} must be {wanted}, got {getattr(self, name)!r}"
                )


class SegObjective(nn.Module):
    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def nets(self) -> dict[str, nn.Module]:
        return {"seg": self.net}

    def forward(
        self, batch: tuple[torch.Tensor, torch.Tensor], epoch: int
    ) -> dict[str, torch.Tensor]:
        images, labels = batch
        logits = self.net(images)
        ce = F.cross_entropy(logits, labels)
        accuracy = (logits.detach().argmax(1) == labels).float().mean()
        return {"total": ce, "ce": ce, "accuracy": accuracy}


def build_seg_net(profile: str) -> nn.Module:
    from inference.nets.segnet import SegNet

    return SegNet(profile)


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

    dist = Distributed.from_env("cpu")
    torch.manual_seed(config.seed)
    opened = sessions_for_training([str(s) for s in sessions], need_poses=False, need_labels=True)
    train_pairs, val_pairs = split_pairs(
        opened,
        config.val_sessions,
        stride=config.stride,
        block_s=config.val_block_s,
        every=config.val_every,
        with_gt=True,
    )
    train = SegData(train_pairs, augment=config.augment, seed=config.seed)
    val = SegData(val_pairs, augment=False, seed=config.seed)
    if dist.is_main:
        print(
            f"segmentation, profile {config.profile}: {len(train)} training samples "
            f"({len(train_pairs)} frames), {len(val)} validation frames",
            file=log,
        )
    objective = SegObjective(build_seg_net(config.profile))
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
