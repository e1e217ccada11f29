"""Maps of recorded sessions from the networks (the shipped models; only behaviour is tested,
not their quality): a session without truth is recorded as a real rig records it and every
command reads it; `fuse --depth network` maps it with a stereo agreement figure and no scores;
`--pose network` chains the pose net at its stride (less error than chaining every frame);
`--pose hybrid` bridges a short tracking gap and gives up a longer one; truth is refused in
one line where there is none."""

from __future__ import annotations

import json

import numpy as np
import pytest

from arthromap.cli import build_parser, main
from capture.calib_files import RemapRectifier
from capture.dataset import Session
from inference.evaluate.trajectory import chunked_ate
from inference.fusion.depth_gate import DepthGate
from inference.fusion.network import SHIPPED_MODELS, depth_gate, load_nets
from inference.fusion.offline import rectified_frames
from inference.fusion.ply import read_ply
from inference.fusion.pose_chain import StrideChain, pose_net_motion

pytestmark = pytest.mark.slow


def fuse(session, out, *options, capsys) -> tuple[int, str, str, dict | None]:
    code = main(["fuse", str(session), "--out", str(out), "--threads", "1", *options])
    captured = capsys.readouterr()
    path = out / session.name / "figures.json"
    return code, captured.out, captured.err, json.loads(path.read_text()) if path.exists() else None


def test_a_session_without_truth_is_what_a_real_rig_records(no_truth_session, tmp_path, capsys):
    session = Session(no_truth_session)
    manifest = session.manifest
    assert manifest.gt is None and manifest.counts.gt_frames == 0
    assert set(manifest.devices) == {"tracker", "camera"}  # no simulated_rig: no phantom to score
    assert not (no_truth_session / "gt").exists()  # no gt/ at all, as record --config writes
    assert "gt/poses.tum" not in manifest.files and manifest.state == "complete"
    assert not session.has_pose_gt.any() and session.gt_depth_mm(0) is None
    assert main(["dataset", "check", str(no_truth_session)]) == 0
    assert "40 frames checked: OK" in capsys.readouterr().out
    assert main(["dataset", "info", str(no_truth_session)]) == 0
    assert main(["dataset", "export-tum", str(no_truth_session), str(tmp_path / "p.tum")]) == 0
    assert (
        len(session) == 40 and f"{session.has_pose.sum()} tracked poses" in capsys.readouterr().out
    )
    assert main(["dataset", "export-tum", str(no_truth_session), str(tmp_path / "g.tum"),
                 "--gt"]) == 1  # fmt: skip
    assert (
        main(["dataset", "export-bag", str(no_truth_session), "--out", str(tmp_path / "bag")]) == 0
    )


def test_fuse_with_the_networks_maps_a_session_without_truth(no_truth_session, tmp_path, capsys):
    code, out, err, figures = fuse(no_truth_session, tmp_path / "maps", "--depth", "network",
                                   "--pose", "tracker", "--chunk", "20", capsys=capsys)  # fmt: skip
    assert code == 0, err
    folder = tmp_path / "maps" / no_truth_session.name
    assert (folder / "stereo_agreement.png").stat().st_size > 10_000
    assert (folder / "trajectory.png").exists() and (folder / "chunk_000.png").exists()
    mesh = read_ply(folder / "chunk_000_mesh.ply")
    assert len(mesh) > 1000 and len(np.unique(mesh.labels)) >= 2  # labelled by the seg net
    assert figures["fused"] + sum(figures["skipped"].values()) == figures["frames"] == 40
    assert figures["fused"] > 0 and len(figures["chunks"]) >= 1
    assert figures["evaluation"] == {"skipped": "not a simulated session"}
    assert "scores" not in figures["chunks"][0] and figures["trajectory_error"] is None
    agreement = figures["stereo_agreement"]
    assert agreement["frames_compared"] == 8 and 0.02 < agreement["share"] < 1
    assert agreement["abs_rel"] > 0 and "test_vs_truth_abs_rel" not in agreement
    assert "stereo agreement: abs-rel" in out and "Chamfer" not in out
    assert figures["models"]["depth"].startswith(str(SHIPPED_MODELS))
    for pose in ("network", "hybrid"):
        code, _, err, figures = fuse(no_truth_session, tmp_path / pose, "--pose", pose,
                                     "--chunk", "20", capsys=capsys)  # fmt: skip
        assert code == 0, err
        assert figures["fused"] + sum(figures["skipped"].values()) == 40
        # no sensor gap here; frames a loaded machine's synchroniser refused are bridged
        bridged = _bridged_and_given_up(Session(no_truth_session), 25)[0] if pose == "hybrid" else 0
        assert figures["fused"] > 0 and figures["bridged"] == bridged
    for option in ("--depth", "--pose"):
        code, out, err, _ = fuse(no_truth_session, tmp_path / f"gt{option}", option, "gt",
                                 capsys=capsys)  # fmt: skip
        assert code == 1 and len(err.strip().splitlines()) == 1 and str(no_truth_session) in err
        assert "no ground truth (gt/)" in err or "no true poses" in err


def test_bad_models_are_one_line_errors(no_truth_session, tmp_path, capsys):
    code, _, err, _ = fuse(no_truth_session, tmp_path / "a", "--models", str(tmp_path),
                           capsys=capsys)  # fmt: skip
    assert code == 1 and err.strip() == (f"error: --models {tmp_path}: needs exactly one "
                                         "*_depth.onnx, found none")  # fmt: skip


def _untracked_runs(has_pose: np.ndarray) -> list[list[int]]:
    """The runs of consecutive rows without a tracker pose, each after a tracked row."""
    runs: list[list[int]] = []
    for row in np.flatnonzero(~has_pose):
        if runs and runs[-1][-1] == row - 1:
            runs[-1].append(int(row))
        elif row > 0 and has_pose[:row].any():
            runs.append([int(row)])
    return runs


