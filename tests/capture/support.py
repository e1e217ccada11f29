"""Synthetic sessions for the capture tests: textured frames, a known trajectory, samples."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from capture.calib_files import write_calibration
from capture.session import GroundTruth, RecorderConfig, SessionRecorder
from hw.endoscope.source import StereoFrame
from hw.ndi.replies import HandleStatus
from hw.ndi.sample import ToolSample

PERIOD_NS = 40_000_000
T_SENSOR_CAM = np.eye(4)
T_SENSOR_CAM[:3, :3] = Rotation.from_euler("xyz", [4, -7, 95], degrees=True).as_matrix()
T_SENSOR_CAM[:3, 3] = [1.8, -2.4, -6.5]


def image(i: int, size: int = 384) -> np.ndarray:
    yy, xx = np.mgrid[0:size, 0:size]
    base = 128 + 60 * np.sin(xx / 9.0 + i * 0.3) * np.cos(yy / 13.0)
    return np.repeat(base[..., None], 3, axis=2).astype(np.uint8)


def T_world_cam(i: int) -> np.ndarray:
    """A known camera trajectory: 0.2 mm and 0.5° per frame."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [0.5 * i, 0.2 * i, -0.1 * i], degrees=True).as_matrix()
    T[:3, 3] = [0.2 * i, -0.1 * i, 50 + 0.05 * i]
    return T


def T_world_cam_true(i: int) -> np.ndarray:
    """The true camera pose of frame i in synthetic sessions: the tracked `T_world_cam(i)` off
    by a few tenths of a mm and of a degree that change from frame to frame (tracker error)."""
    error = np.eye(4)
    error[:3, :3] = Rotation.from_euler("xz", [0.2 * np.cos(i), 0.3 * np.sin(i)],
                                        degrees=True).as_matrix()  # fmt: skip
    error[:3, 3] = [0.3 * np.sin(i), -0.2 * np.cos(i), 0.1]
    return T_world_cam(i) @ error


def frame(i: int, size: int = 384) -> StereoFrame:
    left = image(i, size)
    return StereoFrame(left=left, right=np.roll(left, 3, axis=1), t_ns=10**12 + i * PERIOD_NS,
                       t_device_ns=5 * 10**9 + i * PERIOD_NS, sequence=i + i // 10,
                       dropped_before=1 if i and i % 10 == 0 else 0)  # fmt: skip


def sample(j: int) -> ToolSample:
    return ToolSample(handle=0x0A, t_ns=10**12 + j * 25_000_000, frame=j,
                      status=HandleStatus.VALID, port_status=1, system_status=0,
                      rotation_xyzw=(0.0, 0.0, 0.0, 1.0), translation_mm=(1.0, 2.0, 3.0),
                      error_mm=0.1)  # fmt: skip


def record(path, n: int, *, config: RecorderConfig | None = None, refuse_every: int = 7,
           gt: bool = False, size: int = 384, disk=None,
           calib=None) -> SessionRecorder:  # fmt: skip
    """Record n frames (every `refuse_every`-th without a pose) and 1.6 samples per frame;
    with `gt`, ground-truth depth and labels of the left eye and the true pose
    `T_world_cam_true(i)` of every frame (refused ones too)."""
    rec = SessionRecorder(path, T_SENSOR_CAM, config=config or RecorderConfig(durable=False),
                          calibration_dir=calib, disk=disk, truth=gt)  # fmt: skip
    rec.open()
    j = 0
    for i in range(n):
        while j * 25_000_000 <= i * PERIOD_NS:
            rec.add_sample(sample(j))
            j += 1
        T_ws = T_world_cam(i) @ np.linalg.inv(T_SENSOR_CAM)
        refused = refuse_every and i % refuse_every == 3
        truth = None
        if gt:
            depth = np.full((size, size), 20.0 + i, np.float32)
            labels = np.full((size, size), i % 5, np.uint8)
            truth = GroundTruth({"left": depth}, {"left": labels}, T_world_cam_true(i))
        reason = "NO_SAMPLE_AFTER" if refused else "OK"
        t_sync = 10**12 + i * PERIOD_NS - 15_000_000
        rec.add_frame(frame(i, size), t_sync, None if refused else T_ws, reason, truth)
    return rec


def calibration(folder, size: int = 384):
    f = 200.0 * size / 384
    K = np.array([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]])
    return write_calibration(folder, K1=K, D1=np.zeros(5), K2=K, D2=np.zeros(5), R=np.eye(3),
                             T=np.array([-1.52, 0, 0]), image_size=(size, size),
                             T_sensor_cam=T_SENSOR_CAM, time_offset_ns=-15_000_000)  # fmt: skip
