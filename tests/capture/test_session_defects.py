"""Regression tests of the recorder's close, writer shutdown, accounting, durability and input
checks. Faults are injected at the `DiskIO` layer (the recorder's file-system choke point) and
by damaging the session folder; leaks are counted in /proc/self/fd."""

from __future__ import annotations

import errno
import os
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from capture import layout
from capture.diskio import DiskIO
from capture.manifest import read_manifest
from capture.session import GroundTruth, RecorderConfig, SessionRecorder
from capture.session_errors import DiskWriteError, SessionUsageError, WriterStuckError
from hw.endoscope.source import StereoFrame
from tests.capture.support import (
    T_SENSOR_CAM,
    T_world_cam,
    calibration,
    frame,
    record,
    sample,
)

SIZE = 64  # small frames: these tests are about bookkeeping, not throughput


def real_fds() -> int:
    return len(os.listdir("/proc/self/fd"))


def fd_name(fd: int) -> str:
    return os.path.basename(os.readlink(f"/proc/self/fd/{fd}"))


class FailingDisk(DiskIO):
    """`_write` fails with ENOSPC once `budget` bytes are written (None: no limit)."""

    def __init__(self, budget: int | None = None, *, durable: bool = False) -> None:
        super().__init__(durable=durable)
        self.budget = budget

    def _write(self, fd: int, data: memoryview) -> int:
        if self.budget is None:
            return os.write(fd, data)
        if self.budget <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        n = os.write(fd, data[: self.budget])
        self.budget -= n
        return n


class StuckDisk(DiskIO):
    """Once `armed`, the next write of a PNG blocks until `release` is set (a hung disk)."""

    def __init__(self) -> None:
        super().__init__(durable=False)
        self.armed = False
        self.blocked = threading.Event()
        self.release = threading.Event()

    def _write(self, fd: int, data: memoryview) -> int:
        if self.armed and fd_name(fd).endswith(".png.tmp"):
            self.armed = False
            self.blocked.set()
            self.release.wait()
        return os.write(fd, data)


class FsyncLog(DiskIO):
    """Durable, and remembers the name of every file it fsyncs."""

    def __init__(self) -> None:
        super().__init__(durable=True)
        self.synced: list[str] = []

    def _fsync(self, fd: int) -> None:
        self.synced.append(fd_name(fd))
        super()._fsync(fd)


def small_frame(i: int) -> StereoFrame:
    return frame(i, SIZE)


def recorder(path: Path, disk: DiskIO | None = None, truth: bool = False,
             **config) -> SessionRecorder:  # fmt: skip
    config.setdefault("durable", False)
    return SessionRecorder(path, T_SENSOR_CAM, config=RecorderConfig(**config), disk=disk,
                           truth=truth)  # fmt: skip


# -- 4. a failed close says what happened, and says it again -----------------------------------
def test_a_file_that_cannot_be_digested_at_close_leaves_an_interrupted_manifest(tmp_path):
    rec = record(tmp_path / "s", 5, size=SIZE)
    os.unlink(tmp_path / "s" / layout.TRACKER_CSV)  # someone removed it while recording
    manifest = rec.close()
    assert manifest.state == "interrupted"
    assert layout.TRACKER_CSV in manifest.reason and "digest" in manifest.reason
    assert manifest.counts.frames == 5 and manifest.files == {}
    assert read_manifest(tmp_path / "s") == manifest
    assert rec.close() == manifest


def test_a_close_whose_manifest_cannot_be_written_fails_again_on_the_next_close(tmp_path):
    disk = FailingDisk()
    rec = recorder(tmp_path / "s", disk).open()
    for i in range(3):
        rec.add_frame(small_frame(i), None, T_world_cam(i))
    disk.budget = 0  # the disk fills up just as the recording ends
    with pytest.raises(DiskWriteError, match="final manifest could not be written") as first:
        rec.close()
    with pytest.raises(DiskWriteError) as second:
        rec.close()
    assert second.value is first.value
    assert read_manifest(tmp_path / "s").state == "recording"  # what `repair` starts from


