"""`arthromap live --replay SESSION`: recorded sessions (``record --sim`` through the real
drivers, with and without truth) played at their recorded pace into the live pipeline: the
poses each frame gets are the recording's, the accounting is exact, a session with truth is
scored, one without is mapped and not scored, and bad input is refused in one line."""

from __future__ import annotations

import json

import numpy as np
import pytest

from capture import layout
from capture.calib_files import RemapRectifier, load_calibration
from inference.live.errors import LiveUsageError
from inference.live.pipeline import LiveConfig
from inference.live.run import run_live
from tests.live.support import SlowObserver, accounting_holds


class PoseLog(SlowObserver):
    """An output that keeps the tracker pose (rectified camera, mm) of each frame fused."""

    name = "poses"

    def __init__(self) -> None:
        super().__init__(0.0)
        self.poses: dict[int, np.ndarray | None] = {}

    def on_frame(self, frame, prediction, T_world_cam) -> None:
        super().on_frame(frame, prediction, T_world_cam)
        self.poses[frame.index] = frame.T_world_cam


def test_a_replay_gives_each_frame_the_pose_the_recording_gave_it(recorded_sessions, tmp_path):
    """The recorded frames and tracker samples at the recorded pace through the live
    synchroniser: each frame's tracker pose equals its recorded sync.csv row (written with 9
    significant digits: to 1e-6 mm and 1e-8 in the rotation), every frame is accounted for
    exactly, and the replay of a simulated session with truth is scored and says what it
    replayed."""
    session = recorded_sessions["truth"]
    poses = PoseLog()
    out = tmp_path / "run"
    figures = run_live(out, LiveConfig(pose="tracker", depth="gt"), replay=session,
                       status=None, progress=None, outputs=(poses,))  # fmt: skip
    assert figures["state"] == "complete", figures["error"]
    accounting_holds(figures)
    frames = layout.read_frames_csv(session)
    assert figures["frames"]["frames_received"] == len(frames) == 30
    assert figures["camera"]["delivered"] == len(frames)
    assert figures["summary"]["input_fps"] == pytest.approx(25.0, rel=0.01)  # the recorded pace
    T_cam_rect = RemapRectifier(load_calibration(session / "calibration")).T_cam_rect
    rows = {row.index: row for row in layout.read_sync_csv(session)}
    index_of = {f.sequence: f.index for f in frames}
    compared = refused = late = 0
    for sequence, T in poses.poses.items():
        row = rows[index_of[sequence]]
        if row.T_world_cam is not None:
            assert T is not None, sequence  # the replay poses every frame the recording posed
            error = np.abs(T - row.T_world_cam @ T_cam_rect)
            assert error[:3, 3].max() < 1e-6 and error[:3, :3].max() < 1e-8, sequence
            compared += 1
        elif T is None:
            refused += 1  # refused alike
        else:
            # a loaded recorder let this frame go before the tracker sample after it had come
            # through its pipe (NO_SAMPLE_AFTER), or held no sample before it when it took it
            # up (NO_SAMPLE_BEFORE, seen once at load 6); the replay takes the arrivals in
            # receipt order and has them
            assert row.reason in ("NO_SAMPLE_AFTER", "NO_SAMPLE_BEFORE"), (sequence, row.reason)
            late += 1
    assert compared + refused + late == len(poses.poses) == figures["frames"]["frames_inferred"]
    assert compared >= len(poses.poses) // 2
    # how many frames a replay fuses at the recorded pace is a figure of the machine's speed
    # (measured with `arthromap live --replay`, not bounded here): frames the recorder refused
    # are refused again or, let go early by a loaded recorder, posed, and every frame is
    # accounted for (above)
    assert figures["summary"]["chamfer_mm"] < 0.15 and figures["summary"]["label_acc"] > 0.95
    replay = figures["about"]["devices"]["replay"]
    assert replay["session"] == str(session) and replay["truth"] and replay["speed"] == 1.0
    assert f"Replay of `{session}`" in (out / "report.md").read_text(encoding="utf-8")


