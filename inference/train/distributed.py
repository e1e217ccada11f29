"""One process or many: ``torchrun --nproc_per_node N arthromap train ...`` sets the
environment (RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR/PORT) that `Distributed.from_env`
reads. The backend is NCCL on CUDA devices, gloo on the CPU. Logs, progress bars and checkpoints
come from rank 0 only."""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class Distributed:
    rank: int
    world_size: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world_size > 1

    @classmethod
    def from_env(cls, device: str | None = None) -> Distributed:
        """Join the process group when launched by torchrun; `device` ("cpu", "cuda") defaults
        to CUDA when available (the local rank's GPU)."""
        world = int(os.environ.get("WORLD_SIZE", "1"))
        rank = int(os.environ.get("RANK", "0"))
        local = int(os.environ.get("LOCAL_RANK", "0"))
        name = device or ("cuda" if torch.cuda.is_available() else "cpu")
        dev = torch.device(f"cuda:{local}") if name == "cuda" else torch.device(name)
        if dev.type == "cuda":
            torch.cuda.set_device(dev)
        if world > 1 and not dist.is_initialized():
            dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
        return cls(rank, world, dev)

    def all_mean(self, values: dict[str, float]) -> dict[str, float]:
        """Averages of per-rank figures (identity on one process)."""
        if not self.active or not values:
            return values
        keys = sorted(values)
        t = torch.tensor([values[k] for k in keys], dtype=torch.float64, device=self.device)
        dist.all_reduce(t)
        return {k: float(v) / self.world_size for k, v in zip(keys, t.tolist(), strict=True)}

    def barrier(self) -> None:
        if self.active:
            dist.barrier()

    def close(self) -> None:
        if self.active and dist.is_initialized():
            dist.destroy_process_group()
