"""The stereo depth net (`train depth-pose --stereo-input`): its correlation layer finds a known
shift, it reads the right eye, it can begin as a trained mono net, a run started from a mono run
trains, evaluates and exports it, and what it cannot be is refused before training."""

from __future__ import annotations

import json

import pytest
import torch

from arthromap.cli import main
from inference.nets.profiles import build_depth_net
from inference.nets.stereo_encoder import correlation
from inference.runtime.models import load_net
from inference.train.checkpoint import load_depth_pose
from tests.inference.test_train import refused_before_training, train


def test_the_correlation_peaks_at_the_shift_between_the_eyes():
    generator = torch.Generator().manual_seed(0)
    right = torch.randn(2, 64, 12, 40, generator=generator)  # 64 channels: a clear peak
    for shift in (0, 3, 9):
        left = torch.zeros_like(right)  # a point at x in the right eye is at x + shift in the left
        left[..., shift:] = right[..., : right.shape[-1] - shift]
        volume = correlation(left, right, 12)
        assert volume.shape == (2, 12, 12, 40)
        peak = volume[..., 12:].argmax(1)  # columns that see every step
        assert bool((peak == shift).all()), shift


def test_the_stereo_net_sees_the_right_eye_and_the_mono_net_does_not_take_it():
    torch.manual_seed(0)
    net = build_depth_net("realtime", focal_px=122.1, baseline_mm=1.52, eyes=2).eval()
    left = torch.rand(1, 3, 256, 256)
    with torch.no_grad():
        same = net(torch.cat([left, left], 1))[0]
        shifted = net(torch.cat([left, torch.roll(left, -6, dims=3)], 1))[0]
    assert float((same - shifted).abs().max()) > 0
    mono = build_depth_net("realtime", focal_px=122.1, baseline_mm=1.52)
    assert mono.eyes == 1
    with pytest.raises(RuntimeError):
        mono(torch.cat([left, left], 1))
    with pytest.raises(ValueError, match="realtime profile's encoder"):
        build_depth_net("paper", focal_px=122.1, baseline_mm=1.52, eyes=2)


def test_a_stereo_net_started_from_a_mono_one_begins_as_it():
    from tests.export.conftest import randomise_batch_norm

    torch.manual_seed(1)
    mono = randomise_batch_norm(build_depth_net("realtime", focal_px=122.1, baseline_mm=1.52), 2)
    stereo = build_depth_net("realtime", focal_px=122.1, baseline_mm=1.52, eyes=2)
    stereo.start_from_mono(mono.eval())
    stereo.eval()
    left = torch.rand(2, 3, 256, 256)
    with torch.no_grad():
        want = mono(left)[0]
        for right in (left, torch.rand(2, 3, 256, 256)):  # the volume is weighted 0 at first
            torch.testing.assert_close(stereo(torch.cat([left, right], 1))[0], want)
    with pytest.raises(ValueError, match="starts from a mono one"):
        mono.start_from_mono(mono)
    other = build_depth_net("realtime", focal_px=150.0, baseline_mm=1.52)
    with pytest.raises(ValueError, match="another camera"):
        stereo.start_from_mono(other)


def test_a_stereo_run_from_a_mono_run_trains_evaluates_and_exports(
    printed_sessions, trained_runs, tmp_path, capsys
):
    init = trained_runs[0] / "checkpoint.pt"
    out = tmp_path / "run"
    assert train(printed_sessions, out, "--stereo-input", "--init", str(init),
                 "--depth-truth", "1") == 0  # fmt: skip
    state, depth_net, _ = load_depth_pose(out / "checkpoint.pt")
    assert state["config"]["stereo_input"] and depth_net.eyes == 2
    _, mono, _ = load_depth_pose(init)  # two steps from the mono net's decoder
    torch.testing.assert_close(depth_net.decoder.heads["1"][1].weight,
                               mono.decoder.heads["1"][1].weight, atol=0.05, rtol=0)  # fmt: skip
    val = state["history"][-1]["val"]
    assert 0 < val["depth_abs_rel"] < 10 and "depth_truth" in state["history"][-1]["train"]
    figures = tmp_path / "eval"
    evaluate = ["evaluate", "--data", str(printed_sessions[1]), "--chunk", "4"]
    assert main([*evaluate, "--depth-pose", str(out / "checkpoint.pt"), "--out", str(figures)]) == 0
    scored = json.loads((figures / "figures.json").read_text())["sessions"][0]["depth"]
    assert scored["frames"] > 0 and 0 < scored["abs_rel"] < 10
    model = tmp_path / "st.onnx"
    assert main(["export", str(out / "checkpoint.pt"), "--out", str(model),
                 "--parity-session", str(printed_sessions[1])]) == 0  # fmt: skip
    assert load_net(tmp_path / "st_depth.onnx", "depth", threads=1).eyes == 2
    mono_run = tmp_path / "mono"  # a mono run cannot start from the stereo one
    assert train(printed_sessions, mono_run, "--init", str(out / "checkpoint.pt")) == 2
    assert (
        "its depth net sees 2 eye(s), this run's 1; add --stereo-input" in capsys.readouterr().err
    )
    assert not mono_run.exists()


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        (["--stereo-input", "--mono"], "--stereo-input must be off for --mono"),
        (["--pose-only", "--init", "{init}", "--stereo-input"],
         "its depth net sees 1 eye(s), this run's 2; drop --stereo-input (the pose stage keeps"),
    ],
)  # fmt: skip
def test_what_the_stereo_net_cannot_be_is_refused(
    extra, match, printed_sessions, trained_runs, tmp_path, capsys
):
    refused_before_training(extra, match, printed_sessions, trained_runs, tmp_path, capsys)
