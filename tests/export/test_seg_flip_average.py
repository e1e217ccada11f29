"""A seg model exported with ``--seg-flip-average``: its probabilities are the mean over the
image and its mirror image, so that they mirror with the image (with ``--seg-flip-vertical``
also over their upside-down images, so that they turn with it too); the ONNX model gives what
torch gives, says so in its metadata, and the options are refused for a depth-pose checkpoint
(and the vertical one without the mirror average)."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
import torch

from arthromap.cli import main
from inference.export.onnx_export import export_checkpoint
from inference.export.parity import TOLERANCES, graph_input, synthetic_frames
from inference.nets.segnet import class_probabilities
from inference.runtime.models import load_net
from inference.train.seg import build_seg_net
from tests.export.conftest import randomise_batch_norm


def mirrored(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(x[..., ::-1])


def test_flip_averaged_probabilities_mirror_with_the_image() -> None:
    torch.manual_seed(0)
    net = randomise_batch_norm(build_seg_net("realtime"), 5).eval()
    rgb = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        averaged = class_probabilities(net, rgb, flip_average=True)
        of_mirror = class_probabilities(net, torch.flip(rgb, dims=(3,)), flip_average=True)
        direct = torch.softmax(net(rgb), dim=1)
        mirror = torch.flip(torch.softmax(net(torch.flip(rgb, dims=(3,))), dim=1), dims=(3,))
        plain = class_probabilities(net, rgb)
    torch.testing.assert_close(averaged, (direct + mirror) / 2, atol=1e-6, rtol=0)
    torch.testing.assert_close(of_mirror, torch.flip(averaged, dims=(3,)), atol=1e-6, rtol=0)
    torch.testing.assert_close(plain, direct, atol=1e-6, rtol=0)
    assert (averaged - plain).abs().max() > 1e-3  # the mirror image's pass counts
    assert torch.allclose(averaged.sum(dim=1), torch.ones(2, 64, 64), atol=1e-6)


def test_four_flips_average_every_mirror_image_and_turn_with_the_image() -> None:
    torch.manual_seed(1)
    net = randomise_batch_norm(build_seg_net("realtime"), 5).eval()
    rgb = torch.rand(2, 3, 64, 64)
    with torch.no_grad():
        four = class_probabilities(net, rgb, flip_average=True, flip_vertical=True)
        upside_down = class_probabilities(
            net, torch.flip(rgb, dims=(2,)), flip_average=True, flip_vertical=True
        )
        each = [
            torch.flip(torch.softmax(net(torch.flip(rgb, dims=d) if d else rgb), dim=1), dims=d)
            if d
            else torch.softmax(net(rgb), dim=1)
            for d in ((), (3,), (2,), (2, 3))
        ]
        two = class_probabilities(net, rgb, flip_average=True)
    torch.testing.assert_close(four, sum(each) / 4, atol=1e-6, rtol=0)
    torch.testing.assert_close(upside_down, torch.flip(four, dims=(2,)), atol=1e-6, rtol=0)
    assert (four - two).abs().max() > 1e-3  # the upside-down passes count
    with pytest.raises(ValueError, match="needs flip_average"):
        class_probabilities(net, rgb, flip_vertical=True)


def test_the_flip_averaged_model_runs_as_torch_and_says_so(checkpoints, exported, tmp_path):
    _, seg_ckpt = checkpoints
    (written,) = export_checkpoint(seg_ckpt, tmp_path / "flip.onnx", seg_flip_average=True)
    assert written.figures["label_agreement"] >= TOLERANCES.label_agreement
    assert written.figures["probs_max_abs"] < 1e-4
    values = {p.key: json.loads(p.value) for p in onnx.load(str(written.path)).metadata_props}
    assert values["flip_average"] is True
    probs = next(o for o in values["outputs"] if o["name"] == "probs")
    assert "mirror image" in probs["description"]
    flip, plain = load_net(written.path, "seg", threads=1), load_net(exported.seg, "seg", threads=1)
    assert plain.info["flip_average"] is False
    x = graph_input("seg", synthetic_frames(2, seed=3), 1)
    out, out_of_mirror = flip.run(x), flip.run(mirrored(x))
    np.testing.assert_allclose(out_of_mirror["probs"], mirrored(out["probs"]), atol=1e-5)
    agreement = np.mean(out_of_mirror["labels"] == mirrored(out["labels"]))
    assert agreement >= 0.999
    assert np.abs(out["probs"] - plain.run(x)["probs"]).max() > 1e-3


def test_the_four_flip_model_runs_as_torch_and_says_so(checkpoints, tmp_path):
    _, seg_ckpt = checkpoints
    (written,) = export_checkpoint(
        seg_ckpt, tmp_path / "four.onnx", seg_flip_average=True, seg_flip_vertical=True
    )
    assert written.figures["label_agreement"] >= TOLERANCES.label_agreement
    assert written.figures["probs_max_abs"] < 1e-4
    values = {p.key: json.loads(p.value) for p in onnx.load(str(written.path)).metadata_props}
    assert values["flip_average"] is True and values["flip_vertical"] is True
    probs = next(o for o in values["outputs"] if o["name"] == "probs")
    assert "upside-down" in probs["description"]
    four = load_net(written.path, "seg", threads=1)
    x = graph_input("seg", synthetic_frames(2, seed=3), 1)
    out, of_upside_down = four.run(x), four.run(np.ascontiguousarray(x[..., ::-1, :]))
    np.testing.assert_allclose(of_upside_down["probs"], out["probs"][..., ::-1, :], atol=1e-5)


def test_flip_averaging_is_refused_for_a_depth_pose_checkpoint(checkpoints, tmp_path, capsys):
    dp, _ = checkpoints
    code = main(["export", str(dp), "--out", str(tmp_path / "m.onnx"), "--seg-flip-average"])
    err = capsys.readouterr().err
    assert code == 1 and "--seg-flip-average is for a seg checkpoint, not a depth-pose" in err
    _, seg = checkpoints
    code = main(["export", str(seg), "--out", str(tmp_path / "m.onnx"), "--seg-flip-vertical"])
    err = capsys.readouterr().err
    assert code == 1 and "give --seg-flip-average with it" in err
    assert list(tmp_path.iterdir()) == []
