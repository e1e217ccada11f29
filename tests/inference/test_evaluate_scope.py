"""What `arthromap evaluate` scores (issue 21, items 13 and 14): depth and segmentation on every
frame with truth, whether or not the tracker posed it; and a loud warning, with a mark in the
figures, when a session scored is one a checkpoint was trained or validated on."""

from __future__ import annotations

import json
import shutil

from arthromap.cli import main
from capture.dataset import Session

REFUSED = range(4, 10)  # rows whose tracker pose the synchroniser "refused"


def refuse_tracker_poses(session, rows) -> None:
    """Rewrite sync.csv's rows `rows` as refusals (a tracker out of volume: no pose)."""
    path = session / "sync.csv"
    lines = path.read_text(encoding="utf-8").splitlines()
    header, body = lines[0], lines[1:]
    columns = len(header.split(","))
    for row in rows:
        index, t_ns, *_ = body[row].split(",")
        body[row] = ",".join([index, t_ns, "OUT_OF_VOLUME"] + [""] * (columns - 3))
    path.write_text("\n".join([header, *body]) + "\n", encoding="utf-8")


def test_depth_and_labels_are_scored_on_frames_the_tracker_did_not_pose(
    trained_runs, cadaver_sessions, tmp_path, capsys
) -> None:
    dp, seg = (run / "checkpoint.pt" for run in trained_runs)
    session = tmp_path / "c0"
    shutil.copytree(cadaver_sessions[0], session)
    refuse_tracker_poses(session, REFUSED)
    opened = Session(session)
    assert len(opened) == 15 and opened.has_pose.sum() == 15 - len(REFUSED)
    out = tmp_path / "eval"
    args = ["evaluate", "--data", str(session), "--depth-pose", str(dp), "--seg", str(seg),
            "--out", str(out), "--chunk", "6"]  # fmt: skip
    assert main(args) == 0
    (figures,) = json.loads((out / "figures.json").read_text())["sessions"]
    # before: 7 (pairs of consecutive frames both posed by the tracker), labels not counted
    assert figures["depth"]["frames"] == 15
    assert figures["seg"]["frames"] == 15
    assert figures["depth"]["pixels"] > 15 * 256 * 256 // 2
    assert figures["seen_by"] == []  # its sync.csv changed: not the session c0 seg trained on
    assert "WARNING" not in capsys.readouterr().err


def test_scoring_a_session_a_checkpoint_has_seen_warns_loudly(
    trained_runs, cadaver_sessions, printed_sessions, tmp_path, capsys
) -> None:
    """The seg run trained on c0 (c1 its validation), the depth-pose run on p0 (p1)."""
    dp, seg = (run / "checkpoint.pt" for run in trained_runs)
    out = tmp_path / "eval"
    data = [str(cadaver_sessions[0]), str(printed_sessions[1])]
    args = ["evaluate", "--data", *data, "--depth-pose", str(dp), "--seg", str(seg),
            "--out", str(out), "--chunk", "6"]  # fmt: skip
    assert main(args) == 0
    captured = capsys.readouterr()
    warnings = [line for line in captured.err.splitlines() if line.startswith("WARNING")]
    assert len(warnings) == 4, captured.err  # two sessions seen, each before and after the work
    assert "session c0" in warnings[0] and "training session of the seg checkpoint" in warnings[0]
    assert "session p1" in warnings[1] and "validation session of the depth-pose" in warnings[1]
    assert warnings[2:] == warnings[:2]
    result = json.loads((out / "figures.json").read_text())
    assert result["scored_on_seen_data"] is True
    c0, p1 = result["sessions"]
    assert [(s["kind"], s["role"]) for s in c0["seen_by"]] == [("seg", "training")]
    assert [(s["kind"], s["role"]) for s in p1["seen_by"]] == [("depth-pose", "validation")]
    summaries = [json.loads(line) for line in captured.out.splitlines() if line.startswith("{")]
    assert [s.get("seen_by") for s in summaries] == [
        ["seg (training)"],
        ["depth-pose (validation)"],
    ]


def test_held_out_sessions_are_scored_without_warning(
    trained_runs, cadaver_sessions, tmp_path, capsys
) -> None:
    dp, _ = (run / "checkpoint.pt" for run in trained_runs)
    out = tmp_path / "eval"
    args = ["evaluate", "--data", str(cadaver_sessions[1]), "--depth-pose", str(dp),
            "--out", str(out), "--chunk", "6"]  # fmt: skip
    assert main(args) == 0
    assert "WARNING" not in capsys.readouterr().err
    result = json.loads((out / "figures.json").read_text())
    assert result["scored_on_seen_data"] is False and result["sessions"][0]["seen_by"] == []
