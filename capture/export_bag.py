"""A recorded session as a ROS 2 bag (rosbag2, MCAP or SQLite 3), for users of ROS tools.

Topics (all stamps are host-clock nanoseconds; the bag's log time equals the header stamp)::

    /arthroscope/left/image_raw      sensor_msgs/msg/Image       bgr8 (mono8 for grey frames)
    /arthroscope/right/image_raw     sensor_msgs/msg/Image
    /arthroscope/left/camera_info    sensor_msgs/msg/CameraInfo  one per frame, same stamp
    /arthroscope/right/camera_info   sensor_msgs/msg/CameraInfo
    /arthroscope/pose                geometry_msgs/msg/PoseStamped  T_world_cam, frame `world`
    /tracker/handle_<HH>             geometry_msgs/msg/PoseStamped  raw T_world_sensor samples

Units: ROS (REP 103) uses metres, the session millimetres, so every translation is divided by
1000 here (poses, tracker samples, and the baseline term ``Tx = -fx·B`` of the right eye's
projection matrix). Quaternions are (x, y, z, w) as stored.

Frame messages (images, camera infos, the camera pose) are stamped with the frame's common-clock
time (`Session.t_ns`: the host-clock exposure time the poses were synchronised at, as in
`export_tum`), so that an image and its pose carry the same stamp; frames without a pose
(refused by the synchroniser) have images but no pose message. Tracker samples are stamped with
their host `t_ns`; samples that are not VALID carry no pose and are left out. `<HH>` is the
tracker handle in hex as in tracker.csv (a ROS name token cannot start with a digit, hence the
``handle_`` prefix). `world` is the tracker's frame, in which both kinds of pose are given.

CameraInfo holds the raw calibration (``K``, ``D``: ``plumb_bob`` for 5 pinhole coefficients,
``rational_polynomial`` for 8, ``equidistant`` for fisheye) and the stereo rectification at full
image size (``R`` = R1/R2, ``P`` = P1/P2 from `capture.calibration.rectify`).

The bag is rosbag2 format version 9 (ROS 2 Jazzy and later) with the Jazzy message
definitions. The writer never overwrites: an existing `out_dir` is refused, and a failed export
removes the folder it created. It never reads through a symbolic link that leads out of the
session, and refuses a session whose recorder did not finish its index until it is repaired
(`capture.check.check_export`); the summary says how the recording ended when it did not run
its course.
"""

from __future__ import annotations

import heapq
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from capture import layout
from capture.calib_files import RigCalibration
from capture.check import check_export, refuse_links_outside
from capture.dataset import Session
from capture.session_errors import SessionExistsError, SessionFormatError, SessionUsageError

STORAGES = ("mcap", "sqlite3")
WORLD_FRAME = "world"
OPTICAL_FRAMES = {"left": "arthroscope_left_optical", "right": "arthroscope_right_optical"}
IMAGE_TOPIC = "/arthroscope/{eye}/image_raw"
CAMERA_INFO_TOPIC = "/arthroscope/{eye}/camera_info"
POSE_TOPIC = "/arthroscope/pose"
TRACKER_TOPIC = "/tracker/handle_{handle:02X}"
BAG_VERSION = 9

IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"


@dataclass(frozen=True)
class BagSummary:
    """What `export_ros2_bag` wrote: the bag folder and the message count of every topic."""

    path: Path
    storage: str
    counts: dict[str, int]
    note: str | None = None  # how the recording ended, when it did not run its course

    def summary(self) -> str:
        total = sum(self.counts.values())
        note = f"; the session: {self.note}" if self.note else ""
        lines = [f"{self.path}: {total} messages ({self.storage}{note})"]
        lines += [f"  {topic}: {n}" for topic, n in sorted(self.counts.items())]
        return "\n".join(lines)


def _typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


