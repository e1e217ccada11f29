"""`arthromap sync check --sim`: registered, and (slow) runs the rig end to end."""

from __future__ import annotations

import json

import pytest

from arthromap.cli import build_parser


def test_sync_check_is_registered() -> None:
    args = build_parser().parse_args(["sync", "check", "--sim", "--seconds", "2"])
    assert args.seconds == 2.0 and args.sim and callable(args.handler)


def test_sync_check_takes_a_plot() -> None:
    args = build_parser().parse_args(["sync", "check", "--sim", "--plot", "d.png"])
    assert args.plot == "d.png"


@pytest.mark.slow
def test_sync_check_prints_the_figures(tmp_path, capsys: pytest.CaptureFixture) -> None:
    plot = tmp_path / "check.png"
    args = build_parser().parse_args(["sync", "check", "--sim", "--seconds", "3",
                                      "--plot", str(plot)])  # fmt: skip
    assert args.handler(args) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["frames"] > 40 and result["tracker_samples"] > 60
    # Pairing depends on the tracker keeping 40 Hz, which a loaded 2-core machine can break
    # (every refusal is counted with its reason); accuracy of what pairs does not.
    assert result["paired_fraction"] > 0.5
    assert result["pose_err_mm_rms"] < 0.5
    for device in ("camera", "tracker"):
        assert result[f"{device}_ts_err_ms_rms"] >= abs(result[f"{device}_ts_bias_ms"])
    assert result["offset_ms_used"] == result["offset_ms_nominal"] == -15.0
    assert result["offset_err_ms"] == pytest.approx(
        result["offset_ms_found"] - result["offset_ms_effective"], abs=2e-4
    )
    report = result["report"]
    assert report["emitted"] == result["frames"]
    assert report["tracker"]["device_rate_hz"] == pytest.approx(40.0, rel=0.01)
    assert report["camera"]["device_rate_hz"] == pytest.approx(25.0, rel=0.01)
    assert result["plot"] == str(plot) and plot.stat().st_size > 10_000
