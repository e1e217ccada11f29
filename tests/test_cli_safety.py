"""Every command is safe with bad input: nothing overwritten, nothing deleted, no tracebacks.

Each class of bad input is a table of (command × input), run in-process through
`arthromap.cli.main` as a user would type it: the exit status, the one line on stderr naming the
option, file, field or value, and the digests of every input before and after (nothing touched).
The sessions are recorded by the real recorder (`tests.capture.support`: a few synthetic frames),
the calibration folder by ``arthromap sim truth-calibration``, the calibration images rendered
by the calibration simulator, the checkpoint (``{w}/run``, copied in for the cases that name it)
by ``arthromap train seg`` on that session.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path

import cv2
import numpy as np
import pytest

from arthromap.cli import main
from capture.calibration.commands import DEFAULT_BOARD, save_sim_folder
from capture.calibration.sim import simulate
from capture.calibration.targets import load_board
from capture.manifest import read_manifest, write_manifest
from hw.ndi.sim import FaultRates
from hw.ndi.sim_model import ModelConfig
from tests.capture.support import record

ROOT = Path(__file__).resolve().parents[1]
FRAMES = 6


# -- running a command ----------------------------------------------------------------------------
@dataclass(frozen=True)
class Result:
    code: int
    out: str
    err: list[str]  # stderr, by line


def run(capsys: pytest.CaptureFixture[str], argv: list[str]) -> Result:
    """`main(argv)` as the console command runs it (argparse's refusals exit 2)."""
    capsys.readouterr()
    try:
        code = main(argv)
    except SystemExit as exit:
        code = exit.code
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err
    return Result(int(code), captured.out, captured.err.strip().splitlines())


def digests(*paths: Path) -> dict[str, str]:
    """sha256 of every file at or under `paths` (and the names of folders), by path."""
    out = {}
    for path in paths:
        files = [path] if path.is_file() else sorted(path.rglob("*")) if path.exists() else []
        for file in files:
            out[str(file)] = hashlib.sha256(file.read_bytes()).hexdigest() if file.is_file() else ""
    return out


def expand(argv: list[str], w: Path) -> list[str]:
    return [arg.format(w=w, board=DEFAULT_BOARD) for arg in argv]


def with_run(request: pytest.FixtureRequest, w: Path, argv: list[str]) -> None:
    """Copy the trained run to ``{w}/run`` when `argv` names it (training takes a while: only
    the cases that need a real checkpoint pay for it)."""
    if any("{w}/run" in arg for arg in argv):
        shutil.copytree(request.getfixturevalue("seg_run"), w / "run")


# -- what the commands are run on -----------------------------------------------------------------
@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """calib/ (``arthromap sim truth-calibration``) and session/ (a complete recording)."""
    root = tmp_path_factory.mktemp("built")
    assert main(["sim", "truth-calibration", "--out", str(root / "calib")]) == 0
    record(root / "session", FRAMES, gt=True, calib=root / "calib").close()
    return root


@pytest.fixture(scope="module")
def seg_run(built: Path) -> Path:
    """A segmentation run (best.pt, checkpoint.pt) trained for one step on the session, with
    blocks short enough for its few frames to give a validation split."""
    argv = ["train", "seg", "--data", str(built / "session"), "--out", str(built / "run"),
            "--epochs", "1", "--batch-size", "2", "--max-steps", "1", "--val-block-s", "0.12",
            "--val-every", "2", "--threads", "1"]  # fmt: skip
    assert main(argv) == 0
    return built / "run"


@pytest.fixture
def w(built: Path, tmp_path: Path) -> Path:
    """A fresh copy of `built` and a few files to find untouched afterwards (existing.pt: a
    "checkpoint" that is not one)."""
    for name in ("calib", "session"):
        shutil.copytree(built / name, tmp_path / name)
    for name in ("existing.tum", "existing.csv", "existing.png", "existing.pdf", "existing.pt",
                 "existing.onnx"):  # fmt: skip
        (tmp_path / name).write_text(f"{name}: made by the user\n")
    (tmp_path / "garbage").mkdir()  # "images" that do not decode
    for name in ("left_0.png", "right_0.png"):
        (tmp_path / "garbage" / name).write_bytes(b"not an image")
    return tmp_path


def set_manifest(session: Path, change: Callable[[dict], object]) -> None:
    path = session / "session.json"
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data, indent=2))


def as_recording(session: Path) -> None:
    """As the recorder leaves a session when it is killed: state recording, no digests."""
    write_manifest(session, read_manifest(session).with_(state="recording", files={}))


def garbage_line(session: Path, name: str = "frames.csv", line: int = 3) -> None:
    lines = (session / name).read_text().splitlines(keepends=True)
    lines[line - 1] = "garbage,line\n"
    (session / name).write_text("".join(lines))