class _Messages:
    """Builds the message objects of one typestore."""

    def __init__(self, typestore: Any) -> None:
        self.types = typestore.types

    def header(self, t_ns: int, frame_id: str) -> Any:
        t_ns = int(t_ns)
        if t_ns < 0:
            raise SessionFormatError(f"negative time stamp {t_ns} ns cannot go into a ROS bag")
        Time = self.types["builtin_interfaces/msg/Time"]
        return self.types["std_msgs/msg/Header"](
            stamp=Time(sec=t_ns // 10**9, nanosec=t_ns % 10**9), frame_id=frame_id
        )

    def image(self, t_ns: int, frame_id: str, image: np.ndarray) -> Any:
        if image.dtype != np.uint8 or image.ndim not in (2, 3):
            raise SessionFormatError(f"frame image is {image.dtype} {image.shape}, not uint8")
        if image.ndim == 3 and image.shape[2] != 3:
            raise SessionFormatError(f"frame image has {image.shape[2]} channels, not 3")
        h, w = image.shape[:2]
        channels = 1 if image.ndim == 2 else 3
        return self.types[IMAGE](
            header=self.header(t_ns, frame_id), height=h, width=w,
            encoding="mono8" if channels == 1 else "bgr8", is_bigendian=0, step=w * channels,
            data=np.ascontiguousarray(image).reshape(-1),
        )  # fmt: skip

    def camera_info(self, t_ns: int, frame_id: str, info: dict[str, Any]) -> Any:
        ROI = self.types["sensor_msgs/msg/RegionOfInterest"]
        return self.types[CAMERA_INFO](
            header=self.header(t_ns, frame_id), height=info["height"], width=info["width"],
            distortion_model=info["distortion_model"], d=info["d"], k=info["k"], r=info["r"],
            p=info["p"], binning_x=0, binning_y=0,
            roi=ROI(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
        )  # fmt: skip

    def pose(self, t_ns: int, translation_m: np.ndarray, quat_xyzw: np.ndarray) -> Any:
        Point = self.types["geometry_msgs/msg/Point"]
        Quaternion = self.types["geometry_msgs/msg/Quaternion"]
        Pose = self.types["geometry_msgs/msg/Pose"]
        x, y, z = (float(v) for v in translation_m)
        qx, qy, qz, qw = (float(v) for v in quat_xyzw)
        return self.types[POSE_STAMPED](
            header=self.header(t_ns, WORLD_FRAME),
            pose=Pose(position=Point(x=x, y=y, z=z),
                      orientation=Quaternion(x=qx, y=qy, z=qz, w=qw)),
        )  # fmt: skip


def _distortion_model(model: str, n: int) -> str:
    if model == "fisheye":
        return "equidistant"
    return "rational_polynomial" if n >= 8 else "plumb_bob"


def camera_infos(calibration: RigCalibration) -> dict[str, dict[str, Any]]:
    """The CameraInfo fields of each eye (see the module docstring), translations in metres."""
    from capture.calibration.rectify import rectify

    c = calibration
    rect = rectify(c.stereo, tuple(c.image_size))
    w, h = (int(v) for v in c.image_size)
    out = {}
    for eye, K, D, R, P in (("left", c.K1, c.D1, rect.R1, rect.P1),
                            ("right", c.K2, c.D2, rect.R2, rect.P2)):  # fmt: skip
        P = np.array(P, np.float64).reshape(3, 4)
        P[:, 3] /= 1000.0  # -fx·B (px·mm) -> px·m, as ROS wants
        d = np.asarray(D, np.float64).reshape(-1)
        out[eye] = {
            "width": w,
            "height": h,
            "distortion_model": _distortion_model(c.model, len(d)),
            "d": d.copy(),
            "k": np.asarray(K, np.float64).reshape(9).copy(),
            "r": np.asarray(R, np.float64).reshape(9).copy(),
            "p": P.reshape(12),
        }
    return out


def _quat_xyzw(T: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(np.asarray(T)[:3, :3]).as_quat()


def _frame_events(session: Session) -> Iterator[tuple[int, int, int, str]]:
    """(t_ns, order, row, kind) of the frame messages, in time order."""
    rows = np.argsort(session.t_ns, kind="stable")
    for row in rows:
        yield int(session.t_ns[row]), 0, int(row), "frame"


def _tracker_events(tracker: layout.TrackerLog) -> Iterator[tuple[int, int, int, str]]:
    rows = np.argsort(tracker.t_ns, kind="stable")
    for row in rows:
        if tracker.valid[row]:
            yield int(tracker.t_ns[row]), 1, int(row), "tracker"


def export_ros2_bag(
    session_dir: str | Path, out_dir: str | Path, storage: str = "mcap", *,
    allow_interrupted: bool = False,
) -> BagSummary:  # fmt: skip
    """Write the session at `session_dir` as a new ROS 2 bag folder `out_dir` (`storage`: mcap or
    sqlite3): stereo images, per-eye CameraInfo, the camera pose ``T_world_cam`` of every frame
    with a pose and every valid raw tracker sample, all as described in the module docstring.

    Poses are converted from the session's millimetres to **metres** (ROS convention): a pose
    message's position is ``T_world_cam[:3, 3] / 1000``.

    Raises `SessionExistsError` if `out_dir` exists (never overwrites), `SessionUsageError` for
    an unknown storage or a session whose recorder did not finish its index (unless
    `allow_interrupted`), `SessionFormatError` for an unreadable session or one with a symbolic
    link that leads out of it.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer

    if storage not in STORAGES:
        raise SessionUsageError(f"storage must be one of {', '.join(STORAGES)}, got {storage!r}")
    out = Path(out_dir)
    if out.exists() or out.is_symlink():
        raise SessionExistsError(f"{out} exists already; a bag export never overwrites")
    refuse_links_outside(session_dir)
    session = Session(session_dir)
    note = check_export(session.path, session.manifest, allow_interrupted=allow_interrupted)
    infos = camera_infos(session.calibration())
    tracker = layout.read_tracker_csv(session.path)

    typestore = _typestore()
    build = _Messages(typestore)
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    writer = Writer(out, version=BAG_VERSION, storage_plugin=plugin)
    writer.open()
    counts: dict[str, int] = {}
    connections: dict[str, Any] = {}

    def write(topic: str, msgtype: str, t_ns: int, message: Any) -> None:
        if topic not in connections:
            connections[topic] = writer.add_connection(topic, msgtype, typestore=typestore)
            counts[topic] = 0
        writer.write(connections[topic], t_ns, typestore.serialize_cdr(message, msgtype))
        counts[topic] += 1

    try:
        events = heapq.merge(_frame_events(session), _tracker_events(tracker))
        for t_ns, _, row, kind in events:
            if kind == "tracker":
                topic = TRACKER_TOPIC.format(handle=int(tracker.handle[row]))
                message = build.pose(t_ns, tracker.translation_mm[row] / 1000.0,
                                     tracker.rotation_xyzw[row])  # fmt: skip
                write(topic, POSE_STAMPED, t_ns, message)
                continue
            for eye in layout.EYES:
                frame_id = OPTICAL_FRAMES[eye]
                image = build.image(t_ns, frame_id, session.image(row, eye))
                write(IMAGE_TOPIC.format(eye=eye), IMAGE, t_ns, image)
                info = build.camera_info(t_ns, frame_id, infos[eye])
                write(CAMERA_INFO_TOPIC.format(eye=eye), CAMERA_INFO, t_ns, info)
            if session.has_pose[row]:
                T = session.T_world_cam[row]
                write(POSE_TOPIC, POSE_STAMPED, t_ns,
                      build.pose(t_ns, T[:3, 3] / 1000.0, _quat_xyzw(T)))  # fmt: skip
        writer.close()
    except BaseException:
        writer.abort()
        shutil.rmtree(out, ignore_errors=True)
        raise
    return BagSummary(out, storage, counts, note)
