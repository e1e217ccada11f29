"""`arthromap calibrate ...` through the real dispatcher, on folders and on the simulator."""

from __future__ import annotations

import argparse
import re
import shutil
import struct
import zlib

import cv2
import numpy as np
import pytest

from arthromap.cli import COMMAND_MODULES, main
from capture import calibrate_cli
from capture.calib_files import (
    RemapRectifier,
    load_calibration,
    read_handeye_yaml,
    read_stereo_yaml,
)
from capture.calibration.sim import rotation_error_deg
from tests.calibration.conftest import CHARUCO, CHECKERBOARD


def _folder(tmp_path, sim_folder, n):
    folder = tmp_path / "in"
    folder.mkdir()
    for name in sorted(p.name for p in sim_folder.glob("left_*.png"))[:n]:
        for eye in ("left", "right"):
            other = name.replace("left", eye, 1)
            shutil.copy(sim_folder / other, folder / other)
    return folder


def test_stereo_then_handeye_from_folders(tmp_path, sim_folder, session, capsys):
    out = tmp_path / "stereo"
    args = [
        "calibrate",
        "stereo",
        "--images",
        str(sim_folder),
        "--board",
        str(CHECKERBOARD),
        "--out",
        str(out),
    ]
    assert main(args) == 0
    line = capsys.readouterr().out
    assert line.startswith("stereo (pinhole): 30/30 views, RMS ") and "baseline 1.5" in line
    assert sorted(p.name for p in out.iterdir()) == [
        "left.yaml",
        "report.png",
        "right.yaml",
        "stereo.yaml",
        "summary.txt",
        "views.csv",
    ]
    header, *rows = (out / "views.csv").read_text().splitlines()
    assert header == "view,used,left_rms_px,right_rms_px,left_detector,right_detector,reason"
    assert [row.split(",")[4:6] for row in rows] == [["sb", "sb"]] * 30  # no fallback needed
    calibration, rect = read_stereo_yaml(out / "stereo.yaml")
    assert calibration.K1.shape == (3, 3) and rect.size == (256, 256)
    assert abs(calibration.baseline_mm - session.rig.baseline_mm) < 0.015
    assert "distortion_model: plumb_bob" in (out / "left.yaml").read_text()
    report = cv2.imread(str(out / "report.png"))
    assert report is not None and report.shape[1] == 1040 and report.shape[0] > 900

    handeye = tmp_path / "handeye"
    args = [
        "calibrate",
        "handeye",
        "--images",
        str(sim_folder),
        "--tracker",
        str(sim_folder / "tracker.csv"),
        "--handle",
        "0a",
        "--stereo",
        str(out / "stereo.yaml"),
        "--board",
        str(CHECKERBOARD),
        "--out",
        str(handeye),
    ]
    assert main(args) == 0
    assert "hand-eye (park + refinement, 30 views" in capsys.readouterr().out
    T_sensor_cam = read_handeye_yaml(handeye / "handeye.yaml")
    assert rotation_error_deg(T_sensor_cam, session.T_sensor_cam) <= 0.3
    assert np.linalg.norm(T_sensor_cam[:3, 3] - session.T_sensor_cam[:3, 3]) <= 0.5

    # the two output folders, copied whole into one calibration folder, are what `record`
    # and `live` load (`load_calibration`) and rectify with (`RemapRectifier`)
    calib = tmp_path / "calib"
    shutil.copytree(out, calib / "stereo")
    shutil.copytree(handeye, calib / "handeye")
    rig = load_calibration(calib)
    assert np.array_equal(rig.K1, calibration.K1) and np.array_equal(rig.D2, calibration.D2)
    assert np.array_equal(rig.T_sensor_cam, T_sensor_cam) and rig.time_offset_ns == 0
    rectifier = RemapRectifier(rig)
    assert abs(rectifier.baseline_mm - calibration.baseline_mm) < 1e-6
    assert rectifier.size == (256, 256) and rectifier.K[0, 0] > 0


@pytest.mark.slow
def test_stereo_and_handeye_on_the_simulator(tmp_path, capsys):
    args = [
        "calibrate",
        "stereo",
        "--sim",
        "--views",
        "8",
        "--heldout",
        "2",
        "--board",
        str(CHARUCO),
        "--out",
        str(tmp_path / "s"),
    ]
    assert main(args) == 0
    assert "truth: intrinsics within" in capsys.readouterr().out
    args = [
        "calibrate",
        "handeye",
        "--sim",
        "--views",
        "8",
        "--stereo",
        str(tmp_path / "s" / "stereo.yaml"),
        "--board",
        str(CHARUCO),
        "--out",
        str(tmp_path / "h"),
    ]
    assert main(args) == 0
    assert "truth: within" in capsys.readouterr().out


