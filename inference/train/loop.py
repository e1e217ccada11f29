"""The one training loop both trainers share: epochs over a `DistributedSampler` (one process or
many), a progress bar with the running losses and rate, validation every epoch, an atomic
checkpoint (``checkpoint.pt``, the latest; ``best.pt``, the lowest validation total) and the
history/curves after each epoch, exact resume.

The work of a step is the `Objective`'s: ``objective(batch, epoch)`` returns a dict of scalar
tensors with a ``total`` to minimise (other entries are logged). The objective holds the nets
(``objective.nets()`` names them for the checkpoint); on several processes it is wrapped in
DistributedDataParallel. Data order depends only on ``(seed, epoch)`` and every random draw of a
step on ``(seed, epoch, sample index)``, so a run resumed from a checkpoint takes the same steps
as one that never stopped.

Devices: the nets and each batch go to `Distributed.device` (a CUDA GPU with ``--device auto``
when torch sees one); on CUDA the step runs under autocast, bf16 where the GPU has it, else
fp16 with a gradient scaler, and batches come from pinned memory.

Non-finite losses: a step whose ``total`` is not finite is not taken (no backward, no
optimiser step, so the weights stay finite); such steps are counted in the epoch's
``nonfinite_steps`` and shown on the progress bar, and a run where more than
`MAX_NONFINITE_SHARE` of an epoch's steps (and at least `MIN_NONFINITE_STEPS`) were not finite
stops with `TrainingDivergedError`, its last good epoch kept in ``checkpoint.pt``.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, TextIO

import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset, DistributedSampler

from inference.errors import InferenceUsageError, TrainingDivergedError
from inference.train import checkpoint as ckpt
from inference.train.distributed import Distributed
from inference.train.run import BEST, CHECKPOINT, write_history

MAX_NONFINITE_SHARE = 0.1
MIN_NONFINITE_STEPS = 5


class Objective(Protocol):
    def __call__(self, batch: Any, epoch: int) -> dict[str, torch.Tensor]: ...

    def nets(self) -> dict[str, nn.Module]: ...


@dataclass(frozen=True)
class LoopSettings:
    """`epochs` to reach, `batch_size` per process, `seed`, `max_steps` per epoch (None: the
    whole split; for short experiments and tests), `kind`/`profile` for the checkpoint,
    `logged` the keys the objective may log (the fixed set the processes average over), and
    whether the schedule steps per optimiser step."""

    epochs: int
    batch_size: int
    seed: int
    kind: str
    profile: str
    logged: tuple[str, ...]
    max_steps: int | None = None
    schedule_per_step: bool = False


def _mean(rows: list[dict[str, float]]) -> dict[str, float]:
    keys = {k for row in rows for k in row}
    return {k: sum(r[k] for r in rows if k in r) / sum(k in r for r in rows) for k in keys}


def _sums(rows: list[dict[str, float]]) -> dict[str, tuple[float, int]]:
    """Each key's (sum, count) over the rows that have it."""
    keys = {k for row in rows for k in row}
    return {k: (sum(r[k] for r in rows if k in r), sum(k in r for r in rows)) for k in keys}


def _scalars(losses: dict[str, torch.Tensor]) -> dict[str, float]:
    return {k: float(v.detach()) for k, v in losses.items() if torch.isfinite(v.detach())}


def _to(batch: Any, device: torch.device) -> Any:
    """A batch (tensors, or dicts/tuples/lists of them) on `device`."""
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {k: _to(v, device) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(_to(v, device) for v in batch)
    return batch


class _Precision:
    """Autocast and gradient scaling of a step on `device` (see module)."""

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.dtype: torch.dtype | None = None
        if device.type == "cuda":
            self.dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.dtype == torch.float16)

    def autocast(self) -> Any:
        return torch.autocast(self.device.type, dtype=self.dtype, enabled=self.dtype is not None)

    def step(self, total: torch.Tensor, optimizer: torch.optim.Optimizer) -> None:
        optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(total).backward()
        self.scaler.step(optimizer)
        self.scaler.update()


def _is_best(history: list[dict[str, Any]]) -> bool:
    """Whether the last epoch has the lowest validation total so far (no validation: no)."""
    totals = [h["val"]["total"] for h in history if "total" in h.get("val", {})]
    return bool(totals) and "total" in history[-1].get("val", {}) and totals[-1] <= min(totals)


