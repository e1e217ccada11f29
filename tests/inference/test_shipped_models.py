"""The models shipped in `models/`: they load through the runtime, fit the simulated rig's
calibration, stay a few MB, say in their metadata the run their card names (by run id and
session checksums, never a machine path), and on the tests' own short cadaver-like session
(recorded here, so none of the models was trained on it; the cards' figures are on knees no
training used) score close to the figures their card reports for the longer held-out one."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from capture.calib_files import RemapRectifier
from capture.dataset import Session, StereoPairDataset
from inference.evaluate.metrics import DepthAccumulator, SegAccumulator
from inference.runtime.frame_nets import FrameNets
from tests.inference.machine_paths import machine_paths, model_metadata

MODELS = Path(__file__).resolve().parents[2] / "models"
NETS = ("depth", "pose", "seg")
MAX_MB = 5.0
# Pairs here: 12 of one short session against the cards' ~295 of hc (depth, seg) and hc2
# (pose); the margins are what a short, different sweep moves the figures by (measured with
# the models of the release before this one: abs-rel 0.072 against the card's 0.103, pixel
# accuracy 0.963 against 0.947, translation RMSE 0.52 against 0.37 mm; with earlier nets
# 0.090 against 0.116 and 1.09 against 0.97; with the 320-step models 0.19 / 0.24, 0.837 /
# 0.841, 1.66 / 1.41), below what a broken model or input costs (an untrained depth net,
# σ ≈ 0.5, gives f·B / 40.5 px ≈ 4.6 mm everywhere: abs-rel ≈ 0.8 at 20 mm). The pose bound is
# loose by nature: assuming no motion errs by the true motion, 15 mm/s × 0.12 s = 1.8 mm a
# pair here, and the shipped pose net is 0.19-0.22× that error on held-out knees.
ABS_REL_MARGIN, ACCURACY_MARGIN, TRANSLATION_MARGIN_MM = 0.12, 0.12, 0.5


def card(net: str) -> dict:
    """The machine-readable figures of a model's card (its ```json block)."""
    text = (MODELS / f"realtime_{net}.md").read_text(encoding="utf-8")
    block = re.search(r"```json\n(.*?)\n```", text, re.DOTALL)
    assert block, f"realtime_{net}.md has no ```json block"
    return json.loads(block.group(1))


@pytest.fixture(scope="module")
def held_out(cadaver_sessions):
    """(nets checked against the session's rig, the session's frame pairs at the pose model's
    stride). Every pair is taken, posed by the tracker or not: the figures compare with the
    truth alone (a loaded machine's tracker can miss frames of so short a session)."""
    session = Session(cadaver_sessions[0])
    rectifier = RemapRectifier(session.calibration())
    nets = FrameNets.load(*(MODELS / f"realtime_{n}.onnx" for n in ("depth", "seg", "pose")),
                          threads=1, K=rectifier.K, baseline_mm=rectifier.baseline_mm)  # fmt: skip
    stride = nets.pose_stride_frames
    assert stride == card("pose")["training"]["stride_frames"]
    every = [(0, i, i + stride) for i in range(len(session) - stride)]
    return nets, StereoPairDataset([session], stride=stride, with_gt=True, pairs=every)


def test_each_model_is_small_and_comes_from_the_run_its_card_names(held_out):
    nets, _ = held_out
    for net in NETS:
        assert (MODELS / f"realtime_{net}.onnx").stat().st_size < MAX_MB * 2**20, net
        model = getattr(nets, net)
        assert model.info.profile == "realtime"
        assert model.info["training"]["run_id"] == card(net)["training"]["run_id"], net
        data = {d["name"]: d["sha256"] for d in model.info["training"]["data"]}
        assert data == card(net)["training"]["data"], net


def test_held_out_figures_match_the_cards(held_out):
    nets, pairs = held_out
    depth, depth_net_alone, seg = (
        DepthAccumulator(),
        DepthAccumulator(),
        SegAccumulator(5, exclude=(0,)),
    )
    translation_errors, rotation_errors, net_rotation_errors = [], [], []
    for k in range(len(pairs)):
        sample = pairs[k]
        nets.reset()
        left_t, right_t = (
            np.ascontiguousarray(eye[..., ::-1]) for eye in (sample.left_t, sample.right_t)
        )
        # the depth net's depth as it comes (no right image: no stereo refinement, no motion)
        depth_net_alone.update(nets(left_t, motion=False).depth_mm, sample.depth_mm)
        first = nets(left_t, right_t)  # refined by stereo around the (mono) net's depth
        assert "depth_refine" in first.net_ms
        left_t1 = np.ascontiguousarray(sample.left_t1[..., ::-1])
        second = nets(left_t1)
        depth.update(first.depth_mm, sample.depth_mm)
        seg.update(first.labels, sample.labels)
        error = second.T_prev_cur[:3, 3] - sample.T_t_t1_gt[:3, 3]
        translation_errors.append(float(np.linalg.norm(error)))
        rotation_errors.append(rotation_deg(second.T_prev_cur, sample.T_t_t1_gt))
        net_alone, _ = nets.pair_motion(left_t, left_t1)  # no depth given: not refined
        net_rotation_errors.append(rotation_deg(net_alone, sample.T_t_t1_gt))
    depth_card, seg_card = card("depth")["evaluation"], card("seg")["evaluation"]
    pose_card = card("pose")["evaluation"]
    assert len(pairs) >= 8
    assert depth.result()["abs_rel"] <= depth_card["abs_rel"] + ABS_REL_MARGIN
    assert depth.result()["invalid_pred_fraction"] < 0.05
    # the stereo refinement ran; on the cadaver look it changes the error little (one run:
    # 0.071 with it, 0.072 without; this session is recorded anew each run), on the printed
    # look it halves it (the depth card), and a broken one (a wrong sign, another baseline)
    # costs far more than this margin
    assert abs(depth.result()["abs_rel"] - depth_net_alone.result()["abs_rel"]) < 0.02
    assert seg.result()["pixel_accuracy"] >= seg_card["pixel_accuracy"] - ACCURACY_MARGIN
    rmse = float(np.sqrt(np.mean(np.square(translation_errors))))
    assert rmse <= pose_card["rpe_rmse_mm"] + TRANSLATION_MARGIN_MM
    # the motions come refined through the first frame's depth (`FrameNets.load`'s default);
    # on held-out knees that halves the net's rotation error (the pose card)
    assert nets.refinements == len(pairs) and nets.refined >= 0.75 * len(pairs)
    assert rms(rotation_errors) < 0.8 * rms(net_rotation_errors)


def rotation_deg(T: np.ndarray, T_true: np.ndarray) -> float:
    R = T_true[:3, :3].T @ T[:3, :3]
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def rms(values: list[float]) -> float:
    return float(np.sqrt(np.mean(np.square(values))))


def test_shipped_metadata_names_no_machine_paths():
    found = {net: machine_paths(model_metadata(MODELS / f"realtime_{net}.onnx")) for net in NETS}
    assert found == {net: [] for net in NETS}
