"""Simulated calibration sessions, rendered once per test run (rendering dominates the cost)."""

from __future__ import annotations

from pathlib import Path

import pytest

from capture.calibration.commands import StereoOutcome, save_sim_folder, stereo_from_pairs
from capture.calibration.sim import SimSession, simulate
from capture.calibration.targets import EXAMPLE_DIR, BoardConfig, load_board

CHECKERBOARD = EXAMPLE_DIR / "checkerboard_9x6_1.5mm.toml"
CHARUCO = EXAMPLE_DIR / "charuco_8x6_2mm.toml"


@pytest.fixture(scope="session")
def board() -> BoardConfig:
    return load_board(CHECKERBOARD)


@pytest.fixture(scope="session")
def session(board: BoardConfig) -> SimSession:
    """30 calibration pairs and 8 held-out pairs, with tracker poses (Aurora noise)."""
    return simulate(board, n_views=30, n_heldout=8, seed=0)


@pytest.fixture(scope="session")
def outcome(session: SimSession, board: BoardConfig) -> StereoOutcome:
    return stereo_from_pairs(session.pairs, board, heldout=session.heldout)


@pytest.fixture(scope="session")
def sim_folder(session: SimSession, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The session as a lab brings it: image pairs, frames.csv and tracker.csv."""
    folder = tmp_path_factory.mktemp("views")
    save_sim_folder(folder, session)
    return folder
