"""A recording stopped by a signal says so: ``arthromap record`` in its own process
(`tests.capture.stopped_recorder`), sent SIGINT (Ctrl-C) or SIGTERM once frames are indexed,
closes the session `complete` with every frame it recorded, and its manifest names the signal
and the planned and recorded frames; `dataset check`, `dataset info` and the training reader
take it as it is. The stop flag itself (`StopSignals`) is checked in this process.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from arthromap.cli import main
from capture import layout
from capture.calib_files import write_rig_truth
from capture.check import check_session
from capture.dataset import Session
from capture.rig_record import StopSignals
from capture.session import RecordingStop, recording_stop
from capture.session_errors import RecordingStopped
from hw.sim.rig import SimulatedRig

ROOT = Path(__file__).resolve().parents[2]
SIM_SECONDS = 30  # 750 planned frames, at least 37 s of the helper's cheap renders
INDEXED = 5  # frames indexed before the signal is sent


@pytest.fixture(scope="module")
def calib(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_rig_truth(tmp_path_factory.mktemp("calib") / "calib", SimulatedRig().truth)


def indexed(session: Path) -> int:
    try:
        lines = (session / layout.FRAMES_CSV).read_text().splitlines()
    except FileNotFoundError:
        return 0
    return max(0, len(lines) - 1)


def stopped(args: list[str], out: Path, signal_number: int) -> tuple[int, str, str]:
    """Run the helper with `args`, send `signal_number` once `INDEXED` frames are indexed in
    `out`; its exit status, stdout and stderr."""
    process = subprocess.Popen(
        [sys.executable, "-m", "tests.capture.stopped_recorder", *args], cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)}, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    deadline = time.monotonic() + 300  # a loaded machine; the test asserts nothing on time
    while indexed(out) < INDEXED and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    assert process.poll() is None, process.communicate()
    process.send_signal(signal_number)
    printed, err = process.communicate(timeout=300)
    return process.returncode, printed, err


@pytest.mark.slow
def test_a_simulated_recording_stopped_by_a_signal_is_complete_and_says_so(tmp_path, calib, capsys):
    """SIGINT here; SIGTERM takes the same path (its exit status and early stop: below)."""
    number = signal.SIGINT
    out = tmp_path / "session"
    code, printed, err = stopped(["sim", str(out), str(calib), str(SIM_SECONDS)], out, number)
    name = signal.Signals(number).name
    assert code == 128 + number, err
    session = Session(out)  # the training reader takes it
    manifest = session.manifest
    frames = manifest.counts.frames
    assert manifest.state == "complete" and INDEXED <= frames == len(session) < 750
    assert manifest.reason == f"stopped early by {name}: {frames} of 750 planned frames recorded"
    assert manifest.settings["stopped"] == {"signal": name, "planned_frames": 750,
                                            "recorded_frames": frames}  # fmt: skip
    assert recording_stop(manifest, out) == RecordingStop(name, 750, frames)
    assert printed.startswith(f"{out}: complete ({manifest.reason}); {frames} frames"), printed
    report = check_session(out)
    assert report.ok, report.problems
    assert f"{out}: {manifest.reason}" in report.notes
    assert main(["dataset", "info", str(out)]) == 0
    assert f"complete ({manifest.reason})" in capsys.readouterr().out
    assert main(["dataset", "info", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["stopped"] == manifest.settings["stopped"]


@pytest.mark.slow
def test_ctrl_c_ends_a_device_recording_without_seconds_as_planned(tmp_path, calib):
    out = tmp_path / "session"
    code, _, err = stopped(["config", str(out), str(calib)], out, signal.SIGINT)
    assert code == 0, err
    manifest = Session(out).manifest
    frames = manifest.counts.frames
    assert manifest.state == "complete" and frames >= INDEXED
    assert manifest.settings["stopped"] == {"signal": "SIGINT", "planned_frames": None,
                                            "recorded_frames": frames}  # fmt: skip
    assert manifest.reason.startswith(f"stopped by SIGINT after {frames} frames")
    report = check_session(out)
    assert report.ok and not report.notes, report  # nothing early about it


@pytest.mark.slow
def test_sigterm_stops_a_device_recording_with_seconds_early(tmp_path, calib):
    out = tmp_path / "session"
    code, _, err = stopped(["config", str(out), str(calib), "600"], out, signal.SIGTERM)
    assert code == 128 + signal.SIGTERM, err
    stop = recording_stop(Session(out).manifest, out)
    assert stop is not None and stop.early and stop.signal == "SIGTERM"
    assert stop.planned_frames == 600 * 25 and stop.recorded_frames >= INDEXED


def test_the_first_signal_asks_to_stop_and_a_second_interrupts_at_once():
    before = signal.getsignal(signal.SIGTERM)
    with StopSignals() as stop:
        assert stop.signal is None
        signal.raise_signal(signal.SIGTERM)
        assert stop.signal == "SIGTERM"
        with pytest.raises(RecordingStopped) as raised:
            signal.raise_signal(signal.SIGINT)
        assert raised.value.signal == "SIGINT" and isinstance(raised.value, KeyboardInterrupt)
    assert signal.getsignal(signal.SIGTERM) is before
