"""`arthromap calibrate stereo --sim-live | --device`: live capture, then the --images pipeline.

The simulated rig runs in real time (its renderer is slower than 25 fps, so it loses frames as a
real camera would); the V4L2 path runs against `FakeV4L2` at the syscall layer, serving
side-by-side frames of rendered board pairs.
"""

from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

from arthromap.cli import build_parser, main
from capture.calib_files import read_stereo_yaml
from capture.calibration.commands import run_stereo
from capture.calibration.detect import Detector
from capture.calibration.inputs import read_image_pairs
from hw.endoscope.fake_v4l2 import FakeCamera, FakeFormat, FakeV4L2
from hw.sim.camera import arthroscope_rig
from tests.calibration.conftest import CHECKERBOARD

pytestmark = pytest.mark.slow  # each test renders, captures in real time and calibrates

DEVICE = "/dev/video0"


def _focal_errors(calibration) -> list[float]:
    rig = arthroscope_rig()
    return [
        abs(K[i, i] / f - 1)
        for K, eye in ((calibration.K1, rig.left), (calibration.K2, rig.right))
        for i, f in ((0, eye.fx), (1, eye.fy))
    ]


@dataclass(frozen=True)
class Run:
    code: int
    out: Path
    stdout: str
    stderr: str


@pytest.fixture(scope="module")
def sim_live(tmp_path_factory: pytest.TempPathFactory) -> Run:
    """One `--sim-live` run of 8 views (the V4L2 test serves its saved views too)."""
    out = tmp_path_factory.mktemp("live") / "out"
    argv = ["calibrate", "stereo", "--sim-live", "--views", "8", "--timeout", "120"]
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        code = main([*argv, "--out", str(out)])
    return Run(code, out, stdout.getvalue(), stderr.getvalue())


def test_sim_live_captures_saves_and_calibrates(sim_live):
    assert sim_live.code == 0, sim_live.stderr
    assert sim_live.stdout.startswith("stereo (pinhole): 8/8 views, RMS ")
    assert "truth: intrinsics within" in sim_live.stdout
    lines = [line for line in sim_live.stderr.splitlines() if line.startswith("live: frame")]
    accepted = [line for line in lines if "accepted as view" in line]
    assert len(accepted) == 8 and accepted[-1].split(";")[0].endswith("view 8/8")
    assert all("coverage left " in line and "% right " in line for line in lines)
    calibration, _ = read_stereo_yaml(sim_live.out / "stereo.yaml")
    assert max(_focal_errors(calibration)) < 0.01
    # the saved views are an --images folder holding the pairs the calibration used
    pairs = read_image_pairs(sim_live.out / "views")
    assert [p.name for p in pairs] == [f"_{i:03d}" for i in range(8)]
    assert all(p.t_ns is not None for p in pairs)
    rows = (sim_live.out / "views.csv").read_text().splitlines()[1:]
    assert [row.split(",")[0] for row in rows] == [p.name for p in pairs]


def test_sim_live_refuses_a_non_empty_out_before_capturing(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    assert main(["calibrate", "stereo", "--sim-live", "--out", str(out)]) == 1
    assert "already exists and is not empty" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]


# -- V4L2 against the fake kernel ------------------------------------------------------------


@pytest.fixture(scope="module")
def board_pairs(sim_live: Run) -> list[tuple[np.ndarray, np.ndarray]]:
    """Six rendered views of the board (different poses), left and right."""
    return [(p.left, p.right) for p in read_image_pairs(sim_live.out / "views")[:6]]


def _camera(frames: list[np.ndarray], fourcc: str = "MJPG") -> FakeCamera:
    """A side-by-side 768x384 device at 5 fps serving `frames` in a loop."""
    return FakeCamera(
        DEVICE,
        formats=(FakeFormat(fourcc, ((768, 384),), (5,)),),
        frame_source=lambda n, width, height: frames[n % len(frames)],
    )


def _run(tmp_path: Path, kernel: FakeV4L2, *options: str) -> int:
    """`calibrate stereo --device /dev/video0` through the real parser, on `kernel`."""
    argv = ["calibrate", "stereo", "--device", DEVICE, "--board", str(CHECKERBOARD)]
    args = build_parser().parse_args([*argv, "--out", str(tmp_path / "out"), *options])
    return run_stereo(args, syscalls=kernel)


def _blurred(sbs: list[np.ndarray], board) -> np.ndarray:
    """A defocused copy of one of the views, one that the detector finds and calls blurred
    (its edge measure saturates on a small board, so not every view qualifies)."""
    detector = Detector(board)
    for image in sbs:
        blurred = cv2.GaussianBlur(image, (0, 0), 3.0)
        _, jpeg = cv2.imencode(".jpg", blurred, [cv2.IMWRITE_JPEG_QUALITY, 95])  # as served
        blurred = cv2.imdecode(jpeg, cv2.IMREAD_COLOR)
        eyes = (blurred[:, :384], blurred[:, 384:])
        if all(getattr(detector.detect(eye), "reason", "").startswith("blurred") for eye in eyes):
            return blurred
    raise AssertionError("no view blurs into a 'blurred' rejection")


def test_device_frames_are_judged_saved_and_calibrated(tmp_path, capsys, board_pairs, board):
    sbs = [np.hstack(pair) for pair in board_pairs]
    blank = np.full_like(sbs[0], 40)
    blurred = _blurred(sbs, board)
    # the rejections come before the last good view, so each is seen before capture stops
    script = [sbs[0], blank, sbs[1], blurred, sbs[0], *sbs[2:]]
    kernel = FakeV4L2([_camera(script)], realtime=True)
    code = _run(tmp_path, kernel, "--views", "6", "--fps", "5", "--interval", "0")
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert captured.out.startswith("stereo (pinhole): 6/6 views")
    assert "no complete checkerboard" in captured.err
    assert "blurred: edges" in captured.err
    assert "rejected: duplicate of view _000;" in captured.err
    calibration, _ = read_stereo_yaml(tmp_path / "out" / "stereo.yaml")
    assert calibration.image_size == (384, 384)
    assert max(_focal_errors(calibration)) < 0.03  # six views through JPEG
    saved = read_image_pairs(tmp_path / "out" / "views")
    assert len(saved) == 6 and saved[0].left.shape == (384, 384, 3)


def test_a_missing_device_is_an_error_naming_it(tmp_path, capsys):
    out = tmp_path / "out"
    device = tmp_path / "video7"
    argv = ["calibrate", "stereo", "--device", str(device), "--board", str(CHECKERBOARD)]
    assert main([*argv, "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert f"error: {device}: cannot open" in err and "arthromap camera list" in err
    assert not out.exists()


def test_no_board_ever_seen_times_out_saying_what_to_fix(tmp_path, capsys):
    blank = np.full((384, 768, 3), 40, np.uint8)
    kernel = FakeV4L2([_camera([blank], "YUYV")], realtime=True)
    code = _run(
        tmp_path, kernel, "--format", "YUYV", "--fps", "5", "--interval", "0", "--timeout", "1.5"
    )
    err = capsys.readouterr().err
    assert code == 1
    assert "error: no board seen in any of the" in err and f"v4l2:{DEVICE}" in err
    assert "no complete checkerboard" in err and "--board describes the printed board" in err
    assert "--layout" in err and "--timeout" in err
    assert not (tmp_path / "out").exists()
