"""`arthromap sync check --sim`: registered, and (slow) runs the rig end to end."""

from __future__ import annotations

import pytest

from arthromap.cli import build_parser
from sync.check import check_sim


def test_sync_check_is_registered() -> None:
    args = build_parser().parse_args(["sync", "check", "--sim", "--seconds", "2"])
    assert args.seconds == 2.0 and args.sim and callable(args.handler)


def test_sync_check_takes_a_plot() -> None:
    args = build_parser().parse_args(["sync", "check", "--sim", "--plot", "d.png"])
    assert args.plot == "d.png"


@pytest.mark.slow
def test_check_sim_figures(tmp_path) -> None:
    result = check_sim(3.0, plot=str(tmp_path / "check.png"))
    assert result["frames"] > 40 and result["tracker_samples"] > 60
    # Pairing depends on the tracker keeping 40 Hz, which a loaded 2-core machine can break
    # (every refusal is counted with its reason); accuracy of what pairs does not.
    assert result["paired_fraction"] > 0.5
    assert result["pose_err_mm_rms"] < 0.5
    report = result["report"]
    assert report["emitted"] == result["frames"]
    assert report["tracker"]["device_rate_hz"] == pytest.approx(40.0, rel=0.01)
    assert report["camera"]["device_rate_hz"] == pytest.approx(25.0, rel=0.01)
    assert (tmp_path / "check.png").stat().st_size > 10_000
