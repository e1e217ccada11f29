"""`inference.runtime`: models checked on load (each refusal names the file) and `FrameNets`, one
call per frame, against the torch nets."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from onnx import TensorProto, helper

from inference.errors import InferenceUsageError
from inference.export.parity import synthetic_frames
from inference.runtime.errors import CalibrationMismatchError, ModelError
from inference.runtime.frame_nets import FrameNets
from inference.runtime.inputs import image_batch
from inference.runtime.models import OnnxNet, check_rig, load_net
from inference.runtime.sessions import session_options
from inference.train.checkpoint import load_depth_pose
from tests.export.conftest import BASELINE_MM, K


def test_sessions_use_the_threads_given_and_do_not_spin() -> None:
    options = session_options(2)
    assert (options.intra_op_num_threads, options.inter_op_num_threads) == (2, 1)
    assert options.get_session_config_entry("session.intra_op.allow_spinning") == "0"
    assert options.graph_optimization_level.name == "ORT_ENABLE_ALL"
    with pytest.raises(ValueError, match="threads must be >= 1"):
        session_options(0)


def test_a_model_says_which_provider_runs_it(exported) -> None:
    net = load_net(exported.depth, "depth", threads=1)
    assert net.provider == net.session.get_providers()[0]
    assert net.provider in ("CUDAExecutionProvider", "CPUExecutionProvider")


def test_refuses_a_missing_file(tmp_path) -> None:
    with pytest.raises(ModelError, match="no such model file") as caught:
        load_net(tmp_path / "none.onnx", "depth")
    assert str(tmp_path / "none.onnx") in str(caught.value)


@pytest.mark.parametrize(
    "damage",
    [lambda b: b[: len(b) // 2], lambda b: b"", lambda b: b"not a model at all\n"],
    ids=["truncated", "empty", "text"],
)
def test_refuses_a_file_that_is_not_onnx(exported, tmp_path, damage) -> None:
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(damage(exported.depth.read_bytes()))
    with pytest.raises(ModelError, match=r"not an ONNX model|not a valid ONNX model") as caught:
        load_net(bad, "depth", threads=1)
    assert str(bad) in str(caught.value)


def test_refuses_a_seg_model_given_as_depth(exported) -> None:
    with pytest.raises(ModelError, match="a seg model, not a depth model") as caught:
        load_net(exported.seg, "depth", threads=1)
    assert str(exported.seg) in str(caught.value)


def with_metadata(source: Path, target: Path, drop: tuple[str, ...]) -> Path:
    model = onnx.load(str(source))
    kept = [(p.key, p.value) for p in model.metadata_props if p.key not in drop]
    del model.metadata_props[:]
    helper.set_model_props(model, dict(kept))
    onnx.save(model, str(target))
    return target


@pytest.mark.parametrize(
    ("drop", "message"),
    [(("camera",), r"lacks key\(s\) \['camera'\]"), (("net",), "no arthromap metadata")],
)
def test_refuses_missing_metadata(exported, tmp_path, drop, message) -> None:
    bad = with_metadata(exported.depth, tmp_path / "bad.onnx", drop)
    with pytest.raises(ModelError, match=message) as caught:
        load_net(bad, "depth", threads=1)
    assert str(bad) in str(caught.value)


def identity_depth_model(
    path: Path, input_name: str, size: int, batch: str | int, like: Path
) -> Path:
    """A graph with the metadata of the depth model `like` but tensors of its own choosing."""
    shape = [batch, 3, size, size]
    nodes = [
        helper.make_node("ReduceMean", [input_name], ["depth_mm"], axes=[1], keepdims=1),
        helper.make_node("Identity", ["depth_mm"], ["disparity"]),
    ]
    out_shape = [batch, 1, size, size]
    outputs = [
        helper.make_tensor_value_info(n, TensorProto.FLOAT, out_shape)
        for n in ("depth_mm", "disparity")
    ]
    inputs = [helper.make_tensor_value_info(input_name, TensorProto.FLOAT, shape)]
    graph = helper.make_graph(nodes, "fake", inputs, outputs)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    props = {p.key: p.value for p in onnx.load(str(like)).metadata_props}
    helper.set_model_props(model, props)
    onnx.save(model, str(path))
    return path


@pytest.mark.parametrize(
    ("input_name", "size", "batch", "message"),
    [
        ("rgb", 256, "N", "inputs are .*'rgb'"),
        ("image", 128, "N", "inputs are .*128"),
        ("image", 256, 1, r"inputs are \[\('image', 'tensor\(float\)', \(1,"),
    ],
    ids=["name", "size", "fixed batch"],
)
def test_refuses_other_tensors(exported, tmp_path, input_name, size, batch, message) -> None:
    path = identity_depth_model(tmp_path / "fake.onnx", input_name, size, batch, exported.depth)
    with pytest.raises(ModelError, match=message) as caught:
        load_net(path, "depth", threads=1)
    assert str(path) in str(caught.value)


def test_the_contract_accepts_the_fake_with_the_right_tensors(exported, tmp_path) -> None:
    path = identity_depth_model(tmp_path / "fake.onnx", "image", 256, "N", exported.depth)
    assert load_net(path, "depth", threads=1).kind == "depth"


@pytest.mark.parametrize(
    ("scale_K", "scale_baseline", "what"),
    [(1.02, 1.0, "focal length fx"), (1.0, 0.98, "baseline")],
)
def test_refuses_a_depth_model_for_another_rig(exported, scale_K, scale_baseline, what) -> None:
    K_rig = K.copy()
    K_rig[:2, :2] *= scale_K
    with pytest.raises(CalibrationMismatchError, match=what) as caught:
        FrameNets.load(
            exported.depth, exported.seg, exported.pose,
            threads=1, K=K_rig, baseline_mm=BASELINE_MM * scale_baseline,
        )  # fmt: skip
    assert str(exported.depth) in str(caught.value)


def test_accepts_a_rig_within_one_percent(exported) -> None:
    net = load_net(exported.depth, "depth", threads=1)
    check_rig(net, K * 1.005, BASELINE_MM * 0.995)
    with pytest.raises(ValueError, match="only a depth model"):
        check_rig(load_net(exported.pose, "pose", threads=1), K, BASELINE_MM)


def test_frame_nets_refuses_misuse(exported) -> None:
    with pytest.raises(InferenceUsageError, match="both K and baseline_mm"):
        FrameNets.load(exported.depth, exported.seg, exported.pose, K=K)
    depth = load_net(exported.depth, "depth", threads=1)
    seg = load_net(exported.seg, "seg", threads=1)
    with pytest.raises(InferenceUsageError, match="a seg model given as pose"):
        FrameNets(depth, seg, seg)
    nets = FrameNets(depth, seg, load_net(exported.pose, "pose", threads=1))
    with pytest.raises(InferenceUsageError, match=r"uint8 \(256, 256, 3\)"):
        nets(np.zeros((128, 128, 3), np.uint8))


@pytest.fixture(scope="module")
def frame_nets(exported) -> FrameNets:
    """The nets as torch runs them: without the runtime's refinements of depth and pose."""
    return FrameNets.load(exported.depth, exported.seg, exported.pose, threads=1, K=K,
                          baseline_mm=BASELINE_MM, refine_pose=False,
                          refine_depth=False)  # fmt: skip


