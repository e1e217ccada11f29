"""One process or many: ``torchrun --nproc_per_node N arthromap train ...`` sets the
environment (RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR/PORT) that `Distributed.from_env`
reads. The backend is NCCL on CUDA devices, gloo on the CPU. Logs, progress bars and checkpoints
come from rank 0 only."""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

from inference.errors import InferenceUsageError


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
    def from_env(cls, device: str = "auto") -> Distributed:
        """Join the process group when launched by torchrun; `device` "cpu", "cuda" (the local
        rank's GPU) or "auto" (CUDA when torch sees a GPU, else the CPU)."""
        world = int(os.environ.get("WORLD_SIZE", "1"))
        rank = int(os.environ.get("RANK", "0"))
        local = int(os.environ.get("LOCAL_RANK", "0"))
        if device == "cuda" and not torch.cuda.is_available():
            raise InferenceUsageError("--device cuda: torch sees no CUDA GPU on this machine")
        name = device if device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu")
        dev = torch.device(f"cuda:{local}") if name == "cuda" else torch.device(name)
        if dev.type == "cuda":
            torch.cuda.set_device(dev)
        if world > 1 and not dist.is_initialized():
            dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
        return cls(rank, world, dev)

    def all_mean(
        self, sums: dict[str, tuple[float, int]], keys: tuple[str, ...]
    ) -> dict[str, float]:
        """Each of `keys`' mean over every process's (sum, count) in `sums`: a process that
        has not logged a key (no truth in its share, or only non-finite values) adds nothing
        to it, and a key no process logged is left out. Every process reduces the same fixed
        `keys`, in the same order, so the collective always matches."""
        unknown = sorted(set(sums) - set(keys))
        if unknown:
            raise InferenceUsageError(f"logged keys {unknown} are not among the objective's {keys}")
        table = [[*sums.get(k, (0.0, 0))] for k in keys]
        t = torch.tensor(table, dtype=torch.float64, device=self.device).reshape(-1, 2)
        if self.active:
            dist.all_reduce(t)
        return {k: float(s / n) for k, (s, n) in zip(keys, t.tolist(), strict=True) if n > 0}

    def barrier(self) -> None:
        if self.active:
            dist.barrier()

    def close(self) -> None:
        if self.active and dist.is_initialized():
            dist.destroy_process_group()