def _bridged_and_given_up(session: Session, limit: int) -> tuple[int, int]:
    """(frames hybrid bridges, frames it gives up) with gaps of at most `limit` bridged."""
    runs = _untracked_runs(session.has_pose)
    untracked = int((~session.has_pose).sum())
    bridged = sum(len(run) for run in runs if len(run) <= limit)
    return bridged, untracked - bridged


def test_hybrid_bridges_a_short_tracking_gap_and_gives_up_a_longer_one(gap_session, tmp_path,
                                                                       capsys):  # fmt: skip
    """The sensor is out of the field for ~0.5 s (13 frames). A loaded machine's synchroniser
    can refuse a few more frames here and there (a late tracker sample): those are short gaps,
    bridged as well, so the expected counts come from the session's own tracked frames."""
    session = Session(gap_session)
    runs = _untracked_runs(session.has_pose)
    # the sensor's gap, ~0.5 s (13 frames; a refusal beside it can lengthen its run)
    assert 10 <= max(map(len, runs)) <= 25
    bridged, given_up = _bridged_and_given_up(session, 25)
    assert bridged >= 10
    code, out, err, figures = fuse(gap_session, tmp_path / "bridged", "--depth", "gt", "--pose",
                                   "hybrid", capsys=capsys)  # fmt: skip
    assert code == 0, err
    assert figures["bridged"] == bridged and f"bridged by the pose net: {bridged}" in out
    assert figures["skipped"]["no_pose"] == given_up
    assert figures["fused"] + figures["skipped"]["pose_jump"] == 60 - given_up
    bridged, given_up = _bridged_and_given_up(session, 5)
    assert given_up >= 10  # the sensor's gap is longer than 5 frames
    code, out, err, figures = fuse(gap_session, tmp_path / "given_up", "--depth", "gt", "--pose",
                                   "hybrid", "--bridge-frames", "5", capsys=capsys)  # fmt: skip
    assert code == 0, err
    assert figures["bridged"] == bridged and figures["skipped"]["no_pose"] == given_up


def test_network_poses_are_chained_at_the_models_stride(gap_session, tmp_path, capsys):
    """``fuse --pose network`` chains the pose net at the stride its metadata gives: its
    trajectory error is that of the same nets chained here at that stride, and well below
    predicting no motion. (Whether that stride beats chaining every frame is the model's
    figure, not the code's: on this 60-frame session `ps11` drifted 0.66 mm against 1.27 mm
    over every frame, `ps12` 0.68 against 0.58 mm; on the held-out hc2, 1.05 against 2.80.)"""
    code, out, err, figures = fuse(gap_session, tmp_path / "maps", "--depth", "gt", "--pose",
                                   "network", capsys=capsys)  # fmt: skip
    assert code == 0, err
    error = figures["trajectory_error"]
    assert "ATE per 100 frames:" in out and error["frames"] == 60
    session = Session(gap_session)
    rectifier = RemapRectifier(session.calibration())
    frames = list(rectified_frames(session, rectifier))
    nets = load_nets(SHIPPED_MODELS, threads=1, K=rectifier.K, baseline_mm=rectifier.baseline_mm)
    assert nets.pose_stride_frames > 1
    chain = StrideChain(nets.pose_stride_frames, pose_net_motion(nets))
    # as fuse pushes them: each frame with its depth (true here), which the key's refinement uses
    poses = [T for f in frames for _, T in chain.push(f.index, f.left, f.T_world_cam, f.depth_mm)]
    poses += [T for _, T in chain.flush()]
    truth = np.array([f.T_world_cam_true for f in frames])
    chained = chunked_ate(np.array(poses), truth, chunk=100)["mean_rmse_mm"]
    assert error["ate_mm"] == pytest.approx(chained, rel=1e-6)
    kept, refinements = figures["models"]["pose_refined"]  # one refinement per key after the first
    assert refinements == chain.keys - 1 and kept >= 0.75 * refinements
    assert error["ate_mm"] < 0.6 * error["no_motion_ate_mm"]


def test_the_depth_gate_keeps_the_surface_the_rig_resolves(gap_session, tmp_path, capsys):
    """Network depth through the gate (the default): the map's vertices lie close to the knee
    (on this session 0.35 mm on average, against 4.2 mm without the gate: the far surfaces and
    depth-edge skirts are gone), scored within the gate's range; ``--no-depth-gate`` and
    ``--max-depth-mm`` reach the run's config, and bad values are usage errors."""
    code, _, err, figures = fuse(gap_session, tmp_path / "gated", "--depth", "network", "--pose",
                                 "gt", capsys=capsys)  # fmt: skip
    assert code == 0, err
    # the range from the rig: 7.5 px of disparity at f 122.1 px and 1.52 mm of baseline
    assert figures["config"]["gate"]["max_depth_mm"] == pytest.approx(24.75, abs=0.01)
    scores = figures["evaluation"]["overall"]
    assert scores["accuracy_mm"] < 1.0 and scores["chamfer_mm"] < 1.0, scores
    assert scores["label_accuracy"] > 0.85, scores
    parser = build_parser()
    for options, gate in (([], DepthGate()), (["--no-depth-gate"], None),
                          (["--max-depth-mm", "18"], DepthGate(max_depth_mm=18.0))):  # fmt: skip
        args = parser.parse_args(["fuse", "s", "--out", "o", *options])
        assert depth_gate(args) == gate
    for bad in ("0", "-3", "nan"):
        with pytest.raises(SystemExit):
            main(["fuse", str(gap_session), "--out", str(tmp_path / "bad"), "--max-depth-mm", bad])
        assert "--max-depth-mm" in capsys.readouterr().err