# -- 1. values out of range: refused before anything is touched -----------------------------------
BAD_VALUES = [
    # (argv, option, value)
    (["tracker", "--sim", "--tools", "0"], "--tools", "0"),
    (["tracker", "--sim", "--tools", "100"], "--tools", "100"),
    (["tracker", "--sim", "--seconds", "-1"], "--seconds", "-1"),
    (["tracker", "--sim", "--print-every", "-1"], "--print-every", "-1"),
    *[(["tracker", "--sim", "--csv", "{w}/new.csv", "--igtl", value], "--igtl", value)
      for value in ("slicer", "70000", "[::1", "host:")],
    (["sim", "tracker", "--tools", "9"], "--tools", "9"),
    (["sim", "tracker", "--noise-mm", "-1"], "--noise-mm", "-1"),
    (["record", "--sim", "--seconds", "0", "--calib", "{w}/calib", "--out", "{w}/new"],
     "--seconds", "0"),
    (["record", "--sim", "--seconds", "-1", "--calib", "{w}/calib", "--out", "{w}/new"],
     "--seconds", "-1"),
    (["record", "--sim", "--seconds", "nan", "--calib", "{w}/calib", "--out", "{w}/new"],
     "--seconds", "nan"),
    (["calibrate", "stereo", "--sim", "--views", "0", "--out", "{w}/new"], "--views", "0"),
    (["calibrate", "stereo", "--sim", "--alpha", "2", "--out", "{w}/new"], "--alpha", "2"),
    (["calibrate", "stereo", "--sim", "--rect-size", "0", "--out", "{w}/new"], "--rect-size", "0"),
    (["calibrate", "stereo", "--sim-live", "--interval", "-1", "--out", "{w}/new"],
     "--interval", "-1"),
    (["calibrate", "handeye", "--sim", "--views", "-3", "--out", "{w}/new"], "--views", "-3"),
    (["calibrate", "board", "--dpi", "0", "--out", "{w}/new.png"], "--dpi", "0"),
    (["camera", "preview", "--sim", "--skip", "-1", "--out", "{w}/new.png"], "--skip", "-1"),
    (["camera", "preview", "--sim", "--timeout", "0", "--out", "{w}/new.png"], "--timeout", "0"),
    (["camera", "preview", "--device", "/dev/video0", "--size", "0x384", "--out", "{w}/new.png"],
     "--size", "0x384"),
    *[(["train", "depth-pose", "--data", "{w}/session", "--out", "{w}/new", option, value],
       option, value)
      for option, value in (("--epochs", "0"), ("--epochs", "1.5"), ("--batch-size", "-1"),
                            ("--lr", "0"), ("--lr", "nan"), ("--stride", "0"),
                            ("--pose-filter-s", "-1"), ("--val-block-s", "0"),
                            ("--val-every", "1"), ("--max-steps", "0"), ("--threads", "0"),
                            ("--seed", "-1"), ("--depth-truth", "-1"),
                            ("--depth-truth", "nan"))],
    (["train", "seg", "--data", "{w}/session", "--out", "{w}/new", "--momentum", "-0.5"],
     "--momentum", "-0.5"),
    (["evaluate", "--data", "{w}/session", "--seg", "{w}/existing.pt", "--out", "{w}/new",
      "--chunk", "1"], "--chunk", "1"),
    (["evaluate", "--data", "{w}/session", "--seg", "{w}/existing.pt", "--out", "{w}/new",
      "--threads", "0"], "--threads", "0"),
    (["export", "{w}/existing.pt", "--out", "{w}/new.onnx", "--opset", "16"], "--opset", "16"),
    (["export", "{w}/existing.pt", "--out", "{w}/new.onnx", "--opset", "x"], "--opset", "x"),
    *[(["fuse", "{w}/session", "--out", "{w}/new", option, value], option, value)
      for option, value in (("--chunk", "0"), ("--voxel-mm", "0"), ("--voxel-mm", "nan"),
                            ("--voxel-mm", "-0.25"), ("--jobs", "0"), ("--threads", "0"),
                            ("--threads", "two"))],
    *[(["live", "--sim", "--out", "{w}/new", option, value], option, value)
      for option, value in (("--seconds", "0"), ("--seconds", "-1"), ("--seconds", "inf"),
                            ("--chunk", "0"), ("--pose", "imu"), ("--depth", "stereo"))],
]  # fmt: skip


@pytest.mark.parametrize(("argv", "option", "value"), BAD_VALUES,
                         ids=[" ".join([*c[0][:2], c[1], c[2]]).replace("{w}/", "")
                              for c in BAD_VALUES])  # fmt: skip