@pytest.mark.slow
def test_a_session_without_truth_replays_to_maps_without_scores(recorded_sessions, tmp_path):
    """``record --sim --no-truth`` (what a real rig records), replayed twice as fast with the
    networks: chunk maps and a report, no scores; truth sources are refused in one line."""
    session = recorded_sessions["no_truth"]
    out = tmp_path / "run"
    figures = run_live(out, LiveConfig(pose="tracker", depth="network"), replay=session,
                       speed=2.0, status=None, progress=None)  # fmt: skip
    assert figures["state"] == "complete", figures["error"]
    accounting_holds(figures)
    assert figures["frames"]["frames_received"] == 30
    assert figures["summary"]["input_fps"] == pytest.approx(50.0, rel=0.02)
    assert figures["evaluation"] is None and "chamfer_mm" not in figures["summary"]
    assert figures["chunks"] and (out / figures["chunks"][0]["files"][0]).is_file()
    report = (out / "report.md").read_text(encoding="utf-8")
    assert "a session without truth) at 2×" in report
    # network depth goes through the depth gate, and the report says so
    assert "depth and labels: network (fused to 24.8 mm, without depth edges" in report
    assert figures["config"]["gate"]["max_depth_mm"] == pytest.approx(24.75, abs=0.01)
    with pytest.raises(LiveUsageError, match=r"need the simulated rig .* or a replayed session "
                       "with truth"):  # fmt: skip
        run_live(tmp_path / "gt", LiveConfig(pose="gt", depth="gt"), replay=session,
                 status=None, progress=None)  # fmt: skip


@pytest.mark.slow
def test_live_replay_on_the_command_line(recorded_sessions, tmp_path, capsys):
    from arthromap.cli import main

    session, out = recorded_sessions["truth"], tmp_path / "run"
    argv = ["live", "--replay", str(session), "--speed", "1.5", "--pose", "gt", "--depth", "gt",
            "--chunk", "5", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0, capsys.readouterr().err
    figures = json.loads((out / "figures.json").read_text(encoding="utf-8"))
    assert figures["about"]["devices"]["replay"]["speed"] == 1.5
    assert sum(chunk["frames"] for chunk in figures["chunks"]) == figures["frames"]["frames_fused"]
    assert all(chunk["frames"] <= 5 for chunk in figures["chunks"])
    assert "chamfer_mm" in figures["summary"]
    assert figures["summary"]["input_fps"] == pytest.approx(37.5, rel=0.01)
    assert "Chamfer" in capsys.readouterr().out
    # the session is an input: an --out inside it is refused, and nothing there is touched
    before = sorted(p.name for p in session.iterdir())
    assert main(["live", "--replay", str(session), "--out", str(session / "maps")]) == 1
    assert "--replay" in capsys.readouterr().err
    assert sorted(p.name for p in session.iterdir()) == before


@pytest.mark.parametrize(("argv", "message"), [
    (["--speed", "0"], "--speed: '0': must be a number > 0"),
    (["--calib", "c"], "--calib: not with --replay"),
    (["--cache", "c"], "--cache: only with --sim"),
])  # fmt: skip
def test_bad_replay_options_are_refused_in_one_line(argv, message, tmp_path, capsys):
    from arthromap.cli import main

    session = tmp_path / "session"
    session.mkdir()
    assert main(["live", "--replay", str(session), *argv, "--out", str(tmp_path / "o")]) == 1
    assert message in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_a_folder_that_is_not_a_session_is_refused_naming_it(tmp_path, capsys):
    from arthromap.cli import main

    folder = tmp_path / "notes"
    folder.mkdir()
    assert main(["live", "--replay", str(folder), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert f"--replay {folder}: not a recorded session (no frames.csv)" in err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "o").exists()


def test_the_replay_clock_maps_recorded_times_at_the_speed():
    from inference.live.replay import ReplayClock

    clock = ReplayClock(2.0)
    with pytest.raises(LiveUsageError, match="before start"):
        clock.host_ns(0)
    clock.start(1_000_000_000)
    assert clock.host_ns(3_000_000_000) - clock.host_ns(1_000_000_000) == 1_000_000_000
    with pytest.raises(LiveUsageError, match="--speed must be > 0, got 0"):
        ReplayClock(0)
