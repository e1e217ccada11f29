"""The recorder: layout that ReplaySource plays, crash safety under SIGKILL, write failures, and
how a stop signal's end is kept (complete, with the planned and recorded frames)."""

from __future__ import annotations

import errno
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from capture import layout
from capture.check import check_session, repair_session
from capture.diskio import DiskIO
from capture.layout import read_frames_csv
from capture.manifest import read_manifest, write_manifest
from capture.replay import ReplaySource
from capture.session import (
    RecorderConfig,
    RecordingStop,
    SessionRecorder,
    format_status,
    recording_stop,
)
from capture.session_errors import DiskWriteError, SessionExistsError, SessionFormatError
from tests.capture.support import (
    T_SENSOR_CAM,
    T_world_cam,
    T_world_cam_true,
    calibration,
    frame,
    record,
)

ROOT = Path(__file__).resolve().parents[2]


def replay_all(session: Path) -> list:
    with ReplaySource(session, realtime=False, queue_size=1000) as source:
        return list(source)


class SlowDisk(DiskIO):
    """Every `os.write` 20 ms late: the writers are still at work when the frames are queued."""

    def __init__(self) -> None:
        super().__init__(durable=False)

    def _write(self, fd, data):
        time.sleep(0.02)
        return os.write(fd, data)


def test_a_closed_session_replays_checks_and_says_complete(tmp_path):
    calib = calibration(tmp_path / "calib")
    rec = record(tmp_path / "s", 30, gt=True, calib=calib, disk=SlowDisk())
    status = rec.status()  # the writers still move its counts (they did on a loaded machine)
    manifest = rec.close()
    final = rec.status()  # nothing moves them now
    assert manifest.state == "complete" and manifest.counts.frames == 30
    assert manifest.counts.poses == 30 - 4 and manifest.refused_poses == {"NO_SAMPLE_AFTER": 4}
    assert manifest.counts.dropped_frames == 2 and manifest.counts.gt_frames == 30
    assert manifest.gt["poses"] is True and manifest.gt["pose_frames"] == 30  # refused too
    assert layout.GT_POSES_TUM in manifest.files
    assert set(manifest.calibration) == {"stereo.yaml", "handeye.yaml", "time_offset.yaml"}
    # the status before close, a snapshot of moving counts: bounded by what was accepted, never
    # equal to it by promise (never more frames committed and waiting than were accepted, the
    # rest are in the writers' hands; refusals and drops are counted as frames are committed)
    assert status.frames + status.queue_depth <= 30
    assert status.refused <= 4 and status.dropped <= 2
    assert status.failure is None
    assert status.queue_capacity == RecorderConfig().queue_frames and not status.behind
    # after close the counts are final and agree with the manifest
    assert (final.frames, final.queue_depth, final.refused, final.dropped) == (30, 0, 4, 2)
    free = shutil.disk_usage(tmp_path).free
    assert status.disk_free_bytes is not None and abs(status.disk_free_bytes - free) < 2**30
    line = format_status(status)  # and the line says those numbers
    assert f"frames {status.frames} " in line and f"refused {status.refused} " in line
    assert f"queue {status.queue_depth}/{status.queue_capacity} " in line
    assert f"disk {status.disk_free_bytes / 2**30:.1f} GiB free" in line
    frames = replay_all(tmp_path / "s")
    assert [f.sequence for f in frames] == [frame(i).sequence for i in range(30)]
    assert np.array_equal(frames[5].left, frame(5).left)  # lossless
    report = check_session(tmp_path / "s")
    assert report.ok, report.problems
    rows = layout.read_sync_csv(tmp_path / "s")
    assert np.allclose(rows[2].T_world_cam, T_world_cam(2), atol=1e-6)  # T_ws @ T_sensor_cam
    truth = layout.read_gt_poses(tmp_path / "s")
    assert sorted(truth) == list(range(30))
    assert np.allclose(truth[3], T_world_cam_true(3), atol=1e-6)  # a refused frame has its truth
    assert read_manifest(tmp_path / "s") == manifest


def test_never_overwrites(tmp_path):
    record(tmp_path / "s", 2).close()
    with pytest.raises(SessionExistsError):
        record(tmp_path / "s", 2)


def test_never_writes_through_a_symbolic_link(tmp_path):
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "s").symlink_to(tmp_path / "elsewhere")
    with pytest.raises(SessionExistsError, match="symbolic link"):
        record(tmp_path / "s", 1)
    assert not any((tmp_path / "elsewhere").iterdir())


def recorder(path: Path, planned_frames: int | None) -> SessionRecorder:
    return SessionRecorder(path, T_SENSOR_CAM, config=RecorderConfig(durable=False),
                           planned_frames=planned_frames)  # fmt: skip


def test_a_recording_stopped_by_a_signal_is_complete_and_says_how_far_it_got(tmp_path):
    rec = recorder(tmp_path / "s", planned_frames=750).open()
    for i in range(11):
        rec.add_frame(frame(i), None, T_world_cam(i))
    manifest = rec.close(stopped_by="SIGTERM")
    assert manifest.state == "complete" and manifest.counts.frames == 11
    assert manifest.reason == "stopped early by SIGTERM: 11 of 750 planned frames recorded"
    assert manifest.settings["stopped"] == {"signal": "SIGTERM", "planned_frames": 750,
                                            "recorded_frames": 11}  # fmt: skip
    assert recording_stop(read_manifest(tmp_path / "s"), tmp_path / "s") == RecordingStop(
        "SIGTERM", 750, 11
    )
    report = check_session(tmp_path / "s")
    assert report.ok and report.notes == [f"{tmp_path / 's'}: {manifest.reason}"], report


