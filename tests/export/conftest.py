"""Tiny realtime checkpoints, built from freshly initialised nets with non-trivial BatchNorm
statistics (so that folding them at export is exercised), and their exported models (once per
test run: ~3 s)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from inference.train.checkpoint import save_checkpoint
from inference.train.depth_pose import DepthPoseConfig, build_nets
from inference.train.seg import SegConfig, build_seg_net

# One intra-op thread: the machine's two cores are shared with other work.
torch.set_num_threads(1)

K = np.array([[122.1, 0.0, 129.4], [0.0, 122.1, 128.1], [0.0, 0.0, 1.0]])
BASELINE_MM = 1.52
RUN_ID = "0123456789ab"
DATA = [{"path": "/data/p1", "name": "p1", "sha256": "ab" * 32}]


def randomise_batch_norm(net: nn.Module, seed: int) -> nn.Module:
    generator = torch.Generator().manual_seed(seed)
    for m in net.modules():
        if isinstance(m, nn.BatchNorm2d):
            n = m.num_features
            m.running_mean.copy_(torch.rand(n, generator=generator) - 0.5)
            m.running_var.copy_(0.5 + 1.5 * torch.rand(n, generator=generator))
            m.weight.data.copy_(0.5 + torch.rand(n, generator=generator))
            m.bias.data.copy_(0.4 * torch.rand(n, generator=generator) - 0.2)
    return net


def checkpoint_state(kind: str, config: dict, models: dict[str, nn.Module]) -> dict:
    return {
        "kind": kind,
        "profile": "realtime",
        "config": config,
        "run_id": RUN_ID,
        "epoch": 1,
        "step": 2,
        "models": {name: net.state_dict() for name, net in models.items()},
        "optimizer": {},
        "scheduler": {},
        "rng": torch.get_rng_state(),
        "history": [],
        "data": DATA,
    }


@dataclass(frozen=True)
class Exported:
    depth_pose_ckpt: Path
    seg_ckpt: Path
    depth: Path
    pose: Path
    seg: Path
    figures: dict[str, dict[str, float]]


def save_depth_pose(path: Path, config: DepthPoseConfig, seed: int) -> Path:
    """A depth-pose checkpoint at `path` of fresh nets of `config` for the rig `K`."""
    torch.manual_seed(seed)
    depth, pose = build_nets(config, focal_px=float(K[0, 0]), baseline_mm=BASELINE_MM)
    state = checkpoint_state(
        "depth-pose",
        config.as_dict(),
        {
            "depth": randomise_batch_norm(depth, seed + 1),
            "pose": randomise_batch_norm(pose, seed + 2),
        },
    )
    state["rectified"] = {"K": K.tolist(), "baseline_mm": BASELINE_MM, "metric": True}
    save_checkpoint(path, state)
    return path


@pytest.fixture(scope="session")
def checkpoints(tmp_path_factory) -> tuple[Path, Path]:
    """(depth-pose checkpoint, seg checkpoint) of the realtime profile."""
    root = tmp_path_factory.mktemp("checkpoints")
    save_depth_pose(root / "dp.pt", DepthPoseConfig(), 0)
    seg = randomise_batch_norm(build_seg_net("realtime"), 3)
    save_checkpoint(root / "seg.pt", checkpoint_state("seg", SegConfig().as_dict(), {"seg": seg}))
    return root / "dp.pt", root / "seg.pt"


@pytest.fixture(scope="session")
def exported(checkpoints, tmp_path_factory) -> Exported:
    """Both checkpoints exported with the default options."""
    from inference.export.onnx_export import export_checkpoint

    out = tmp_path_factory.mktemp("models")
    dp, seg = checkpoints
    written = export_checkpoint(dp, out / "m.onnx") + export_checkpoint(seg, out / "m_seg.onnx")
    paths = {w.kind: w.path for w in written}
    return Exported(
        dp, seg, paths["depth"], paths["pose"], paths["seg"],
        {w.kind: dict(w.figures) for w in written},
    )  # fmt: skip
