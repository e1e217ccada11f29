"""Small simulated sessions recorded once per test run (real renderer, ~0.3 s a stereo pair)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from capture.calib_files import write_rig_truth
from capture.session import RecorderConfig
from capture.sim_record import record_simulated, sim_rig_config
from hw.sim.rig import SimulatedRig

FRAMES_S = 0.6  # 15 frames a session

# One intra-op thread: the nets here are tiny, and two threads thrash when the cores are busy
# (a step measured 5× slower with 2 threads than with 1 at load 9 on 2 cores).
torch.set_num_threads(1)


def record(root: Path, name: str, look: str, seed: int, view: int) -> Path:
    calib = root / "calib"
    if not calib.exists():
        write_rig_truth(calib, SimulatedRig().truth)
    config = sim_rig_config(
        FRAMES_S,
        look=look,
        seed=seed,
        motion="sweep",
        view=view,
        speed_mm_s=15.0,
        drop_probability=0.0,
    )
    record_simulated(
        root / name,
        calib,
        rig_config=config,
        recorder_config=RecorderConfig(durable=False),
        status=None,
    )
    return root / name


@pytest.fixture(scope="session")
def printed_sessions(tmp_path_factory) -> list[Path]:
    root = tmp_path_factory.mktemp("printed")
    return [record(root, "p0", "printed", 1, 0), record(root, "p1", "printed", 2, 1)]


@pytest.fixture(scope="session")
def cadaver_sessions(tmp_path_factory) -> list[Path]:
    root = tmp_path_factory.mktemp("cadaver")
    return [record(root, "c0", "cadaver", 3, 0), record(root, "c1", "cadaver", 4, 2)]


TINY_RUN = ["--epochs", "1", "--batch-size", "2", "--max-steps", "2"]


@pytest.fixture(scope="session")
def trained_runs(printed_sessions, cadaver_sessions, tmp_path_factory) -> tuple[Path, Path]:
    """(depth-pose run folder, seg run folder), each trained for two steps."""
    from arthromap.cli import main

    root = tmp_path_factory.mktemp("runs")
    dp = [
        "train",
        "depth-pose",
        "--data",
        *map(str, printed_sessions),
        "--out",
        str(root / "dp"),
        "--val-sessions",
        "p1",
        *TINY_RUN,
    ]
    seg = [
        "train",
        "seg",
        "--data",
        *map(str, cadaver_sessions),
        "--out",
        str(root / "seg"),
        "--val-sessions",
        "c1",
        *TINY_RUN,
    ]
    assert main(dp) == 0 and main(seg) == 0
    return root / "dp", root / "seg"