def test_ctrl_c_in_the_with_block_closes_the_session_complete(tmp_path):
    with pytest.raises(KeyboardInterrupt), recorder(tmp_path / "s", None) as rec:
        for i in range(3):
            rec.add_frame(frame(i), None, T_world_cam(i))
        raise KeyboardInterrupt
    manifest = read_manifest(tmp_path / "s")
    assert manifest.state == "complete" and manifest.counts.frames == 3
    assert recording_stop(manifest, tmp_path / "s") == RecordingStop("SIGINT", None, 3)
    assert manifest.reason == ("stopped by SIGINT after 3 frames (it was to record until "
                               "stopped)")  # fmt: skip
    report = check_session(tmp_path / "s")
    assert report.ok and not report.notes  # stopping is how such a recording ends


def test_a_stop_record_that_does_not_read_is_a_problem_naming_the_field(tmp_path):
    rec = recorder(tmp_path / "s", planned_frames=5).open()
    manifest = rec.close(stopped_by="SIGINT")
    settings = {**manifest.settings, "stopped": {"signal": "SIGINT", "planned_frames": -1,
                                                 "recorded_frames": 0}}  # fmt: skip
    write_manifest(tmp_path / "s", manifest.with_(settings=settings))
    with pytest.raises(SessionFormatError, match=r"settings\.stopped"):
        recording_stop(read_manifest(tmp_path / "s"), tmp_path / "s")
    report = check_session(tmp_path / "s")
    assert any("session.json: field settings.stopped" in p for p in report.problems), report


def test_a_recorder_never_closed_is_closed_when_the_program_exits(tmp_path):
    code = (
        "import sys\nfrom tests.capture.support import record\n"
        "record(sys.argv[1], 5)\nprint('left without close()')\n"
    )
    result = subprocess.run([sys.executable, "-c", code, str(tmp_path / "s")], cwd=ROOT,
                            capture_output=True, text=True, timeout=120)  # fmt: skip
    assert result.returncode == 0, result.stderr
    manifest = read_manifest(tmp_path / "s")
    assert manifest.state == "interrupted" and "without closing" in manifest.reason
    assert manifest.counts.frames == 5  # every frame queued before the exit is written
    assert check_session(tmp_path / "s").ok


class FullDisk(DiskIO):
    """ENOSPC at the `os.write` layer once `budget` bytes are written."""

    def __init__(self, budget: int) -> None:
        super().__init__(durable=False)
        self.budget = budget

    def _write(self, fd, data):
        if self.budget <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        n = min(len(data), self.budget)
        self.budget -= n
        return os.write(fd, data[:n])


def test_disk_full_manifest_says_interrupted(tmp_path):
    from capture.session import SessionRecorder
    from tests.capture.support import T_SENSOR_CAM

    disk = FullDisk(budget=2_500_000)
    rec = SessionRecorder(tmp_path / "s", T_SENSOR_CAM, config=RecorderConfig(durable=False),
                          disk=disk)  # fmt: skip
    rec.open()
    with pytest.raises(DiskWriteError):
        for i in range(500):
            rec.add_frame(frame(i), None, T_world_cam(i))
            time.sleep(0.002)
    assert "No space left" in format_status(rec.status())
    disk.budget = 10**9  # space freed: the manifest can be written
    manifest = rec.close()
    assert manifest.state == "interrupted" and "No space left" in manifest.reason
    frames = replay_all(tmp_path / "s")
    assert 0 < len(frames) == manifest.counts.frames < 500
    assert check_session(tmp_path / "s").ok


def _kill_at_random(tmp_path: Path, run: int, durable: bool, truth: bool) -> Path:
    out = tmp_path / f"run{run}"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "tests.capture.killed_recorder", str(out),
                             "1" if durable else "0", "1" if truth else "0"], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE)  # fmt: skip
    assert proc.stdout.readline().strip() == b"ready"
    time.sleep(random.Random(run).uniform(0.3, 1.5))
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    return out


@pytest.mark.slow
@pytest.mark.parametrize("run", range(5))
def test_sigkill_at_any_instant_leaves_every_indexed_frame_readable(tmp_path, run):
    truth = run != 3  # run 3 records as a real rig does: no truth, no gt/
    out = _kill_at_random(tmp_path, run, durable=run % 2 == 0, truth=truth)
    records = read_frames_csv(out)
    assert records, "the recorder was killed before indexing anything; lengthen the wait"
    frames = replay_all(out)
    assert len(frames) == len(records)
    report = check_session(out)
    assert report.ok, report.problems
    assert read_manifest(out).state == "recording"
    repaired = repair_session(out)
    after = read_frames_csv(out)
    assert len(after) == len(records) + repaired.frames_indexed
    assert [r.index for r in after] == sorted({r.index for r in after})
    report = check_session(out)
    assert report.ok, report.problems
    manifest = read_manifest(out)
    assert manifest.state == "interrupted" and manifest.counts.frames == len(after)
    assert len(replay_all(out)) == len(after)
    assert (out / layout.GT_DIR).is_dir() == truth and (manifest.gt is not None) == truth


def test_a_folder_that_cannot_be_created_is_a_clear_error(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(DiskWriteError, match="cannot create"):
        record(tmp_path / "file" / "s", 1)