def _loader(
    dataset: Dataset,
    settings: LoopSettings,
    dist: Distributed,
    shuffle: bool,
    collate: Callable | None,
) -> tuple[DataLoader, DistributedSampler]:
    sampler = DistributedSampler(
        dataset,
        num_replicas=dist.world_size,
        rank=dist.rank,
        shuffle=shuffle,
        seed=settings.seed,
        drop_last=False,
    )
    loader = DataLoader(
        dataset,
        batch_size=settings.batch_size,
        sampler=sampler,
        num_workers=0,
        collate_fn=collate,
        pin_memory=dist.device.type == "cuda",
    )
    return loader, sampler


def run_loop(
    objective: nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    train: Dataset,
    val: Dataset | None,
    *,
    settings: LoopSettings,
    out: Path,
    dist: Distributed,
    header: dict[str, Any],
    resume: dict[str, Any] | None = None,
    collate: Callable | None = None,
    log: TextIO | None = None,
) -> list[dict[str, Any]]:
    """Train to ``settings.epochs``; returns the history (one dict per epoch). `header`: the
    checkpoint's ``config``, ``run_id`` and ``data`` entries. `resume`: a loaded checkpoint.
    `scheduler` steps after every optimiser step when ``settings.schedule_per_step``, else
    after every epoch."""
    log = sys.stderr if log is None else log  # the stderr of now, not of import time
    from tqdm import tqdm

    history: list[dict[str, Any]] = []
    start, step = 0, 0
    if resume is not None:
        for name, net in objective.nets().items():
            net.load_state_dict(resume["models"][name])
        optimizer.load_state_dict(resume["optimizer"])
        scheduler.load_state_dict(resume["scheduler"])
        torch.set_rng_state(resume["rng"])
        start, step, history = int(resume["epoch"]), int(resume["step"]), list(resume["history"])
        if start >= settings.epochs:
            raise InferenceUsageError(
                f"the run already has {start} epochs; ask for more with --epochs (> {start})"
            )
    objective.to(dist.device)
    precision = _Precision(dist.device)
    finish = getattr(objective, "finish_epoch", None)
    model: nn.Module = objective
    if dist.active:
        model = nn.parallel.DistributedDataParallel(objective)
    train_loader, train_sampler = _loader(train, settings, dist, True, collate)
    val_loader = None if val is None else _loader(val, settings, dist, False, collate)[0]
    for epoch in range(start, settings.epochs):
        train_sampler.set_epoch(epoch)
        objective.train()
        rows: list[dict[str, float]] = []
        total = (
            len(train_loader)
            if settings.max_steps is None
            else min(len(train_loader), settings.max_steps)
        )
        bar = tqdm(
            total=total,
            desc=f"epoch {epoch + 1}/{settings.epochs}",
            unit="batch",
            file=log,
            disable=not dist.is_main,
            dynamic_ncols=True,
            leave=True,
        )
        t0 = time.perf_counter()
        nonfinite = 0
        for i, batch in enumerate(train_loader):
            if i >= total:
                break
            with precision.autocast():
                losses = model(_to(batch, dist.device), epoch)
            if torch.isfinite(losses["total"].detach()):
                precision.step(losses["total"], optimizer)
            else:
                nonfinite += 1
            step += 1
            if settings.schedule_per_step:
                scheduler.step()
            rows.append(_scalars(losses))
            shown = {
                k: f"{v:.4g}"
                for k, v in _mean(rows[-20:]).items()
                if k in ("total", "photometric", "translation", "angle", "ce")
            }
            bar.set_postfix({**shown, **({"nonfinite": nonfinite} if nonfinite else {})})
            bar.update()
        bar.close()
        if nonfinite > max(MIN_NONFINITE_STEPS - 1, MAX_NONFINITE_SHARE * total):
            raise TrainingDivergedError(
                f"epoch {epoch + 1}: the loss was not finite on {nonfinite} of {total} steps "
                f"(lr {optimizer.param_groups[0]['lr']:.3g}); the run diverged. "
                f"{out / CHECKPOINT} keeps the last good epoch; lower --lr and train anew"
            )
        if not settings.schedule_per_step:
            scheduler.step()
        train_stats = dist.all_mean(_sums(rows), settings.logged)
        if finish is not None:
            train_stats = finish(train_stats)
        train_stats["nonfinite_steps"] = float(nonfinite)
        entry: dict[str, Any] = {
            "epoch": epoch + 1,
            "step": step,
            "train": train_stats,
            "seconds": time.perf_counter() - t0,
            "lr": optimizer.param_groups[0]["lr"],
        }
        if val_loader is not None:
            objective.eval()
            with torch.no_grad(), precision.autocast():
                val_rows = [
                    _scalars(objective(_to(batch, dist.device), epoch)) for batch in val_loader
                ]
            entry["val"] = dist.all_mean(_sums(val_rows), settings.logged)
            if finish is not None:
                entry["val"] = finish(entry["val"])
        history.append(entry)
        if dist.is_main:
            state = {
                **header,
                "kind": settings.kind,
                "profile": settings.profile,
                "epoch": epoch + 1,
                "step": step,
                "history": history,
                "models": {n: net.state_dict() for n, net in objective.nets().items()},
                "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(),
                "rng": torch.get_rng_state(),
            }
            ckpt.save_checkpoint(out / CHECKPOINT, state)
            if _is_best(history):
                ckpt.save_checkpoint(out / BEST, state)
            write_history(out, history, out.name)
            summary = ", ".join(f"{k} {v:.4g}" for k, v in sorted(entry.get("val", {}).items()))
            print(
                f"epoch {epoch + 1}: {entry['seconds']:.1f} s; val: {summary or '-'}",
                file=log,
                flush=True,
            )
        dist.barrier()
    return history