# -- 5. a stuck writer is reported, and its files are not closed under it ---------------------
def test_a_stuck_writer_is_named_and_its_files_stay_open_until_it_ends(tmp_path):
    before = real_fds()
    disk = StuckDisk()
    rec = recorder(tmp_path / "s", disk, writer_threads=1, close_timeout_s=0.2).open()
    disk.armed = True
    for i in range(5):
        rec.add_frame(small_frame(i), None, T_world_cam(i))
    assert disk.blocked.wait(30)
    recording = real_fds()
    # the five append-only files of a session without truth and the PNG being written
    assert recording == before + 5 + 1
    with pytest.raises(WriterStuckError, match="session-writer-0") as caught:
        rec.close()
    assert isinstance(caught.value, TimeoutError)
    manifest = read_manifest(tmp_path / "s")
    assert manifest.state == "interrupted" and "session-writer-0" in manifest.reason
    assert manifest.counts.frames == 0
    assert manifest.settings["frames_lost_on_failure"] == 5
    assert real_fds() == recording  # not closed under the live writer
    with pytest.raises(WriterStuckError) as again:
        rec.close()
    assert again.value is caught.value
    writer = next(t for t in threading.enumerate() if t.name == "session-writer-0")
    disk.release.set()
    writer.join(30)
    assert not writer.is_alive()
    assert real_fds() == before  # the writer closed them on its way out
    assert read_manifest(tmp_path / "s") == manifest  # and wrote nothing after the close
    assert len(layout.read_sync_csv(tmp_path / "s")) == 0


# -- 6. frames lost on a failure are counted; tracker samples durable on their own ------------
def test_every_accepted_frame_is_indexed_or_counted_as_lost(tmp_path):
    disk = FailingDisk(budget=150_000)
    rec = recorder(tmp_path / "s", disk, writer_threads=2).open()
    accepted = 0
    with pytest.raises(DiskWriteError):
        for i in range(5000):
            rec.add_frame(small_frame(i), None, T_world_cam(i))
            accepted += 1
    disk.budget = None
    manifest = rec.close()
    assert manifest.state == "interrupted" and "No space left" in manifest.reason
    lost = manifest.settings["frames_lost_on_failure"]
    assert lost >= 1  # at least the frame whose write failed
    assert manifest.counts.frames + lost == accepted


def test_tracker_samples_are_fsynced_on_their_own_schedule_while_the_camera_stalls(tmp_path):
    now = [10**12]
    disk = FsyncLog()
    rec = SessionRecorder(tmp_path / "s", T_SENSOR_CAM, disk=disk, clock=lambda: now[0],
                          config=RecorderConfig(durable=True, sync_interval_s=1.0))  # fmt: skip
    rec.open()
    disk.synced.clear()
    for j in range(10):  # 5 s of samples, 0.5 s apart, and no frame at all
        now[0] += 500_000_000
        rec.add_sample(sample(j))
    assert disk.synced.count(layout.TRACKER_CSV) == 5
    assert rec.close().counts.tracker_samples == 10


# -- 7. inputs checked at the boundary; depth out of range is invalid, not saturated ----------
def _bad(kind: str) -> tuple[StereoFrame, GroundTruth | None, np.ndarray]:
    good = small_frame(0)
    left, right = good.left, good.right
    depth = np.full((SIZE, SIZE), 20.0, np.float32)
    labels = np.zeros((SIZE, SIZE), np.uint8)
    pose = T_world_cam(0)
    if kind == "left-dtype":
        left = left.astype(np.float32)
    elif kind == "left-grey":
        left = left[..., 0]
    elif kind == "right-shape":
        right = right[:, :-4]
    elif kind == "depth-shape":
        depth = depth[:10, :10]
    elif kind == "depth-dtype":
        depth = depth.astype(np.int32)
    elif kind == "labels-dtype":
        labels = labels.astype(np.float32)
    elif kind == "pose-shape":
        pose = pose[:3]
    bad = StereoFrame(left=left, right=right, t_ns=good.t_ns, t_device_ns=good.t_device_ns,
                      sequence=0)  # fmt: skip
    return bad, GroundTruth({"left": depth}, {"left": labels}), pose


