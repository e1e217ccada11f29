"""`sync offset --sim`: the camera↔tracker offset from images of the simulated rig through the
real driver (with a cheap plane renderer). A recorded session's offset is capture's: its
reading is tested in tests/capture/test_session_offset.py."""

from __future__ import annotations

from pathlib import Path

import pytest

from sync.sim_runs import offset_sim
from tests.sync.plane import SWEEP, PlaneRenderer


@pytest.mark.slow
def test_offset_sim_through_the_real_driver(tmp_path: Path) -> None:
    """The rig (camera as fast as possible, the Aurora sim on a pty read by the real driver,
    its Aurora-like noise on) with a plane renderer: the image-based estimate is near truth."""
    renderer = PlaneRenderer(SWEEP.pose_at(0.0))
    result = offset_sim(10.0, 50.0, renderer=renderer, trajectory=SWEEP,
                        plot=str(tmp_path / "sim.png"))  # fmt: skip
    assert result["frames"] == 250 and result["tracker_samples"] > 300
    error = abs(result["error_ms"])
    assert error < 4.0 and error < 3 * result["uncertainty_ms"] + 0.3, result
    assert 49.0 < result["true_offset_ms"] < 65.0
    assert (tmp_path / "sim.png").is_file()