def test_a_value_out_of_range_is_refused_before_anything_is_touched(capsys, w, argv, option,
                                                                    value):  # fmt: skip
    before = digests(w)
    result = run(capsys, expand(argv, w))
    assert result.code == 2, result
    assert option in result.err[-1] and value in result.err[-1], result.err
    assert digests(w) == before  # nothing made (no new folder, no file), nothing changed


# -- 2. nothing is overwritten without --force ----------------------------------------------------
NO_OVERWRITE = [
    # (id, argv, the path that must be named and left as it was)
    ("export-tum onto a file", ["dataset", "export-tum", "{w}/session", "{w}/existing.tum"],
     "existing.tum"),
    ("camera preview onto a file", ["camera", "preview", "--sim", "--out", "{w}/existing.png"],
     "existing.png"),
    ("calibrate board onto a file", ["calibrate", "board", "--out", "{w}/existing.pdf"],
     "existing.pdf"),
    ("tracker --csv onto a file",
     ["tracker", "--sim", "--seconds", "1", "--quiet", "--csv", "{w}/existing.csv"],
     "existing.csv"),
    ("dataset info --plot onto a file", ["dataset", "info", "{w}/session", "--plot",
                                         "{w}/existing.png"], "existing.png"),
    ("truth-calibration into a non-empty folder",
     ["sim", "truth-calibration", "--out", "{w}/calib"], "calib"),
    ("truth-calibration onto a file", ["sim", "truth-calibration", "--out", "{w}/existing.tum"],
     "existing.tum"),
    ("record into a session", ["record", "--sim", "--seconds", "1", "--calib", "{w}/calib",
                               "--out", "{w}/session"], "session"),
    ("export-bag into a folder", ["dataset", "export-bag", "{w}/session", "--out", "{w}/calib"],
     "calib"),
    # refused before the images are read (they do not decode: the message would name them)
    ("calibrate stereo into a non-empty folder",
     ["calibrate", "stereo", "--images", "{w}/garbage", "--board", "{board}", "--out", "{w}/calib"],
     "calib"),
    ("calibrate handeye into a non-empty folder",
     ["calibrate", "handeye", "--images", "{w}/garbage", "--board", "{board}", "--tracker",
      "{w}/existing.csv", "--stereo", "{w}/calib/stereo.yaml", "--out", "{w}/calib"], "calib"),
    ("train into a non-empty folder", ["train", "depth-pose", "--data", "{w}/session", "--out",
                                       "{w}/calib"], "calib"),
    # refused before the checkpoint is read (it is not one: the message would name it)
    ("evaluate into a non-empty folder", ["evaluate", "--data", "{w}/session", "--seg",
                                          "{w}/existing.pt", "--out", "{w}/calib"], "calib"),
    ("export onto a model file", ["export", "{w}/run/best.pt", "--out", "{w}/existing.onnx"],
     "existing.onnx"),
    ("fuse into a non-empty folder", ["fuse", "{w}/session", "--out", "{w}/calib"], "calib"),
    # refused before the render cache or any device (a cache elsewhere would be rendered)
    ("live into a non-empty folder", ["live", "--sim", "--cache", "{w}/cache", "--out",
                                      "{w}/calib"], "calib"),
]  # fmt: skip


@pytest.mark.parametrize(("argv", "target"), [c[1:] for c in NO_OVERWRITE],
                         ids=[c[0] for c in NO_OVERWRITE])  # fmt: skip
def test_nothing_is_overwritten_without_force(capsys, request, w, argv, target):
    with_run(request, w, argv)
    before = digests(w)
    result = run(capsys, expand(argv, w))
    assert result.code in (1, 2), result
    assert len(result.err) == 1 and str(w / target) in result.err[0], result.err
    assert "--force" in result.err[0] or "never" in result.err[0] or "empty" in result.err[0]
    assert digests(w) == before


