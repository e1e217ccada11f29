"""`arthromap export`: parity with torch, the models' tensors and metadata, and the command's
refusals (each leaves the files as they were)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from arthromap.cli import main
from hw.classes import CLASS_COLOURS_BGR, CLASS_NAMES
from inference.errors import InferenceUsageError
from inference.export.errors import ParityError
from inference.export.onnx_export import depth_export, export_nets
from inference.export.parity import TOLERANCES, synthetic_frames
from inference.nets.depth import DepthNet
from inference.nets.profiles import build_depth_net
from inference.runtime.sessions import create_session
from inference.train.checkpoint import save_checkpoint
from tests.export.conftest import BASELINE_MM, DATA, RUN_ID, K, checkpoint_state
from tests.inference.machine_paths import machine_paths


def metadata(path: Path) -> dict:
    return {p.key: json.loads(p.value) for p in onnx.load(str(path)).metadata_props}


def test_a_depth_pose_checkpoint_gives_two_models_matching_torch(exported) -> None:
    assert exported.depth.name == "m_depth.onnx" and exported.pose.name == "m_pose.onnx"
    depth, pose = exported.figures["depth"], exported.figures["pose"]
    assert depth["depth_mm_max_abs"] <= TOLERANCES.depth_mm
    assert depth["disparity_max_abs"] < 1e-5
    assert max(pose["pose_max_abs"], pose["T_max_abs"]) <= TOLERANCES.pose


def test_a_seg_checkpoint_gives_one_model_matching_torch(exported) -> None:
    assert exported.seg.name == "m_seg.onnx"
    assert exported.figures["seg"]["label_agreement"] >= TOLERANCES.label_agreement
    assert exported.figures["seg"]["probs_max_abs"] < 1e-4


@pytest.mark.parametrize(
    ("kind", "inputs", "outputs"),
    [
        ("depth", {"image": (3,)}, {"depth_mm": (1, 256, 256), "disparity": (1, 256, 256)}),
        ("pose", {"frames": (6,)}, {"pose": (6,), "T": (4, 4)}),
        ("seg", {"image": (3,)}, {"probs": (5, 256, 256), "labels": (256, 256)}),
    ],
)
def test_models_take_any_batch_of_named_tensors(exported, kind, inputs, outputs) -> None:
    model = onnx.load(str(getattr(exported, kind)))
    onnx.checker.check_model(model)
    assert model.opset_import[0].version >= 17
    session = create_session(str(getattr(exported, kind)), threads=1)
    (name, (channels,)), = inputs.items()  # fmt: skip
    assert [i.name for i in session.get_inputs()] == [name]
    x = np.random.default_rng(0).random((3, channels, 256, 256), dtype=np.float32)
    got = dict(zip(outputs, session.run(list(outputs), {name: x}), strict=True))
    assert {k: v.shape for k, v in got.items()} == {k: (3, *s) for k, s in outputs.items()}
    if kind == "seg":
        assert got["labels"].dtype == np.uint8
        np.testing.assert_allclose(got["probs"].sum(axis=1), 1.0, atol=1e-5)


def test_metadata_says_what_the_models_are_and_where_they_came_from(exported) -> None:
    depth, pose, seg = (metadata(getattr(exported, k)) for k in ("depth", "pose", "seg"))
    assert (depth["net"], pose["net"], seg["net"]) == ("depth", "pose", "seg")
    assert depth["profile"] == "realtime"
    assert "[0, 1]" in depth["input"]["description"] and depth["input"]["colour"] == "RGB"
    assert "t+1" in pose["input"]["description"]
    camera = depth["camera"]
    assert camera["K"] == K.tolist()
    assert camera["focal_px"] == pytest.approx(K[0, 0])
    assert camera["baseline_mm"] == pytest.approx(BASELINE_MM)
    near, far = camera["depth_range_mm"]
    assert near == pytest.approx(K[0, 0] * BASELINE_MM / 80, rel=1e-6) and far > near
    assert pose["motion"]["stride_frames"] == 3 and "X_{t->t+1}" in pose["motion"]["convention"]
    assert [c["name"] for c in seg["classes"]] == list(CLASS_NAMES)
    assert [c["colour_bgr"] for c in seg["classes"]] == CLASS_COLOURS_BGR.tolist()
    for m in (depth, pose, seg):
        assert m["training"]["run_id"] == RUN_ID
        assert {"torch", "onnx", "onnxruntime", "arthromap"} <= set(m["export"]["versions"])
        assert m["export"]["opset"] == 17
        assert m["export"]["parity"]["frames"].startswith("synthetic")
    assert (
        depth["export"]["parity"]["depth_mm_max_abs"]
        == exported.figures["depth"]["depth_mm_max_abs"]
    )


def test_metadata_names_runs_and_sessions_by_id_and_checksum_not_by_path(exported) -> None:
    """Issue 21, item 16: the checkpoint's and the sessions' absolute paths stayed in the
    models; they name the checkpoint file, the run id and each session's name and digest."""
    sessions = [{"name": d["name"], "sha256": d["sha256"]} for d in DATA]
    for kind in ("depth", "pose", "seg"):
        m = metadata(getattr(exported, kind))
        assert machine_paths(m) == [], kind
        assert m["training"]["data"] == sessions
        assert m["training"]["checkpoint"] in (exported.depth_pose_ckpt.name,
                                               exported.seg_ckpt.name)  # fmt: skip