def start_run(
    objective: nn.Module,
    optimizer: torch.optim.Optimizer,
    train: Dataset,
    val: Dataset | None,
    *,
    config: Any,
    kind: str,
    sessions: list[Any],
    out: Path,
    dist: Distributed,
    resume: dict[str, Any] | None,
    header: dict[str, Any] | None = None,
    log: TextIO | None = None,
) -> list[dict[str, Any]]:
    """What both trainers share around `run_loop`: the schedule (`schedule`), the checkpoint
    header (config, run id, the sessions' digests, and `header`'s extra entries), the run
    folder's provenance files on a new run (rank 0), and leaving the process group at the
    end."""
    log = sys.stderr if log is None else log  # the stderr of now, not of import time
    from inference.train.run import new_run_id, session_digest, write_provenance

    try:
        scheduler = schedule(optimizer, config, steps_per_epoch(len(train), config, dist))
        data = [session_digest(s.path) for s in sessions]
        full_header = {
            "config": config.as_dict(),
            "data": data,
            "run_id": resume["run_id"] if resume else new_run_id(),
            **(header or {}),
        }
        if dist.is_main and resume is None:
            write_provenance(out, config.as_dict(), data)
        settings = LoopSettings(
            config.epochs,
            config.batch_size,
            config.seed,
            kind,
            config.profile,
            logged=tuple(objective.LOGGED),
            max_steps=config.max_steps,
            schedule_per_step=config.schedule != "step",
        )
        return run_loop(
            objective,
            optimizer,
            scheduler,
            train,
            val,
            settings=settings,
            out=out,
            dist=dist,
            header=full_header,
            resume=resume,
            log=log,
        )
    finally:
        dist.close()


def steps_per_epoch(samples: int, config: Any, dist: Distributed) -> int:
    """Optimiser steps of one epoch on each process (its share of `samples` in batches, at most
    ``config.max_steps``)."""
    per_process = math.ceil(samples / dist.world_size)
    steps = math.ceil(per_process / config.batch_size)
    return steps if config.max_steps is None else min(steps, config.max_steps)


def schedule(
    optimizer: torch.optim.Optimizer, config: Any, steps_per_epoch: int
) -> torch.optim.lr_scheduler.LRScheduler:
    """``config.schedule`` (see `inference.train.config.SCHEDULES`): ``step``, ×0.1 every
    ``lr_step_epochs`` epochs (stepped per epoch); ``cosine``, a linear warm-up from 0 over
    ``warmup_steps`` then a half cosine from the peak ``lr`` to 0 at the run's last step
    (stepped per optimiser step; extending a run with ``--resume --epochs`` stretches the
    rest of the curve)."""
    if getattr(config, "schedule", "step") == "step":
        return torch.optim.lr_scheduler.StepLR(optimizer, config.lr_step_epochs, 0.1)
    total = max(1, config.epochs * steps_per_epoch)
    warmup = min(config.warmup_steps, total - 1)

    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        progress = (step - warmup) / max(1, total - warmup)
        return 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