# -- 3. --force never removes an input, nor anything the command did not write --------------------
@pytest.fixture(scope="module")
def views(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Seven rendered pairs of the default checkerboard (calibrate stereo needs six)."""
    folder = tmp_path_factory.mktemp("views")
    save_sim_folder(folder, simulate(load_board(DEFAULT_BOARD), n_views=7, n_heldout=0))
    return folder


def stereo(images: str, out: str) -> list[str]:
    return ["calibrate", "stereo", "--images", images, "--board", "{board}", "--out", out,
            "--force"]  # fmt: skip


def _earlier_output_and_notes(w: Path) -> None:
    out = w / "cal"
    out.mkdir()
    (out / "summary.txt").write_text("stereo (pinhole): an earlier calibration\n")
    (out / "notes.txt").write_text("the user's\n")


def _foreign_summary(w: Path) -> None:
    (w / "cal").mkdir()
    (w / "cal" / "summary.txt").write_text("the user's own summary\n")


def _stereo_folder(w: Path) -> None:
    (w / "cal").mkdir()
    shutil.copy(w / "calib" / "stereo.yaml", w / "cal" / "stereo.yaml")
    (w / "cal" / "summary.txt").write_text("stereo (pinhole): 7/7 views\n")


FORCE = [
    # (setup, argv, exit status, texts of the one stderr line when refused, files to keep)
    pytest.param(None, stereo("{w}/images", "{w}/images"), 0, (), ("images/left_000.png",),
                 id="stereo --out the images folder", marks=pytest.mark.slow),
    pytest.param(None, stereo("{w}/images", "{w}"), 0, (), ("images/left_000.png", "calib"),
                 id="stereo --out a parent of the images", marks=pytest.mark.slow),
    pytest.param(_earlier_output_and_notes, stereo("{w}/images", "{w}/cal"), 0, (),
                 ("cal/notes.txt",), id="stereo --out its earlier output, with the user's notes",
                 marks=pytest.mark.slow),
    pytest.param(None, stereo("{w}/images", "{w}/existing.tum"), 1,
                 ("existing.tum", "not a folder"), (), id="stereo --out a file"),
    pytest.param(_foreign_summary, stereo("{w}/images", "{w}/cal"), 1,
                 ("cal/summary.txt", "not written by this command"), (),
                 id="stereo --out a folder with the user's summary.txt"),
    pytest.param(_stereo_folder,
                 ["calibrate", "handeye", "--images", "{w}/images", "--board", "{board}",
                  "--tracker", "{w}/images/tracker.csv", "--stereo", "{w}/cal/stereo.yaml",
                  "--out", "{w}/cal", "--force"], 1,
                 ("cal/summary.txt", "not written by this command"), (),
                 id="handeye --out the stereo folder (its summary.txt is stereo's)"),
    pytest.param(None, ["calibrate", "handeye", "--images", "{w}/images", "--board", "{board}",
                        "--tracker", "{w}/images/tracker.csv", "--stereo", "{w}/calib/stereo.yaml",
                        "--out", "{w}/images/frames.csv", "--force"], 1,
                 ("frames.csv", "not a folder"), (), id="handeye --out an input file"),
]  # fmt: skip


@pytest.mark.parametrize(("setup", "argv", "code", "message", "kept"), FORCE)
def test_force_never_removes_an_input_nor_what_the_command_did_not_write(
    capsys, request, w, setup, argv, code, message, kept
):
    if code == 0:  # the command calibrates: on rendered views
        shutil.copytree(request.getfixturevalue("views"), w / "images")
    else:  # it is refused before any image is read
        shutil.copytree(w / "garbage", w / "images")
        for name in ("frames.csv", "tracker.csv"):
            (w / "images" / name).write_text("name,t_ns\n")
    if setup is not None:
        setup(w)
    before = digests(w / "images", w / "calib", w / "existing.tum", *(w / name for name in kept))
    result = run(capsys, expand(argv, w))
    assert result.code == code, result
    if code:
        assert len(result.err) == 1 and all(m in result.err[0] for m in message), result.err
    else:
        out = Path(expand(argv, w)[argv.index("--out") + 1])
        assert (out / "stereo.yaml").is_file() and (out / "summary.txt").is_file()
    after = digests(w)
    assert {path: after.get(path) for path in before} == before  # each input and kept file


# -- 4. unclear failures: one line naming the file, field or value, non-zero --------------------
def _truncated_stereo_yaml(w: Path) -> None:
    data = (w / "calib" / "stereo.yaml").read_bytes()
    (w / "calib" / "stereo.yaml").write_bytes(data[: len(data) // 2])


def _no_stereo_yaml(w: Path) -> None:
    (w / "calib" / "stereo.yaml").unlink()


def _garbage_manifest(w: Path) -> None:
    (w / "session" / "session.json").write_text("garbage{\n")


def _empty_folder(w: Path) -> None:
    (w / "empty").mkdir()


def _manifest_path_outside(w: Path) -> None:
    set_manifest(w / "session", lambda m: m["files"].update({"../x.csv": m["files"]["sync.csv"]}))


def link_outside(session: Path, name: str) -> Path:
    """Move `name` (a file or folder of `session`) to ``outside/`` beside it and leave a
    symbolic link to it in its place; where it now is."""
    target = session.parent / "outside" / name
    target.parent.mkdir(parents=True, exist_ok=True)
    (session / name).rename(target)
    (session / name).symlink_to(target)
    return target


def _sync_csv_outside(w: Path) -> None:
    link_outside(w / "session", "sync.csv")


def _left_folder_outside(w: Path) -> None:
    link_outside(w / "session", "left")


def _killed_session(w: Path) -> None:
    as_recording(w / "session")


def _interrupted_session(w: Path) -> None:
    write_manifest(w / "session", read_manifest(w / "session").with_(
        state="interrupted", reason="No space left on device", files={}))  # fmt: skip


def _garbage_run(w: Path) -> None:
    (w / "garbage-run").mkdir()
    (w / "garbage-run" / "checkpoint.pt").write_text("not a checkpoint\n")


def _checkpoint_that_does_not_fit(w: Path) -> None:
    """A checkpoint written as training writes one, whose seg weights are of no seg net."""
    import torch

    from inference.train.checkpoint import save_checkpoint

    save_checkpoint(w / "unfit.pt", {
        "kind": "seg", "profile": "realtime", "config": {}, "run_id": "unfit", "epoch": 1,
        "step": 1, "models": {"seg": {"weight": torch.zeros(3)}}, "optimizer": {},
        "scheduler": {}, "rng": torch.get_rng_state(), "history": [], "data": [],
    })  # fmt: skip


def _truncated_images(suffix: str) -> Callable[[Path], None]:
    def make(w: Path) -> None:
        folder = w / "cut"
        folder.mkdir()
        rng = np.random.default_rng(0)
        for name in ("left_0", "right_0", "left_1", "right_1"):
            cv2.imwrite(
                str(folder / f"{name}{suffix}"), rng.integers(0, 255, (96, 96, 3), np.uint8)
            )
        data = (folder / f"right_1{suffix}").read_bytes()
        (folder / f"right_1{suffix}").write_bytes(data[: len(data) // 2])

    return make


ONE_LINE = [
    # (id, setup, argv, texts of the one stderr line)
    ("record with a truncated stereo.yaml", _truncated_stereo_yaml,
     ["record", "--sim", "--seconds", "1", "--calib", "{w}/calib", "--out", "{w}/new"],
     ("calib/stereo.yaml", "not OpenCV YAML")),
    ("record without stereo.yaml", _no_stereo_yaml,
     ["record", "--sim", "--seconds", "1", "--calib", "{w}/calib", "--out", "{w}/new"],
     ("calib/stereo.yaml: missing",)),
    ("record with a file as the calibration folder", None,
     ["record", "--sim", "--seconds", "1", "--calib", "{w}/existing.tum", "--out", "{w}/new"],
     ("existing.tum", "not found")),
    ("handeye with a truncated stereo.yaml", _truncated_stereo_yaml,
     ["calibrate", "handeye", "--sim", "--stereo", "{w}/calib/stereo.yaml", "--out", "{w}/new"],
     ("calib/stereo.yaml", "not OpenCV YAML")),
    ("export-tum of a garbage manifest", _garbage_manifest,
     ["dataset", "export-tum", "{w}/session", "{w}/new.tum"], ("session.json", "not valid JSON")),
    ("export-tum of an empty folder", _empty_folder,
     ["dataset", "export-tum", "{w}/empty", "{w}/new.tum"], ("empty/session.json", "missing")),
    ("export-tum of a manifest naming a path outside", _manifest_path_outside,
     ["dataset", "export-tum", "{w}/session", "{w}/new.tum"], ("../x.csv", "leaves the session")),
    ("info of a garbage manifest", _garbage_manifest, ["dataset", "info", "{w}/session"],
     ("session.json", "not valid JSON")),
    ("export-bag of a garbage manifest", _garbage_manifest,
     ["dataset", "export-bag", "{w}/session", "--out", "{w}/new"], ("session.json",)),
    ("camera preview to a .txt", None, ["camera", "preview", "--sim", "--out", "{w}/new.txt"],
     ("new.txt", "PNG")),
    ("camera preview into a missing folder", None,
     ["camera", "preview", "--sim", "--out", "{w}/nowhere/new.png"], ("nowhere", "does not exist")),
    ("calibrate on a truncated JPEG", _truncated_images(".jpg"),
     ["calibrate", "stereo", "--images", "{w}/cut", "--board", "{board}", "--out", "{w}/new"],
     ("cut/right_1.jpg", "truncated JPEG")),
    ("calibrate on a truncated PNG", _truncated_images(".png"),
     ["calibrate", "stereo", "--images", "{w}/cut", "--board", "{board}", "--out", "{w}/new"],
     ("cut/right_1.png", "truncated PNG")),
    ("tracker --csv into a missing folder", None,
     ["tracker", "--sim", "--csv", "{w}/nowhere/new.csv"], ("nowhere", "does not exist")),
    # an error no handler catches reaches the edge in `main`: still one line, naming the file
    ("calibrate board into a file's folder", None,
     ["calibrate", "board", "--out", "{w}/existing.tum/board.png"], ("existing.tum",)),
    ("calibrate --save-views without --sim", None,
     ["calibrate", "stereo", "--images", "{w}/garbage", "--board", "{board}", "--out", "{w}/new",
      "--save-views", "{w}/saved"], ("--save-views", "only with --sim")),
    # sessions whose recorder did not finish: refused until repaired
    *[(f"{export[1]} of {kind} session", setup, export,
       ("session:", text, "not repaired", "dataset repair", "--allow-interrupted"))
      for kind, setup, text in (("a killed", _killed_session, "state recording"),
                                ("an interrupted", _interrupted_session,
                                 "interrupted (No space left on device)"))
      for export in (["dataset", "export-tum", "{w}/session", "{w}/new.tum"],
                     ["dataset", "export-bag", "{w}/session", "--out", "{w}/new"])],
    # symbolic links out of the session: never followed
    ("export-tum of a session whose sync.csv links outside", _sync_csv_outside,
     ["dataset", "export-tum", "{w}/session", "{w}/new.tum"],
     ("session/sync.csv: a symbolic link to", "outside/sync.csv", "never follows")),
    ("export-bag of a session whose left folder links outside", _left_folder_outside,
     ["dataset", "export-bag", "{w}/session", "--out", "{w}/new"],
     ("session/left: a symbolic link to", "outside/left", "never follows")),
    ("info of a session whose left folder links outside", _left_folder_outside,
     ["dataset", "info", "{w}/session"],
     ("session/left: a symbolic link to", "outside/left", "the dataset reader never follows")),
    ("train on a session whose left folder links outside", _left_folder_outside,
     ["train", "seg", "--data", "{w}/session", "--out", "{w}/new"],
     ("session/left: a symbolic link to", "the dataset reader never follows")),
    # the inference commands: checkpoints and sessions that are not what they should be
    ("train on a missing session", None,
     ["train", "depth-pose", "--data", "{w}/nowhere", "--out", "{w}/new"],
     ("nowhere/session.json", "missing")),
    ("train on a folder that is no session", None,
     ["train", "seg", "--data", "{w}/calib", "--out", "{w}/new"], ("calib/session.json",)),
    ("train on a session too short to split", None,
     ["train", "seg", "--data", "{w}/session", "--out", "{w}/new"], ("validation split",)),
    ("train --resume of a garbage checkpoint", _garbage_run,
     ["train", "seg", "--resume", "{w}/garbage-run"],
     ("garbage-run/checkpoint.pt", "not a readable checkpoint")),
    ("train --resume of a seg run as depth-pose", None,
     ["train", "depth-pose", "--resume", "{w}/run"],
     ("run/checkpoint.pt", "a seg checkpoint, not depth-pose")),
    ("evaluate with a garbage checkpoint", None,
     ["evaluate", "--data", "{w}/session", "--seg", "{w}/existing.pt", "--out", "{w}/new"],
     ("existing.pt", "not a readable checkpoint")),
    ("evaluate with a missing checkpoint", None,
     ["evaluate", "--data", "{w}/session", "--seg", "{w}/nowhere.pt", "--out", "{w}/new"],
     ("nowhere.pt", "no such checkpoint")),
    ("evaluate with a seg checkpoint as depth-pose", None,
     ["evaluate", "--data", "{w}/session", "--depth-pose", "{w}/run/best.pt", "--out", "{w}/new"],
     ("run/best.pt", "a seg checkpoint, not depth-pose")),
    ("evaluate with weights of no net", _checkpoint_that_does_not_fit,
     ["evaluate", "--data", "{w}/session", "--seg", "{w}/unfit.pt", "--out", "{w}/new"],
     ("unfit.pt", "models.seg", "does not fit")),
    ("evaluate on a missing session", None,
     ["evaluate", "--data", "{w}/nowhere", "--seg", "{w}/run/best.pt", "--out", "{w}/new"],
     ("nowhere/session.json", "missing")),
    ("export a garbage checkpoint", None, ["export", "{w}/existing.pt", "--out", "{w}/new.onnx"],
     ("existing.pt", "not a readable checkpoint")),
    ("export to a .txt", None, ["export", "{w}/run/best.pt", "--out", "{w}/new.txt"],
     ("new.txt", ".onnx")),
    ("export a net the checkpoint has not", None,
     ["export", "{w}/run/best.pt", "--out", "{w}/new.onnx", "--net", "depth"],
     ("run/best.pt", "no depth net")),
    ("export with a parity session that is no session", None,
     ["export", "{w}/run/best.pt", "--out", "{w}/new.onnx", "--parity-session", "{w}/calib"],
     ("calib/session.json", "missing")),
    ("fuse a missing session", None, ["fuse", "{w}/nowhere", "--out", "{w}/new"],
     ("nowhere", "no such session")),
    ("fuse a folder that is no session", None, ["fuse", "{w}/calib", "--out", "{w}/new"],
     ("calib/session.json", "missing")),
    ("fuse onto a file", None, ["fuse", "{w}/session", "--out", "{w}/existing.tum"],
     ("existing.tum", "not a folder")),
    ("fuse --voxel-mm beyond the volume's bound", None,
     ["fuse", "{w}/session", "--out", "{w}/new", "--voxel-mm", "50"], ("voxel_mm", "50")),
]  # fmt: skip


@pytest.mark.parametrize(("setup", "argv", "message"), [c[1:] for c in ONE_LINE],
                         ids=[c[0] for c in ONE_LINE])  # fmt: skip
def test_a_bad_input_is_one_line_naming_it(capsys, request, w, setup, argv, message):
    with_run(request, w, argv)
    if setup is not None:
        setup(w)
    before = digests(w)
    result = run(capsys, expand(argv, w))
    assert result.code in (1, 2), result
    assert len(result.err) == 1 and all(m in result.err[0] for m in message), result.err
    assert digests(w) == before


# -- 5. repair keeps what it can read, keeps the original, refuses what it would lose -----------
def _unknown_key(m: dict) -> None:
    m["extra"] = 1


def _digest_outside(m: dict) -> None:
    m["files"]["../tracker.csv"] = m["files"].pop("tracker.csv")


def _calibration_digest_outside(m: dict) -> None:
    m["calibration"]["../stereo.yaml"] = m["calibration"].pop("stereo.yaml")


def _settings_not_a_table(m: dict) -> None:
    m["settings"] = 5


def _newer_schema(m: dict) -> None:
    m["schema_version"] = 2


REPAIR = [
    # (damage, exit status, text of the one stderr line when refused)
    pytest.param(_unknown_key, 0, (), id="an unknown key"),
    pytest.param(_digest_outside, 0, (), id="a file digest naming a path outside"),
    pytest.param(_calibration_digest_outside, 1, ("calibration['../stereo.yaml']", "lose"),
                 id="a calibration digest naming a path outside"),
    pytest.param(_settings_not_a_table, 1, ("field settings", "lose settings"),
                 id="settings that do not read"),
    pytest.param(_newer_schema, 1, ("schema_version", "nothing of it reads"),
                 id="a newer schema"),
]  # fmt: skip


@pytest.mark.parametrize(("damage", "code", "message"), REPAIR)
def test_repair_keeps_what_it_can_read_and_refuses_what_it_would_lose(capsys, w, damage, code,
                                                                      message):  # fmt: skip
    session = w / "session"
    intact = json.loads((session / "session.json").read_text())
    set_manifest(session, damage)
    damaged = (session / "session.json").read_bytes()
    data = digests(*(p for p in session.iterdir() if p.name != "session.json"))
    result = run(capsys, ["dataset", "repair", str(session)])
    assert result.code == code, result
    assert digests(*(p for p in session.iterdir() if not p.name.startswith("session.json"))) == data
    if code:
        assert len(result.err) == 1 and all(m in result.err[0] for m in message), result.err
        assert (session / "session.json").read_bytes() == damaged
        assert not (session / "session.json.orig-1").exists()
        return
    assert (session / "session.json.orig-1").read_bytes() == damaged
    repaired = json.loads((session / "session.json").read_text())
    assert repaired.pop("repaired")["manifest"]["original"] == "session.json.orig-1"
    # settings, devices, software, calibration digests, times, state: all as recorded
    assert repaired == {key: value for key, value in intact.items() if key != "repaired"}
    assert run(capsys, ["dataset", "check", str(session)]).code == 0


# -- 6. check's advice and repair agree -----------------------------------------------------------
def _complete_with_a_garbage_line(session: Path) -> None:
    garbage_line(session)


def _recording_with_a_garbage_line(session: Path) -> None:
    as_recording(session)
    garbage_line(session)


def _recording_with_a_garbage_tracker_line(session: Path) -> None:
    as_recording(session)
    garbage_line(session, "tracker.csv")


def _killed(session: Path) -> None:
    """Killed between appends: the last two frames not indexed, a torn last row."""
    as_recording(session)
    for name in ("frames.csv", "sync.csv"):
        lines = (session / name).read_text().splitlines(keepends=True)
        (session / name).write_text("".join(lines[:-2]) + lines[-2][:5])


def _damaged_manifest(session: Path) -> None:
    set_manifest(session, _unknown_key)


def _linked_outside(session: Path) -> None:
    link_outside(session, "sync.csv")


AGREE = [
    # (damage, repair fixes it, text check names)
    pytest.param(_complete_with_a_garbage_line, False, "frames.csv: line 3",
                 id="closed, garbage line"),
    pytest.param(_recording_with_a_garbage_line, False, "frames.csv: line 3",
                 id="not closed, garbage line"),
    pytest.param(_recording_with_a_garbage_tracker_line, False, "tracker.csv: line 3",
                 id="not closed, garbage tracker line"),
    pytest.param(_killed, True, "not indexed", id="killed"),
    pytest.param(_damaged_manifest, True, "unknown keys ['extra']", id="an unknown key"),
    pytest.param(_linked_outside, False, "sync.csv: a symbolic link to",
                 id="a file linked outside"),
]  # fmt: skip


@pytest.mark.parametrize(("damage", "fixable", "named"), AGREE)
def test_check_advises_what_repair_does(capsys, w, damage, fixable, named):
    session = w / "session"
    damage(session)
    check = run(capsys, ["dataset", "check", str(session)])
    assert named in check.out, check.out
    advice = [line for line in check.out.splitlines() if "`arthromap dataset repair`" in line]
    assert len(advice) == 1, check.out
    before = digests(session)
    result = run(capsys, ["dataset", "repair", str(session)])
    if not fixable:
        assert "cannot fix this: " in advice[0] and check.code == 1
        reason = advice[0].split("cannot fix this: ", 1)[1]
        assert result.code == 1 and result.err == [f"error: {reason}"], result
        assert digests(session) == before  # refused before touching anything
    else:
        assert "cannot" not in advice[0]
        assert result.code == 0, result
        assert run(capsys, ["dataset", "check", str(session)]).code == 0


def test_check_names_each_link_out_of_the_session_and_where_it_points(capsys, w):
    session = w / "session"
    targets = {"right": link_outside(session, "right"),
               "tracker.csv": link_outside(session, "tracker.csv")}  # fmt: skip
    (session / "poses-again.tum").symlink_to(session / "poses.tum")  # inside: no problem
    result = run(capsys, ["dataset", "check", str(session)])
    problems = [line for line in result.out.splitlines() if line.startswith("PROBLEM")]
    assert result.code == 1
    assert problems == [
        f"PROBLEM: {session / name}: a symbolic link to {target.resolve()}, outside the session"
        for name, target in sorted(targets.items())
    ]


# -- 7. how a recording ended goes with its exports -----------------------------------------------
EXPORTS = [
    pytest.param(["dataset", "export-tum", "{w}/session", "{w}/out.tum"], id="export-tum"),
    pytest.param(["dataset", "export-bag", "{w}/session", "--out", "{w}/out.bag"],
                 id="export-bag"),
]  # fmt: skip


@pytest.mark.parametrize("argv", EXPORTS)
def test_a_killed_session_is_exported_when_allowed_or_once_repaired(capsys, w, argv):
    _killed_session(w)
    assert run(capsys, expand(argv, w)).code == 1  # refused: see the one-line cases
    allowed = run(capsys, expand([*argv, "--allow-interrupted"], w))
    assert allowed.code == 0 and "the session: state recording" in allowed.out, allowed
    out = Path(expand(argv, w)[-1])
    shutil.rmtree(out) if out.is_dir() else out.unlink()
    assert run(capsys, ["dataset", "repair", str(w / "session")]).code == 0
    repaired = run(capsys, expand(argv, w))
    assert repaired.code == 0 and "the session: interrupted (" in repaired.out, repaired
    assert "), repaired" in repaired.out


# -- 8. a reader that went away: no traceback -----------------------------------------------------
@pytest.mark.parametrize(
    "reply_arrived",
    [True, False],
    ids=["killed with a reply unread", "killed with a request unanswered"],
)
def test_the_simulator_process_exits_quietly_when_its_parent_is_killed(reply_arrived):
    """The parent's end of the control socket closes as the kernel closes it when the parent
    is killed: with the child's reply unread (the child's next read is a reset), or before it
    could be sent (the child's write fails)."""
    ours, theirs = socket.socketpair()
    child = subprocess.Popen([sys.executable, "-m", "hw.ndi.sim_process", str(theirs.fileno())],
                             pass_fds=(theirs.fileno(),), cwd=ROOT, stderr=subprocess.PIPE,
                             env={**os.environ, "PYTHONPATH": str(ROOT)})  # fmt: skip
    theirs.close()
    conn = Connection(ours.detach())
    assert conn.recv() == ("booted", None)
    conn.send(("serve", (ModelConfig(), FaultRates(), 0, time.monotonic_ns())))
    assert conn.recv()[0] == "ready"
    conn.send(("stats", ()))
    if reply_arrived:
        assert conn.poll(60)  # it stays unread
    conn.close()
    _, stderr = child.communicate(timeout=60)
    assert stderr == b"" and child.returncode == 0, stderr.decode()


def test_a_command_whose_output_is_no_longer_read_exits_quietly():
    process = subprocess.Popen(
        [sys.executable, "-m", "arthromap", "tracker", "--sim", "--tools", "1", "--seconds", "30"],
        cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )  # fmt: skip
    process.stdout.readline()
    process.stdout.close()  # as `| head -1` does
    _, stderr = process.communicate(timeout=60)
    assert stderr == b"", stderr.decode()
    assert process.returncode == 128 + signal.SIGPIPE
