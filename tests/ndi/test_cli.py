"""`arthromap tracker` and `arthromap sim tracker`, as a user runs them."""

from __future__ import annotations

import csv
import re
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from arthromap.cli import main
from hw.ndi.sample_csv import parse_row
from hw.ndi.tracker import Tracker
from tests.ndi.support import FAST, collect


def test_help_is_fast_and_loads_no_heavy_library() -> None:
    code = ("import sys\nfrom arthromap.cli import main\ntry:\n    main(['--help'])\n"
            "except SystemExit:\n    pass\n"
            "print([m for m in ('torch', 'open3d', 'onnxruntime', 'cv2', 'scipy', 'pyigtl') "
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


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _stamp_ns(message) -> int:
    """The host time (ns) `message` carries, to within 1 ns (pyigtl truncates the 64-bit
    fraction of a second to whole ns, and the float seconds on the way back)."""
    return round(message.timestamp * 1e9)


def _received(messages, device: str, t_ns: int) -> bool:
    return any(m.device_name == device and abs(_stamp_ns(m) - t_ns) <= 1 for m in messages)


def test_tracker_command_serves_each_tools_pose_over_openigtlink(tmp_path, capsys) -> None:
    """pyigtl's client (3D Slicer's side) gets TRANSFORM Tool<handle> messages whose matrices
    and host times are the samples the --csv log holds, up to the last of each tool."""
    import pyigtl

    out, port = tmp_path / "samples.csv", _free_port()
    client = pyigtl.OpenIGTLinkClient("127.0.0.1", port)  # connects once the server is up
    received: list[pyigtl.MessageBase] = []
    running = threading.Event()
    running.set()

    def poll() -> None:  # the client keeps the newest message of each device: take them often
        while running.is_set():
            received.extend(client.get_latest_messages())
            time.sleep(0.002)

    poller = threading.Thread(target=poll)
    poller.start()
    try:
        status = main(["tracker", "--sim", "--tools", "2", "--seconds", "2", "--quiet",
                       "--csv", str(out), "--igtl", str(port)])  # fmt: skip
        running.clear()
        poller.join()
        samples = [parse_row(row) for row in list(csv.reader(out.open()))[1:]]
        last = {s.handle: s.t_ns for s in samples if s.valid}
        deadline = time.monotonic() + 60  # a guard against a hang: the last ones were sent
        while not all(_received(received, f"Tool{h:02X}", t) for h, t in last.items()):
            assert time.monotonic() < deadline, f"the last poses did not arrive: {last}"
            received.extend(client.get_latest_messages())
            time.sleep(0.01)
    finally:
        running.clear()
        poller.join()
        client.stop()
    printed = capsys.readouterr().out
    assert status == 0 and len(last) == 2
    by_key = {(f"Tool{s.handle:02X}", s.t_ns): s for s in samples if s.valid}
    for message in received:
        assert message.message_type == "TRANSFORM"
        # stamped with the sample's host time (to the ns) and matched to its CSV row by it
        key = next((k for k in ((message.device_name, _stamp_ns(message) + d) for d in (0, 1, -1))
                    if k in by_key), None)  # fmt: skip
        assert key is not None, f"{message.device_name} at {message.timestamp} s: no such sample"
        T = by_key[key].T_world_sensor
        # float32 on the wire: its rounding of the sample's pose, to 1e-6 mm
        np.testing.assert_allclose(message.matrix, T.astype(np.float32), rtol=0, atol=1e-6)
        assert np.abs(message.matrix - T).max() <= 2**-24 * np.abs(T).max()
    summary = re.search(r"igtl 127\.0\.0\.1:(\d+): 1 clients, (\d+) messages sent, (\d+) "
                        r"skipped for newer ones, (\d+) not delivered", printed)  # fmt: skip
    assert summary is not None, printed
    sent, skipped, dropped = map(int, summary.groups()[1:])
    assert int(summary.group(1)) == port
    assert len({(m.device_name, m.timestamp) for m in received}) <= sent <= len(by_key)
    assert skipped <= dropped


def test_tracker_command_refuses_a_port_in_use_before_the_tracker(tmp_path, capsys) -> None:
    out = tmp_path / "samples.csv"
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        argv = ["tracker", "--sim", "--seconds", "1", "--csv", str(out), "--igtl", str(port)]
        assert main(argv) == 1
    captured = capsys.readouterr()
    assert f"--igtl 127.0.0.1:{port}: cannot listen" in captured.err
    assert "simulated Aurora" not in captured.out and not out.exists()