@pytest.mark.parametrize(
    ("kind", "message"),
    [
        ("left-dtype", r"frame\.left must be .*uint8.*, got \(64, 64, 3\) float32"),
        ("left-grey", r"frame\.left must be .*, got \(64, 64\) uint8"),
        ("right-shape", r"frame\.right must .*\(64, 64, 3\) uint8, got \(64, 60, 3\) uint8"),
        ("depth-shape", r"gt\.depth_mm\['left'\] must be .*\(64, 64\), got \(10, 10\) float32"),
        ("depth-dtype", r"gt\.depth_mm\['left'\] must be float.*, got \(64, 64\) int32"),
        ("labels-dtype", r"gt\.labels\['left'\] must be uint8.*, got \(64, 64\) float32"),
        ("pose-shape", r"T_world_sensor must be a finite 4×4 transform, got \(3, 4\) float64"),
    ],
)
def test_add_frame_refuses_arrays_of_the_wrong_shape_or_dtype_naming_them(tmp_path, kind,
                                                                          message):  # fmt: skip
    rec = recorder(tmp_path / "s", truth=True).open()
    bad, gt, pose = _bad(kind)
    with pytest.raises(SessionUsageError, match=message):
        rec.add_frame(bad, None, pose, gt=gt)
    assert rec.add_frame(small_frame(0), None, T_world_cam(0)) == 0  # no index was used
    assert rec.close().counts.frames == 1


def test_depth_beyond_the_uint16_range_is_written_as_invalid(tmp_path):
    depth = np.full((SIZE, SIZE), 10.0, np.float32)
    depth[0, :6] = [300.0, np.inf, np.nan, -5.0, 255.99, 256.0]
    rec = recorder(tmp_path / "s", truth=True).open()
    rec.add_frame(small_frame(0), None, T_world_cam(0), gt=GroundTruth({"left": depth}))
    assert rec.close().state == "complete"
    units = cv2.imread(str(layout.gt_path(tmp_path / "s", "left", "depth", 0)),
                       cv2.IMREAD_UNCHANGED)  # fmt: skip
    assert units.dtype == np.uint16
    assert units[0, :6].tolist() == [0, 0, 0, 0, 65533, 0]
    assert np.all(units[1:] == 2560)


# -- 8. a bad calibration folder is refused before anything is made --------------------------
def test_a_missing_calibration_folder_is_refused_before_the_session_is_made(tmp_path):
    rec = SessionRecorder(tmp_path / "s", T_SENSOR_CAM, calibration_dir=tmp_path / "nowhere",
                          config=RecorderConfig(durable=False))  # fmt: skip
    with pytest.raises(SessionUsageError, match="nowhere: calibration folder not found"):
        rec.open()
    assert not (tmp_path / "s").exists()
    calib = calibration(tmp_path / "calib", size=SIZE)
    manifest = record(tmp_path / "s", 2, size=SIZE, calib=calib).close()  # the same path
    assert manifest.state == "complete" and "stereo.yaml" in manifest.calibration


# -- capture headroom: writers that fall behind store rather than lose ----------------------------
@pytest.mark.parametrize("store_behind", [4, 0])
def test_frames_taken_while_the_writers_are_behind_are_stored_uncompressed(tmp_path, store_behind):
    disk = StuckDisk()
    rec = recorder(tmp_path / "s", disk, writer_threads=1, queue_frames=16,
                   store_behind_frames=store_behind)  # fmt: skip
    rec.open()
    disk.armed = True
    rec.add_frame(small_frame(0), None, np.eye(4))  # taken at once, then its write hangs
    assert disk.blocked.wait(10)
    for i in range(1, 11):  # ten wait behind it
        rec.add_frame(small_frame(i), None, np.eye(4))
    disk.release.set()
    deadline = time.monotonic() + 30  # a guard against a hang, not a bound
    while rec.status().frames < 11:  # all written before close() queues its own stop
        assert time.monotonic() < deadline
        time.sleep(0.01)
    manifest = rec.close()
    raw_bytes = SIZE * SIZE * 3
    sizes = [(tmp_path / "s" / layout.frame_relpath("left", i)).stat().st_size for i in range(11)]
    # taken with 9, 8, ... 4 still waiting: frames 1-6 stored; 0 and 7-10 compressed
    stored = [i for i, n in enumerate(sizes) if n > raw_bytes]
    assert stored == (list(range(1, 7)) if store_behind else [])
    assert all(n < raw_bytes for i, n in enumerate(sizes) if i not in stored)
    assert manifest.image.get("stored_uncompressed", 0) == len(stored)
    assert read_manifest(tmp_path / "s").image.get("stored_uncompressed", 0) == len(stored)
    for i in range(11):  # lossless either way
        np.testing.assert_array_equal(layout.read_frame_image(tmp_path / "s", "left", i),
                                      small_frame(i).left)  # fmt: skip
