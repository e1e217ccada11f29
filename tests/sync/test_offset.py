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
    # The jackknife's uncertainty is the chunk-to-chunk spread: it cannot see an error common
    # to the whole run, so the error is bounded by itself. Over 16 runs (alone, beside 2-3 busy
    # processes, and in the suite) it averaged -0.1 ms with an RMS of 2.1 ms, at most 5.0 ms
    # (in the suite, where a 4 ms bound failed); 8 ms is ~4 of those RMS, still a fifth of a
    # frame period (40 ms): a frame slip or a sign error costs 40 ms or more.
    assert abs(result["error_ms"]) < 8.0 and 0 < result["uncertainty_ms"] < 10.0, result
    assert 49.0 < result["true_offset_ms"] < 65.0
    assert (tmp_path / "sim.png").is_file()
