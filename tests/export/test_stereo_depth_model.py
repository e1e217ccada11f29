"""A stereo depth model (`--stereo-input`): exported with the left and right images as one
6-channel input and ``camera.eyes`` 2, equal to torch, and taken by the runtime from its
metadata: `FrameNets` feeds it both eyes and refuses a frame without the right one, and the
fusion source asks the reader for every frame's right image."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from inference.errors import InferenceUsageError
from inference.export.onnx_export import export_checkpoint
from inference.export.parity import synthetic_frames
from inference.fusion.sources import Context, NetworkDepth
from inference.runtime.contract import decode_metadata
from inference.runtime.frame_nets import FrameNets
from inference.runtime.inputs import image_batch, pair_batch
from inference.runtime.models import load_net
from inference.train.checkpoint import load_depth_pose
from inference.train.depth_pose import DepthPoseConfig
from tests.export.conftest import BASELINE_MM, K, save_depth_pose


@pytest.fixture(scope="module")
def stereo_models(tmp_path_factory) -> tuple[Path, Path, Path]:
    """(checkpoint, depth model, pose model) of a fresh realtime run with the stereo net."""
    root = tmp_path_factory.mktemp("stereo")
    save_depth_pose(root / "st.pt", DepthPoseConfig(stereo_input=True), 4)
    written = {w.kind: w for w in export_checkpoint(root / "st.pt", root / "st.onnx")}
    assert written["depth"].figures["depth_mm_max_abs"] <= 0.01
    return root / "st.pt", written["depth"].path, written["pose"].path


def test_the_stereo_model_takes_both_eyes_and_says_so(stereo_models) -> None:
    _, depth_path, _ = stereo_models
    model = onnx.load(str(depth_path))
    (graph_input,) = model.graph.input
    dims = [d.dim_param or d.dim_value for d in graph_input.type.tensor_type.shape.dim]
    assert (graph_input.name, dims) == ("images", ["N", 6, 256, 256])
    info = decode_metadata({p.key: p.value for p in model.metadata_props})
    assert info["camera"]["eyes"] == 2
    assert info["input"]["name"] == "images" and "right" in info["input"]["description"]
    net = load_net(depth_path, "depth", threads=1)
    assert net.eyes == 2


def test_frame_nets_feed_a_stereo_model_both_eyes(exported, stereo_models) -> None:
    ckpt, depth_path, pose_path = stereo_models
    # the net's depth as torch gives it: without the runtime's stereo refinement around it
    nets = FrameNets.load(depth_path, exported.seg, pose_path, threads=1, K=K,
                          baseline_mm=BASELINE_MM, refine_depth=False)  # fmt: skip
    assert nets.depth_eyes == 2
    frames = synthetic_frames(2, seed=7)
    left, right = frames.frames_t[0], frames.right_t[0]
    with pytest.raises(InferenceUsageError, match="needs the right image too"):
        nets(left)
    got = nets(left, right).depth_mm
    _, depth_net, _ = load_depth_pose(ckpt)
    assert depth_net.eyes == 2
    with torch.no_grad():
        x = torch.from_numpy(pair_batch(image_batch(left), image_batch(right)))
        want = depth_net(x)[0][0, 0].numpy()
    valid = got > 0
    assert valid.mean() > 0.9
    np.testing.assert_allclose(got[valid], want[valid], atol=0.01)
    other_right = nets(left, frames.right_t[1]).depth_mm  # the right eye is read
    assert np.abs(other_right - got)[valid].max() > 1e-4  # one session: bit-stable otherwise
    assert NetworkDepth(Context(nets=nets)).needs_right
    mono = FrameNets.load(exported.depth, exported.seg, exported.pose, threads=1,
                          refine_depth=False)  # fmt: skip
    assert mono.depth_eyes == 1 and not NetworkDepth(Context(nets=mono)).needs_right
    np.testing.assert_array_equal(mono(left).depth_mm, mono(left, right).depth_mm)
    # with the stereo refinement (the default), a mono model's run reads the right eye too
    refined = FrameNets.load(exported.depth, exported.seg, exported.pose, threads=1)
    assert NetworkDepth(Context(nets=refined)).needs_right
