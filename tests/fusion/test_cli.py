"""`arthromap fuse` as a user runs it: maps, pictures, trajectory and figures from a recorded
session; one-line errors for bad sessions and outputs; never overwrites or deletes unasked."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import cv2
import pytest

from arthromap.cli import main
from inference.fusion.ply import read_ply
from tests.capture.support import calibration, record
from tests.fusion.support import record_knee_session


def test_help_loads_no_heavy_library():
    code = (
        "import sys\nfrom arthromap.cli import main\ntry:\n    main(['fuse', '--help'])\n"
        "except SystemExit:\n    pass\n"
        "print([m for m in ('torch', 'open3d', 'cv2', 'scipy') if m in sys.modules])"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=60, check=True)  # fmt: skip
    assert "--pose {gt,hybrid,network,tracker}" in result.stdout
    assert result.stdout.strip().splitlines()[-1] == "[]"


def test_fuse_writes_labelled_maps_pictures_and_figures(ball_session, tmp_path, capsys):
    out = tmp_path / "maps"
    code = main(["fuse", str(ball_session), "--out", str(out), "--pose", "tracker",
                 "--depth", "gt", "--chunk", "2", "--no-eval", "--threads", "1"])  # fmt: skip
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "2 chunks, 3/4 frames fused (skipped: 1 no_pose)" in captured.out
    folder = out / ball_session.name
    names = sorted(p.name for p in folder.iterdir())
    assert names == ["chunk_000.png", "chunk_000_mesh.ply", "chunk_000_points.ply",
                     "chunk_001.png", "chunk_001_mesh.ply", "chunk_001_points.ply",
                     "figures.json", "stereo_agreement.png", "trajectory.png"]  # fmt: skip
    mesh = read_ply(folder / "chunk_000_mesh.ply")
    assert len(mesh) > 1000 and set(mesh.labels.tolist()) <= {0, 1, 2}
    assert read_ply(folder / "chunk_000_points.ply").triangles is None
    picture = cv2.imread(str(folder / "chunk_000.png"))
    assert picture.shape[1] == 4 * 320 and picture.std() > 10
    figures = json.loads((folder / "figures.json").read_text())
    assert figures["frames"] == 4 and figures["fused"] == 3
    assert figures["skipped"] == {
        "no_pose": 1,
        "little_depth": 0,
        "pose_jump": 0,
        "too_many_blocks": 0,
    }
    chunks = figures["chunks"]
    assert [(c["first_frame"], c["last_frame"], c["closed_by"]) for c in chunks] == [
        (0, 1, "count"), (3, 3, "end")]  # fmt: skip
    assert chunks[1]["skipped"] == {"no_pose": 1}
    assert figures["evaluation"] is None and figures["timing"]["integrate_ms"]["n"] == 3
    summary = json.loads((out / "figures.json").read_text())
    assert summary["sessions"][0]["fused"] == 3


def test_bad_sessions_and_outputs_are_one_line_errors(ball_session, tmp_path, capsys):
    def fuse(*args: str) -> tuple[int, str]:
        code = main(["fuse", *args, "--depth", "gt", "--pose", "gt", "--threads", "1",
                     "--no-eval"])  # fmt: skip
        return code, capsys.readouterr().err.strip()

    code, err = fuse(str(tmp_path / "nowhere"), "--out", str(tmp_path / "a"))
    assert code == 1 and err == f"error: {tmp_path / 'nowhere'}: no such session folder"
    recorder = record(tmp_path / "plain", 3, calib=calibration(tmp_path / "calib"))
    recorder.close()
    plain = recorder.path
    code, err = fuse(str(plain), "--out", str(tmp_path / "b"))
    assert code == 1 and "no ground truth (gt/) for --depth gt" in err and str(plain) in err
    code, err = fuse(str(ball_session), "--out", str(ball_session.parent))
    assert code == 1 and "overlaps the session" in err
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "notes.txt").write_text("mine")
    code, err = fuse(str(ball_session), "--out", str(taken))
    assert code == 1 and "not empty (use --force" in err and len(err.splitlines()) == 1
    assert not (taken / ball_session.name).exists()
    with pytest.raises(SystemExit) as refused:  # argparse: before anything is read
        fuse(str(ball_session), "--out", str(taken), "--chunk", "0", "--force")
    assert refused.value.code == 2 and "--chunk: '0': must be an integer >= 1" in (
        capsys.readouterr().err
    )
    code, _ = fuse(str(ball_session), "--out", str(taken), "--force")
    assert code == 0 and (taken / "notes.txt").read_text() == "mine"
    assert (taken / ball_session.name / "chunk_000_mesh.ply").exists()


@pytest.mark.slow
def test_sessions_fuse_in_parallel_and_simulated_maps_are_scored(ball_session, tmp_path,
                                                                 capsys):  # fmt: skip
    knee = record_knee_session(tmp_path / "knee", n=3)
    knee = knee.rename(knee.parent / "knee_session")
    ball = shutil.copytree(ball_session, tmp_path / "ball_session")
    out = tmp_path / "maps"
    code = main(["fuse", str(knee), str(ball), "--out", str(out), "--jobs", "2",
                 "--depth", "gt", "--pose", "gt", "--threads", "1"])  # fmt: skip
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "fuse" in captured.err and "7/7" in captured.err  # the progress bar
    knee_figures = json.loads((out / "knee_session" / "figures.json").read_text())
    overall = knee_figures["evaluation"]["overall"]
    assert overall["chamfer_mm"] < 0.05 and overall["label_accuracy"] > 0.97
    assert overall["fscore"]["0.5"] > 0.95
    assert knee_figures["chunks"][0]["scores"]["vertices"] > 10_000
    ball_figures = json.loads((out / "ball_session" / "figures.json").read_text())
    assert ball_figures["evaluation"] == {"skipped": "not a simulated session"}
