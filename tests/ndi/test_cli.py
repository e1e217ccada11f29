"""`arthromap tracker` and `arthromap sim tracker`, as a user runs them."""

from __future__ import annotations

import csv
import signal
import subprocess
import sys

import pytest

from arthromap.cli import main
from hw.ndi.tracker import Tracker
from tests.ndi.support import FAST, collect


def test_help_is_fast_and_loads_no_heavy_library() -> None:
    code = ("import sys\nfrom arthromap.cli import main\ntry:\n    main(['--help'])\n"
            "except SystemExit:\n    pass\n"
            "print([m for m in ('torch', 'open3d', 'onnxruntime', 'cv2', 'scipy') "
            "if m in sys.modules])")  # fmt: skip
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=30, check=True)  # fmt: skip
    assert "tracker" in result.stdout and "sim" in result.stdout
    assert result.stdout.strip().splitlines()[-1] == "[]"


def test_sim_tracker_prints_its_path_first_and_serves_the_driver() -> None:
    process = subprocess.Popen(
        [sys.executable, "-X", "faulthandler", "-m", "arthromap", "sim", "tracker", "--tools", "2"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        # Ctrl-C as in a terminal, even when this runs in the background (a shell's `&` starts
        # jobs with SIGINT ignored, and Python then installs no KeyboardInterrupt handler).
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # fmt: skip
    try:
        path = process.stdout.readline().strip()
        assert path.endswith("/tty")
        with Tracker(path, FAST) as tracker:
            assert len(tracker.tools) == 2
            samples = collect(tracker, 20)
        assert all(s.valid for s in samples)
    finally:
        process.send_signal(signal.SIGINT)
        try:
            _, stderr = process.communicate(timeout=30)
        except subprocess.TimeoutExpired:  # say where it hung
            process.send_signal(signal.SIGABRT)  # faulthandler prints every thread's stack
            _, stderr = process.communicate(timeout=10)
            pytest.fail(f"the simulator did not stop within 30 s of SIGINT:\n{stderr}")
    assert process.returncode == 0
    assert "commands" in stderr


def test_tracker_command_streams_to_csv_and_summarises(tmp_path, capsys) -> None:
    out = tmp_path / "samples.csv"
    status = main(["tracker", "--sim", "--tools", "2", "--seconds", "1.5", "--csv", str(out)])
    printed = capsys.readouterr().out
    assert status == 0
    assert "handle 0A: type 0A000000  serial 3AC00010" in printed
    assert "lost frames:" in printed and "pose vs ground truth" in printed
    rows = list(csv.DictReader(out.open()))
    counts = {h: sum(r["handle"] == h for r in rows) for h in ("0A", "0B")}
    assert f"handle 0A: {counts['0A']} frames" in printed
    assert 45 <= counts["0A"] <= 70  # ~40 Hz for 1.5 s
    assert {r["status"] for r in rows} == {"VALID"}
    assert abs(float(rows[0]["tz_mm"]) + 250) < 30


def test_tracker_command_names_a_bad_port(capsys) -> None:
    assert main(["tracker", "--port", "/dev/no-such-aurora", "--seconds", "1"]) == 1
    assert "/dev/no-such-aurora" in capsys.readouterr().err


def test_sim_tracker_rejects_unknown_faults(capsys) -> None:
    assert main(["sim", "tracker", "--faults", "gremlins=1"]) == 2
    assert "gremlins" in capsys.readouterr().err
