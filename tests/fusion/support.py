"""Small scenes for the fusion tests: a labelled ball and a tilted plane as `TruthSurface`s,
pinhole views of them as (RectifiedFrame, Prediction) pairs, and a short recorded session of a
ball phantom through the simulated arthroscope (raw, distorted 384² frames with ground truth)."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import open3d as o3d

from capture.calib_files import write_rig_truth
from capture.session import GroundTruth, RecorderConfig, SessionRecorder
from hw.endoscope.source import StereoFrame
from hw.sim.camera import arthroscope_rig
from hw.sim.motion import look_at
from hw.sim.phantom import Phantom, ellipsoid, knee_phantom
from hw.sim.render import StereoRenderer
from hw.sim.rig import RigConfig, knee_trajectory
from inference.fusion.evaluate import TruthSurface
from inference.fusion.render import class_rgb
from inference.fusion.types import Prediction, RectifiedFrame

SIZE = (96, 96)
BALL_CENTRE = np.array([0.0, 0.0, 0.0])
BALL_RADIUS_MM = 6.0
PERIOD_NS = 40_000_000


def pinhole_K(size: tuple[int, int] = SIZE, f: float = 80.0) -> np.ndarray:
    w, h = size
    return np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])


def ball_part(radius: float = BALL_RADIUS_MM) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A sphere's (vertices, triangles, labels): cartilage (1) where x < 0, meniscus (2)."""
    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=60)
    vertices = np.asarray(sphere.vertices) + BALL_CENTRE
    triangles = np.asarray(sphere.triangles)
    labels = np.where(vertices[triangles].mean(axis=1)[:, 0] < BALL_CENTRE[0], 1, 2)
    return vertices, triangles, labels.astype(np.uint8)


def ball_truth() -> TruthSurface:
    return TruthSurface(*ball_part())


def plane_truth(normal: np.ndarray, point: np.ndarray, label: int = 1,
                half_mm: float = 40.0) -> TruthSurface:  # fmt: skip
    """A square of side 2·`half_mm` through `point` with unit `normal`, one class."""
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    a = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    corners = [point + half_mm * (sa * a + sb * b) for sa, sb in ((-1, -1), (1, -1), (1, 1),
                                                                    (-1, 1))]  # fmt: skip
    return TruthSurface(np.array(corners), np.array([[0, 1, 2], [0, 2, 3]]),
                        np.full(2, label, np.uint8))  # fmt: skip