def _fails(capsys, args, message, out=None):
    assert main(args) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err, err
    if out is not None:
        assert not out.exists()
        assert not [p for p in out.parent.iterdir() if p.name.startswith(f".{out.name}")]


def _stereo(folder, out):
    return [
        "calibrate",
        "stereo",
        "--images",
        str(folder),
        "--board",
        str(CHECKERBOARD),
        "--out",
        str(out),
    ]


def test_no_boards_found(tmp_path, capsys):
    folder = tmp_path / "in"
    folder.mkdir()
    for name in ("left_0.png", "right_0.png", "left_1.png", "right_1.png"):
        cv2.imwrite(str(folder / name), np.full((384, 384, 3), 90, np.uint8))
    out = tmp_path / "out"
    _fails(capsys, _stereo(folder, out), "no board found in any of the 2 pairs", out)


def test_too_few_views(tmp_path, sim_folder, capsys):
    out = tmp_path / "out"
    _fails(capsys, _stereo(_folder(tmp_path, sim_folder, 3), out), "only 3 usable", out)


def test_mismatched_sizes(tmp_path, sim_folder, capsys):
    folder = _folder(tmp_path, sim_folder, 7)
    cv2.imwrite(str(folder / "right_003.png"), np.zeros((200, 300, 3), np.uint8))
    out = tmp_path / "out"
    _fails(capsys, _stereo(folder, out), "right_003.png: image size 300×200 differs", out)


def test_unreadable_and_unpaired_files(tmp_path, sim_folder, capsys):
    folder = _folder(tmp_path, sim_folder, 7)
    (folder / "left_002.png").write_bytes(b"not a png")
    out = tmp_path / "out"
    _fails(capsys, _stereo(folder, out), "left_002.png: unreadable image", out)
    (folder / "left_002.png").unlink()
    _fails(capsys, _stereo(folder, out), "right_002.png: has no partner image", out)
    _fails(capsys, _stereo(tmp_path / "nowhere", out), "not a folder of image pairs", out)