def run_failing(argv: list[str], capsys) -> str:
    assert main(["export", *argv]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1
    return err


def test_cli_names_a_missing_checkpoint(tmp_path, capsys) -> None:
    missing = tmp_path / "none.pt"
    err = run_failing([str(missing), "--out", str(tmp_path / "m.onnx")], capsys)
    assert str(missing) in err
    assert list(tmp_path.iterdir()) == []


def test_cli_names_a_file_that_is_not_a_checkpoint(exported, tmp_path, capsys) -> None:
    err = run_failing([str(exported.seg), "--out", str(tmp_path / "m.onnx")], capsys)
    assert str(exported.seg) in err and "not a readable checkpoint" in err


def test_cli_refuses_a_net_the_checkpoint_does_not_hold(exported, tmp_path, capsys) -> None:
    out = tmp_path / "m.onnx"
    err = run_failing([str(exported.seg_ckpt), "--out", str(out), "--net", "depth"], capsys)
    assert str(exported.seg_ckpt) in err and "no depth net" in err
    assert list(tmp_path.iterdir()) == []


def test_cli_refuses_a_checkpoint_of_another_kind(tmp_path, capsys) -> None:
    checkpoint = tmp_path / "other.pt"
    save_checkpoint(checkpoint, checkpoint_state("tracker", {}, {}))
    err = run_failing([str(checkpoint), "--out", str(tmp_path / "m.onnx")], capsys)
    assert str(checkpoint) in err and "a 'tracker' checkpoint" in err
    assert [p.name for p in tmp_path.iterdir()] == ["other.pt"]


def test_cli_leaves_an_existing_model_unless_forced(exported, tmp_path, capsys) -> None:
    out = tmp_path / "m_pose.onnx"
    out.write_bytes(b"keep me")
    argv = [str(exported.depth_pose_ckpt), "--out", str(tmp_path / "m.onnx"), "--net", "pose"]
    err = run_failing(argv, capsys)
    assert str(out) in err and "--force" in err and out.read_bytes() == b"keep me"
    assert main(["export", *argv, "--force"]) == 0
    printed = capsys.readouterr().out
    assert str(out) in printed and "pose_max_abs" in printed
    assert metadata(out)["net"] == "pose"
    assert [p.name for p in tmp_path.iterdir()] == ["m_pose.onnx"]  # no temporary file left


def test_cli_checks_one_output_of_two_before_writing_either(exported, tmp_path, capsys) -> None:
    (tmp_path / "m_pose.onnx").write_bytes(b"keep me")
    run_failing([str(exported.depth_pose_ckpt), "--out", str(tmp_path / "m.onnx")], capsys)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m_pose.onnx"]


@pytest.mark.parametrize(
    ("out_name", "options", "message"),
    [
        ("m.pt", [], "must end in .onnx"),
        ("m.onnx", ["--parity-session", "/nonexistent/session"], "/nonexistent/session"),
    ],
)
def test_cli_refuses_bad_options(exported, tmp_path, capsys, out_name, options, message) -> None:
    err = run_failing([str(exported.seg_ckpt), "--out", str(tmp_path / out_name), *options], capsys)
    assert message in err
    assert list(tmp_path.iterdir()) == []


def test_cli_refuses_outputs_it_cannot_or_must_not_write(exported, tmp_path, capsys) -> None:
    (tmp_path / "folder.onnx").mkdir()
    err = run_failing([str(exported.seg_ckpt), "--out", str(tmp_path / "folder.onnx")], capsys)
    assert "is a folder" in err
    err = run_failing([str(exported.seg_ckpt), "--out", str(tmp_path / "no" / "m.onnx")], capsys)
    assert "no folder" in err
    checkpoint = tmp_path / "seg.onnx"
    shutil.copy(exported.seg_ckpt, checkpoint)
    err = run_failing([str(checkpoint), "--out", str(checkpoint), "--force"], capsys)
    assert "would replace the checkpoint" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["folder.onnx", "seg.onnx"]


def test_the_camera_written_is_the_one_the_depth_net_was_built_for() -> None:
    net = build_depth_net("realtime", focal_px=float(K[0, 0]), baseline_mm=BASELINE_MM)
    with pytest.raises(InferenceUsageError, match="not the depth net's focal length"):
        depth_export(net, "realtime", {}, K=(K * 1.1).tolist(), metric=True)


class _EagerOnlyOffset(DepthNet):
    """A depth net whose eager output differs from its traced graph by 0.1 mm: what an
    exporter bug would look like to the parity check."""

    def forward(self, rgb: torch.Tensor) -> tuple[torch.Tensor, ...]:
        depth_mm, *sigmas = super().forward(rgb)
        if not torch.jit.is_tracing():
            depth_mm = depth_mm + 0.1
        return (depth_mm, *sigmas)


def test_a_failed_parity_check_writes_nothing(tmp_path) -> None:
    fresh = build_depth_net("realtime", focal_px=float(K[0, 0]), baseline_mm=BASELINE_MM)
    net = _EagerOnlyOffset(
        fresh.encoder, fresh.decoder, focal_px=float(K[0, 0]), baseline_mm=BASELINE_MM
    )
    training = {"run_id": RUN_ID, "epoch": 0, "step": 0, "data": []}
    export = depth_export(net, "realtime", training, K=K.tolist(), metric=True)
    out = tmp_path / "m_depth.onnx"
    with pytest.raises(ParityError, match="does not match torch") as caught:
        export_nets([export], {"depth": out}, frames=synthetic_frames(1))
    assert caught.value.figures["depth_mm_max_abs"] == pytest.approx(0.1, abs=1e-3)
    assert list(tmp_path.iterdir()) == []
