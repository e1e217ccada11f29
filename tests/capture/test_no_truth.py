"""Sessions without ground truth (a real rig's, ``record --sim --no-truth``) have no gt/ folder
at all, and every reader takes that as "no truth"; sessions recorded before, which carried an
empty gt/ skeleton (folders and a header-only gt/poses.tum) whatever the rig, still read."""

from __future__ import annotations

import numpy as np
import pytest

from capture import layout
from capture.check import check_session, repair_session
from capture.dataset import Session, export_tum
from capture.manifest import read_manifest
from capture.session import GroundTruth, RecorderConfig, SessionRecorder
from capture.session_errors import SessionUsageError
from tests.capture.support import T_SENSOR_CAM, T_world_cam, calibration, frame, record

N = 12


def tear(session) -> None:
    """What a crash leaves: the manifest still recording, frames.csv torn mid-row and the
    last sync rows never written."""
    manifest = (session / layout.MANIFEST).read_text()
    (session / layout.MANIFEST).write_text(manifest.replace('"complete"', '"recording"'))
    frames = (session / layout.FRAMES_CSV).read_text().splitlines(keepends=True)
    sync = (session / layout.SYNC_CSV).read_text().splitlines(keepends=True)
    (session / layout.FRAMES_CSV).write_text("".join(frames[:-3]) + frames[-3][:7])
    (session / layout.SYNC_CSV).write_text("".join(sync[:-4]))


def test_a_session_without_truth_has_no_gt_folder_and_checks_complete(tmp_path):
    manifest = record(tmp_path / "s", N, calib=calibration(tmp_path / "calib")).close()
    assert manifest.state == "complete" and manifest.gt is None
    assert not (tmp_path / "s" / layout.GT_DIR).exists()
    assert layout.GT_POSES_TUM not in manifest.files and layout.POSES_TUM in manifest.files
    report = check_session(tmp_path / "s")
    assert report.ok and report.frames == N, report.problems
    session = Session(tmp_path / "s")
    assert len(session) == N and not session.has_pose_gt.any()
    assert session.gt_depth_mm(0) is None and session.gt_labels(0) is None
    with pytest.raises(SessionUsageError, match=r"has no gt/poses\.tum"):
        export_tum(session, tmp_path / "true.tum", gt=True)


def test_ground_truth_given_to_a_recorder_without_truth_is_refused_naming_it(tmp_path):
    truth = GroundTruth({"left": np.full((384, 384), 20.0, np.float32)})
    with SessionRecorder(tmp_path / "s", T_SENSOR_CAM,
                         config=RecorderConfig(durable=False)) as rec:  # fmt: skip
        with pytest.raises(SessionUsageError, match=rf"{tmp_path / 's'}: .*frame 0.*no gt/"):
            rec.add_frame(frame(0), None, T_world_cam(0), gt=truth)
        assert rec.add_frame(frame(0), None, T_world_cam(0)) == 0  # no index was used
    assert read_manifest(tmp_path / "s").counts.frames == 1
    assert not (tmp_path / "s" / layout.GT_DIR).exists()


def test_repair_of_a_crashed_session_without_truth_leaves_it_without_gt(tmp_path):
    record(tmp_path / "s", N, calib=calibration(tmp_path / "calib")).close()
    tear(tmp_path / "s")
    report = repair_session(tmp_path / "s")
    assert report.frames_indexed == 3 and report.gt_poses_added == 0
    assert not (tmp_path / "s" / layout.GT_DIR).exists()
    manifest = read_manifest(tmp_path / "s")
    assert manifest.gt is None and manifest.counts.frames == N
    assert layout.GT_POSES_TUM not in manifest.files
    result = check_session(tmp_path / "s")
    assert result.ok, result.problems


def test_an_old_session_with_the_empty_gt_skeleton_still_reads_checks_and_repairs(tmp_path):
    """A recorder with truth that got no truth writes what every session used to carry."""
    record_skeleton = SessionRecorder(tmp_path / "s", T_SENSOR_CAM, truth=True,
                                      calibration_dir=calibration(tmp_path / "calib"),
                                      config=RecorderConfig(durable=False))  # fmt: skip
    with record_skeleton as rec:
        for i in range(N):
            rec.add_frame(frame(i), None, T_world_cam(i))
    skeleton = tmp_path / "s" / layout.GT_DIR
    assert sorted(p.relative_to(skeleton).as_posix() for p in skeleton.rglob("*")) == [
        "left", "left/depth", "left/labels", "poses.tum"]  # fmt: skip
    assert (tmp_path / "s" / layout.GT_POSES_TUM).read_text() == layout.GT_POSES_TUM_HEADER + "\n"
    manifest = read_manifest(tmp_path / "s")
    assert manifest.gt is None and layout.GT_POSES_TUM in manifest.files
    assert check_session(tmp_path / "s").ok
    session = Session(tmp_path / "s")
    assert not session.has_pose_gt.any() and session.gt_depth_mm(0) is None
    with pytest.raises(SessionUsageError, match="has no ground-truth poses"):
        export_tum(session, tmp_path / "true.tum", gt=True)
    tear(tmp_path / "s")
    assert repair_session(tmp_path / "s").frames_indexed == 3
    result = check_session(tmp_path / "s")
    assert result.ok, result.problems
    assert read_manifest(tmp_path / "s").gt is None