def around(target: np.ndarray, distance: float, n: int,
           spread_deg: float = 30.0) -> list[np.ndarray]:  # fmt: skip
    """`n` camera poses `distance` mm from `target` looking at it, from directions spread over
    a cone of `spread_deg` around −y (the first one on it)."""
    axis = np.array([0.0, -1.0, 0.0])
    side = np.cross(axis, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    up = np.cross(side, axis)
    poses = []
    for k in range(n):
        tilt = np.radians(spread_deg) * (0 if k == 0 else 1)
        turn = 2 * np.pi * k / max(n - 1, 1)
        direction = np.cos(tilt) * axis + np.sin(tilt) * (np.cos(turn) * side + np.sin(turn) * up)
        poses.append(look_at(target + distance * direction, target, up))
    return poses


def arc(target: np.ndarray, distance: float, n: int, spread_deg: float = 20.0) -> list[np.ndarray]:
    """`n` camera poses `distance` mm from `target` looking at it, along an arc of `spread_deg`
    through −y (a smooth sweep: no pose jumps between neighbours)."""
    angles = np.radians(np.linspace(-spread_deg / 2, spread_deg / 2, n))
    up = np.array([0.0, 0.0, 1.0])
    return [look_at(target + distance * np.array([np.sin(a), -np.cos(a), 0.0]), target, up)
            for a in angles]  # fmt: skip


def view(truth: TruthSurface, T_world_cam: np.ndarray, index: int = 0,
         K: np.ndarray | None = None, size: tuple[int, int] = SIZE,
         labels: np.ndarray | None = None) -> tuple[RectifiedFrame, Prediction]:  # fmt: skip
    """The true depth and labels of `truth` seen from `T_world_cam`, as a frame (images in the
    class colours) and its prediction; `labels` overrides the true ones."""
    K = pinhole_K(size) if K is None else K
    depth, true_labels = truth.cast(K, size, T_world_cam)
    labels = true_labels if labels is None else labels
    image = class_rgb(labels.reshape(-1)).reshape(*labels.shape, 3)
    frame = RectifiedFrame(t_ns=index * PERIOD_NS, index=index, left=image, right=image, K=K,
                           baseline_mm=1.52, T_world_cam=T_world_cam, depth_mm=depth,
                           labels=labels, T_world_cam_true=T_world_cam)  # fmt: skip
    return frame, Prediction(depth_mm=depth, labels=labels)


def ball_phantom() -> Phantom:
    """Two overlapping balls, cartilage (1) on the left and meniscus (2) on the right."""
    r = BALL_RADIUS_MM
    offset = np.array([r / 2, 0.0, 0.0])
    return Phantom(
        [
            ellipsoid("left", 1, BALL_CENTRE - offset, (r, r, r), 50),
            ellipsoid("right", 2, BALL_CENTRE + offset, (r, r, r), 50),
        ]
    )


def record_session(folder: Path, phantom: Phantom, poses: list[np.ndarray],
                   refuse: tuple[int, ...] = (), devices: dict | None = None) -> Path:  # fmt: skip
    """A session of `phantom` seen from `poses` through the simulated arthroscope (raw,
    distorted 384² frames, true calibration), tracker poses exact but refused at the rows
    `refuse`, with ground-truth depth, labels and poses; its folder, ``folder/session``."""
    rig = arthroscope_rig()
    T_sensor_cam = np.eye(4)
    truth = SimpleNamespace(stereo=rig, T_sensor_cam=T_sensor_cam, tracker_latency_ns=0,
                            camera_latency_ns=0)  # fmt: skip
    calibration = write_rig_truth(folder / "calibration", truth)
    renderer = StereoRenderer(phantom, rig, seed=1, threads=1)
    recorder = SessionRecorder(folder / "session", T_sensor_cam, calibration_dir=calibration,
                               config=RecorderConfig(durable=False), devices=devices,
                               truth=True)  # fmt: skip
    with recorder:
        for i, T in enumerate(poses):
            stereo = renderer.render(T)
            t_ns = 10**12 + i * PERIOD_NS
            frame = StereoFrame(left=stereo.left.bgr, right=stereo.right.bgr, t_ns=t_ns,
                                t_device_ns=t_ns, sequence=i, dropped_before=0)  # fmt: skip
            gt = GroundTruth({"left": stereo.left.depth_mm}, {"left": stereo.left.labels}, T)
            if i in refuse:
                recorder.add_frame(frame, t_ns, None, "NO_SAMPLE_AFTER", gt)
            else:
                recorder.add_frame(frame, t_ns, T, "OK", gt)
    return folder / "session"


def record_ball_session(folder: Path, n: int = 4, refuse: tuple[int, ...] = ()) -> Path:
    """`n` frames of the ball phantom along an arc (not a simulated rig's session: no map
    scores)."""
    return record_session(folder, ball_phantom(), arc(BALL_CENTRE, 11.0, n, 24.0), refuse)


def record_knee_session(folder: Path, n: int = 4) -> Path:
    """`n` frames of the simulated rig's knee along its trajectory at 25 fps, recorded as
    `arthromap record --sim` records it (the rig config in the manifest: map scores)."""
    config = RigConfig()
    phantom = knee_phantom(config.look, config.seed)
    trajectory = knee_trajectory(phantom, config)
    poses = [trajectory.pose_at(i * PERIOD_NS / 1e9) for i in range(n)]
    return record_session(folder, phantom, poses, devices={"simulated_rig": config.as_dict()})