def test_existing_output_is_kept_unless_forced(tmp_path, sim_folder, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    folder = _folder(tmp_path, sim_folder, 7)
    _fails(capsys, _stereo(folder, out), "already exists and is not empty (use --force")
    assert (out / "keep.txt").exists()
    # --force replaces only what the command writes: the user's file stays
    assert main([*_stereo(folder, out), "--force"]) == 0
    assert (out / "stereo.yaml").exists() and (out / "keep.txt").read_text() == "x"


def test_handeye_needs_times_and_a_matching_tracker(tmp_path, sim_folder, capsys):
    folder = _folder(tmp_path, sim_folder, 7)
    base = [
        "calibrate",
        "handeye",
        "--images",
        str(folder),
        "--board",
        str(CHECKERBOARD),
        "--stereo",
        str(tmp_path / "stereo.yaml"),
        "--tracker",
        str(sim_folder / "tracker.csv"),
        "--out",
        str(tmp_path / "h"),
    ]
    _fails(capsys, base, "has no time: add frames.csv")
    shutil.copy(sim_folder / "frames.csv", folder / "frames.csv")
    _fails(capsys, [*base, "--handle", "0B"], "no tool with handle 0B (has ['0A'])")
    _fails(capsys, base, "stereo.yaml: missing (no such calibration file)")
    bad_log = tmp_path / "log.csv"
    bad_log.write_text("a,b\n1,2\n")
    base[base.index(str(sim_folder / "tracker.csv"))] = str(bad_log)
    _fails(capsys, base, "log.csv: header must be handle,t_ns,frame,status,")


def test_handeye_refuses_a_tracker_row_the_session_reader_refuses(tmp_path, sim_folder, capsys):
    """One reader of the tracker log: a row with no NDI status (a corrupt line) is an error
    naming the file, line and field, as it is in a recorded session's tracker.csv (it used to
    be skipped as a sample that is not VALID)."""
    folder = _folder(tmp_path, sim_folder, 7)
    shutil.copy(sim_folder / "frames.csv", folder / "frames.csv")
    lines = (sim_folder / "tracker.csv").read_text().splitlines(keepends=True)
    lines[4] = lines[4].replace(",VALID,", ",VALIX,")
    (tmp_path / "tracker.csv").write_text("".join(lines))
    args = ["calibrate", "handeye", "--images", str(folder), "--board", str(CHECKERBOARD),
            "--stereo", str(tmp_path / "stereo.yaml"), "--tracker", str(tmp_path / "tracker.csv"),
            "--out", str(tmp_path / "h")]  # fmt: skip
    _fails(capsys, args, "tracker.csv: line 5, field status: 'VALIX'", tmp_path / "h")


def test_handeye_on_the_truth_calibration(tmp_path, capsys):
    """`sim truth-calibration` writes the stereo.yaml that `calibrate handeye --stereo` reads
    (the simulated rig's true intrinsics): the hand-eye from 8 views is near the truth."""
    assert main(["sim", "truth-calibration", "--out", str(tmp_path / "calib")]) == 0
    capsys.readouterr()
    args = ["calibrate", "handeye", "--sim", "--views", "8", "--stereo",
            str(tmp_path / "calib" / "stereo.yaml"), "--out", str(tmp_path / "h")]  # fmt: skip
    assert main(args) == 0, capsys.readouterr().err
    line = capsys.readouterr().out
    degrees, mm = (
        float(v) for v in re.search(r"truth: within ([\d.]+)° / ([\d.]+) mm", line).groups()
    )
    assert degrees < 1.0 and mm < 1.5, line


def test_board_png_carries_its_dpi(tmp_path, capsys):
    out = tmp_path / "board.png"
    assert (
        main(["calibrate", "board", "--board", str(CHARUCO), "--out", str(out), "--dpi", "300"])
        == 0
    )
    assert "20.0 x" in capsys.readouterr().out
    data = out.read_bytes()
    at = data.index(b"pHYs")
    assert struct.unpack(">IIB", data[at + 4 : at + 13]) == (11811, 11811, 1)
    assert cv2.imread(str(out)).shape[1] == round(10 * 2.0 / 25.4 * 300)
    _fails(capsys, ["calibrate", "board", "--out", str(tmp_path / "b.svg")], "name it *.png")


def test_board_pdf_page_is_the_board_at_true_scale(tmp_path):
    out = tmp_path / "board.pdf"
    assert main(["calibrate", "board", "--board", str(CHARUCO), "--out", str(out),
                 "--dpi", "300"]) == 0  # fmt: skip
    data = out.read_bytes()
    assert data.startswith(b"%PDF-1.4") and data.rstrip().endswith(b"%%EOF")
    width = int(re.search(rb"/Width (\d+)", data)[1])
    height = int(re.search(rb"/Height (\d+)", data)[1])
    page = [float(v) for v in re.search(rb"/MediaBox \[0 0 ([\d.]+) ([\d.]+)\]", data).groups()]
    assert page == pytest.approx([width / 300 * 72, height / 300 * 72], abs=1e-3)
    assert width == round(10 * 2.0 / 25.4 * 300)  # the board's 10 squares (with margins) of 2 mm
    # The xref table points at every object, and the image stream holds the board's pixels.
    xref = int(re.search(rb"startxref\n(\d+)", data)[1])
    offsets = [int(m) for m in re.findall(rb"(\d{10}) 00000 n", data[xref:])]
    assert [data[o : o + 7] for o in offsets] == [f"{i} 0 obj".encode() for i in range(1, 6)]
    start = data.index(b"stream\n", data.index(b"/Subtype /Image")) + 7
    length = int(re.search(rb"/Length (\d+) >>\nstream", data[data.index(b"/Subtype /Image") :])[1])
    pixels = np.frombuffer(zlib.decompress(data[start : start + length]), np.uint8)
    assert pixels.size == width * height and {0, 255} <= set(np.unique(pixels))


def test_the_calibrate_commands_come_from_their_module():
    """`capture.calibrate_cli` holds `arthromap calibrate` (and nothing else)."""
    subparsers = argparse.ArgumentParser().add_subparsers()
    calibrate_cli.register(subparsers)
    assert list(subparsers.choices) == ["calibrate"]
    assert "capture.calibrate_cli" in COMMAND_MODULES


@pytest.mark.parametrize("command", ["stereo", "handeye", "board"])
def test_calibrate_help_lists_the_commands(command, capsys):
    with pytest.raises(SystemExit):
        main(["calibrate", command, "--help"])
    assert "--out" in capsys.readouterr().out
