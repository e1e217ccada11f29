"""A session exported as a ROS 2 bag reads back with rosbags: counts, pixels, poses in metres;
an unfinished session is refused until repaired (or allowed), a link out of it never followed."""

from __future__ import annotations

import argparse
import shutil

import numpy as np
import pytest
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from capture import layout
from capture.dataset import Session
from capture.export_bag import export_ros2_bag
from capture.export_cli import register
from capture.manifest import read_manifest, write_manifest
from capture.session_errors import SessionExistsError, SessionFormatError, SessionUsageError
from tests.capture.support import T_world_cam, calibration, record

N = 12
SIZE = 48


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("sessions")
    calib = calibration(root / "calib", size=SIZE)
    record(root / "s", N, calib=calib, size=SIZE).close()
    return root / "s"


def read_bag(path):
    typestore = get_typestore(Stores.ROS2_JAZZY)
    out: dict[str, list] = {}
    with Reader(path) as reader:
        for connection, t_ns, raw in reader.messages():
            message = typestore.deserialize_cdr(raw, connection.msgtype)
            out.setdefault(connection.topic, []).append((t_ns, message))
    return out


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_bag_reads_back_with_counts_pixels_and_poses_in_metres(recorded, tmp_path, storage):
    summary = export_ros2_bag(recorded, tmp_path / "bag", storage=storage)
    session = Session(recorded)
    tracker = layout.read_tracker_csv(recorded)
    n_pose = int(session.has_pose.sum())
    assert 0 < n_pose < N
    bag = read_bag(tmp_path / "bag")
    expected = {
        "/arthroscope/left/image_raw": N, "/arthroscope/right/image_raw": N,
        "/arthroscope/left/camera_info": N, "/arthroscope/right/camera_info": N,
        "/arthroscope/pose": n_pose, "/tracker/handle_0A": int(tracker.valid.sum()),
    }  # fmt: skip
    assert {topic: len(msgs) for topic, msgs in bag.items()} == expected
    assert summary.counts == expected

    t_ns, image = bag["/arthroscope/right/image_raw"][5]
    png = layout.read_frame_image(recorded, "right", session.frames[5].index)
    assert image.encoding == "bgr8" and (image.height, image.width) == png.shape[:2]
    assert image.step == SIZE * 3
    assert np.array_equal(image.data.reshape(png.shape), png)
    assert t_ns == session.t_ns[5]
    assert image.header.stamp.sec * 10**9 + image.header.stamp.nanosec == t_ns

    rows = np.flatnonzero(session.has_pose)
    for (t_ns, msg), row in zip(bag["/arthroscope/pose"], rows, strict=True):
        assert msg.header.frame_id == "world" and t_ns == session.t_ns[row]
        p, q = msg.pose.position, msg.pose.orientation
        assert np.allclose([p.x, p.y, p.z], session.T_world_cam[row][:3, 3] / 1000, atol=1e-12)
        assert np.allclose([p.x, p.y, p.z], T_world_cam(row)[:3, 3] / 1000, atol=1e-9)
        expect = layout.pose_fields(session.T_world_cam[row])[3:]
        assert np.allclose([q.x, q.y, q.z, q.w], expect, atol=1e-9)

    t_ns, sample = bag["/tracker/handle_0A"][0]
    assert t_ns == tracker.t_ns[tracker.valid][0]
    position = sample.pose.position
    assert np.allclose([position.x, position.y, position.z], [0.001, 0.002, 0.003])

    _, info = bag["/arthroscope/right/camera_info"][0]
    assert info.distortion_model == "plumb_bob" and (info.width, info.height) == (SIZE, SIZE)
    assert np.allclose(info.k.reshape(3, 3), session.calibration().K2)
    assert np.isclose(-info.p[3] / info.p[0], 1.52 / 1000)  # baseline in metres
    stamps = [t for msgs in bag.values() for t, _ in msgs]
    assert min(stamps) > 0


def test_refuses_to_overwrite_and_unknown_storage(recorded, tmp_path):
    (tmp_path / "bag").mkdir()
    with pytest.raises(SessionExistsError):
        export_ros2_bag(recorded, tmp_path / "bag")
    assert not any((tmp_path / "bag").iterdir())
    with pytest.raises(SessionUsageError):
        export_ros2_bag(recorded, tmp_path / "other", storage="bag1")
    assert not (tmp_path / "other").exists()


def test_cli_export_bag(recorded, tmp_path, capsys):
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(["dataset", "export-bag", str(recorded), "--out",
                              str(tmp_path / "b"), "--storage", "sqlite3"])  # fmt: skip
    assert args.handler(args) == 0
    assert "/arthroscope/pose" in capsys.readouterr().out
    assert args.handler(args) == 1
    assert "exists" in capsys.readouterr().err


def test_an_unfinished_session_is_refused_unless_allowed_and_then_says_so(recorded, tmp_path):
    session = tmp_path / "s"
    shutil.copytree(recorded, session)
    write_manifest(session, read_manifest(session).with_(state="recording", files={}))
    with pytest.raises(SessionUsageError, match="not repaired"):
        export_ros2_bag(session, tmp_path / "bag")
    assert not (tmp_path / "bag").exists()
    summary = export_ros2_bag(session, tmp_path / "bag", allow_interrupted=True)
    assert summary.note.startswith("state recording") and summary.note in summary.summary()


def test_a_symbolic_link_out_of_the_session_is_never_followed(recorded, tmp_path):
    session = tmp_path / "s"
    shutil.copytree(recorded, session)
    (session / "tracker.csv").rename(tmp_path / "tracker.csv")
    (session / "tracker.csv").symlink_to(tmp_path / "tracker.csv")
    with pytest.raises(SessionFormatError, match=r"tracker\.csv: a symbolic link to"):
        export_ros2_bag(session, tmp_path / "bag", allow_interrupted=True)
    assert not (tmp_path / "bag").exists()