def test_one_call_per_frame_gives_depth_labels_and_the_pose_from_the_last(
    exported, frame_nets
) -> None:
    frames = synthetic_frames(2, seed=3)
    prev, cur = frames.frames_t[0], frames.frames_t1[0]
    frame_nets.reset()
    first = frame_nets(prev)
    second = frame_nets(cur)
    assert first.T_prev_cur is None and set(first.net_ms) == {"depth", "seg"}
    assert set(second.net_ms) == {"depth", "seg", "pose"}
    assert all(v > 0 for v in second.net_ms.values())
    assert (second.depth_mm.shape, second.depth_mm.dtype) == ((256, 256), np.float32)
    assert (second.labels.shape, second.labels.dtype) == ((256, 256), np.uint8)
    assert (second.probs.shape, second.probs.dtype) == ((5, 256, 256), np.float32)
    assert second.labels.max() < 5
    near, far = frame_nets.depth_range_mm
    valid = second.depth_mm[second.depth_mm > 0]
    assert valid.size > 0 and valid.min() > near and valid.max() < far
    _, depth_net, pose_net = load_depth_pose(exported.depth_pose_ckpt)
    with torch.no_grad():
        _, X = pose_net(torch.from_numpy(image_batch(prev)), torch.from_numpy(image_batch(cur)))
        depth_mm = depth_net(torch.from_numpy(image_batch(cur)))[0][0, 0].numpy()
    assert second.T_prev_cur.dtype == np.float64
    np.testing.assert_allclose(second.T_prev_cur, X[0].double().numpy(), atol=1e-4)
    np.testing.assert_allclose(second.depth_mm, depth_mm, atol=0.01)
    frame_nets.reset()
    assert frame_nets(cur).T_prev_cur is None
    # the stateless calls: a frame alone, and a pair, leave the previous frame as it was
    frame_nets.reset()
    frame_nets(prev)
    alone = frame_nets(frames.frames_t[1], motion=False)
    assert alone.T_prev_cur is None and set(alone.net_ms) == {"depth", "seg"}
    T_pair, pair_ms = frame_nets.pair_motion(prev, cur)
    assert set(pair_ms) == {"pose"}
    np.testing.assert_allclose(T_pair, X[0].double().numpy(), atol=1e-4)
    np.testing.assert_allclose(frame_nets(cur).T_prev_cur, T_pair, atol=1e-9)


class _FixedDepth:
    """An onnxruntime session stand-in whose depth model answers a given depth map."""

    def __init__(self, depth_mm: np.ndarray) -> None:
        self.depth_mm = depth_mm

    def run(self, names, feeds):
        out = {"depth_mm": self.depth_mm[None, None], "disparity": self.depth_mm[None, None]}
        return [out[n] for n in names]

    def get_providers(self) -> list[str]:
        return ["CPUExecutionProvider"]


def test_depth_at_or_beyond_the_range_ends_is_invalid(frame_nets) -> None:
    near, far = frame_nets.depth_range_mm
    depth = np.full((256, 256), (near + far) / 2, np.float32)
    depth[0, :4] = [near, far, np.nan, np.float32(near) * 0.5]
    fake = OnnxNet("fake", frame_nets.depth.info, _FixedDepth(depth))
    nets = FrameNets(fake, frame_nets.seg, frame_nets.pose)
    got = nets(synthetic_frames(1).frames_t[0]).depth_mm
    assert got[0, :4].tolist() == [0.0, 0.0, 0.0, 0.0]
    assert np.all(got[1:] == np.float32((near + far) / 2))
