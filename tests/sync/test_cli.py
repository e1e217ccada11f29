"""`arthromap sync check --sim`: registered, and (slow) runs the rig end to end."""

from __future__ import annotations

import pytest

from arthromap.cli import build_parser
from sync.check import check_sim


def test_sync_check_is_registered() -> None:
    args = build_parser().parse_args(["sync", "check", "--sim", "--seconds", "2"])
    assert args.seconds == 2.0 and args.sim and callable(args.handler)


@pytest.mark.slow
def test_check_sim_figures() -> None:
    result = check_sim(3.0)
    assert result["frames"] > 40 and result["tracker_samples"] > 60
    assert result["paired_fraction"] > 0.8
    assert result["pose_err_mm_rms"] < 0.5
