"""One tracker-log format: what `arthromap tracker --csv` writes and a session's tracker.csv are
the rows of `hw.ndi.sample_csv`, read by the one reader (`capture.layout.read_tracker_log`) that
`dataset check`, `sync offset SESSION` and `calibrate handeye --tracker` all use."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from arthromap.cli import main
from capture import layout
from capture.calibration.inputs import read_tool_track
from capture.session import RecorderConfig, SessionRecorder
from hw.ndi.sample_csv import HEADER, format_row
from tests.capture.support import sample


def test_a_tracker_csv_log_reads_as_a_session_log(tmp_path: Path, capsys) -> None:
    out = tmp_path / "samples.csv"
    argv = ["tracker", "--sim", "--tools", "2", "--seconds", "1", "--quiet", "--csv", str(out)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    counts = {int(h, 16): int(n) for h, n in re.findall(r"handle ([0-9A-F]{2}): (\d+) frames",
                                                       printed)}  # fmt: skip
    log = layout.read_tracker_log(out)
    assert {h: int(np.sum(log.handle == h)) for h in counts} == counts and len(counts) == 2
    assert log.valid.all() and np.all(np.diff(log.t_ns) >= 0)  # in arrival order
    T = log.T_world_sensor
    assert np.allclose(T[:, :3, :3] @ T[:, :3, :3].transpose(0, 2, 1), np.eye(3), atol=1e-6)
    assert np.all(np.abs(T[:, 2, 3] + 250) < 30)  # the tools sweep ~250 mm from the generator
    track = read_tool_track(out, "b")  # the second tool, by its handle 0B
    assert track.handle == "0B" and len(track.t_ns) == counts[0x0B]
    assert np.array_equal(track.T_world_sensor, T[log.handle == 0x0B])


def test_the_recorder_writes_the_rows_tracker_csv_writes(tmp_path: Path) -> None:
    samples = [sample(j) for j in range(5)]
    with SessionRecorder(tmp_path / "s", np.eye(4), config=RecorderConfig(durable=False)) as rec:
        for s in samples:
            rec.add_sample(s)
    text = (tmp_path / "s" / layout.TRACKER_CSV).read_text()
    assert text == HEADER + "".join(format_row(s) for s in samples)
