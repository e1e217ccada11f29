"""`arthromap export` on the checkpoints `arthromap train` writes, and the runtime on what it
exports: the models load against the sessions' own rig, and one frame through `FrameNets` gives
the depth, labels and motion of the torch nets of the same checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from arthromap.cli import main
from capture.calib_files import RemapRectifier
from capture.dataset import Session, StereoPairDataset
from inference.runtime.frame_nets import FrameNets
from inference.train.checkpoint import load_depth_pose, load_seg
from inference.train.data import to_tensor


@pytest.fixture(scope="module")
def exported(trained_runs, tmp_path_factory):
    dp_run, seg_run = trained_runs
    out = tmp_path_factory.mktemp("exported")
    assert main(["export", str(dp_run / "best.pt"), "--out", str(out / "m.onnx")]) == 0
    assert main(["export", str(seg_run / "best.pt"), "--out", str(out / "m_seg.onnx")]) == 0
    return out, dp_run / "best.pt", seg_run / "best.pt"


def test_trained_checkpoints_export_and_run_as_torch_runs_them(exported, printed_sessions):
    out, dp_checkpoint, seg_checkpoint = exported
    assert sorted(p.name for p in out.iterdir()) == ["m_depth.onnx", "m_pose.onnx", "m_seg.onnx"]
    session = Session(printed_sessions[0])
    rectifier = RemapRectifier(session.calibration())
    # the net's motion as torch gives it, so without the runtime's photometric refinement
    nets = FrameNets.load(out / "m_depth.onnx", out / "m_seg.onnx", out / "m_pose.onnx",
                          threads=1, K=rectifier.K, baseline_mm=rectifier.baseline_mm,
                          refine_pose=False)  # fmt: skip
    sample = StereoPairDataset([session], stride=nets.pose_stride_frames)[0]
    rgb_t = np.ascontiguousarray(sample.left_t[..., ::-1])
    rgb_t1 = np.ascontiguousarray(sample.left_t1[..., ::-1])
    first, second = nets(rgb_t), nets(rgb_t1)
    assert first.T_prev_cur is None and set(second.net_ms) == {"depth", "seg", "pose"}
    _, depth_net, pose_net = load_depth_pose(dp_checkpoint)
    _, seg_net = load_seg(seg_checkpoint)
    with torch.no_grad():
        x_t, x_t1 = to_tensor(rgb_t)[None], to_tensor(rgb_t1)[None]
        depth = depth_net(x_t)[0][0, 0].numpy()
        labels = seg_net(x_t).argmax(1)[0].numpy()
        _, T = pose_net(x_t, x_t1)
    valid = first.depth_mm > 0
    assert valid.mean() > 0.99
    np.testing.assert_allclose(first.depth_mm[valid], depth[valid], atol=0.01)
    assert (first.labels == labels).mean() >= 0.999
    np.testing.assert_allclose(second.T_prev_cur, T[0].numpy(), atol=1e-4)
