"""The calibration a session was recorded with: read from (and, for the simulator, written to)
OpenCV FileStorage YAML, and the rectifier that the dataset reader uses.

Files are found by content, not by name, so that any layout `arthromap calibrate` writes works:
the stereo file is the YAML with ``M1, D1, M2, D2, R, T`` (OpenCV's names; ``K1``/``K2`` are
accepted too) and ``image_width``/``image_height`` (or ``image_size``); the hand-eye file holds
``T_sensor_cam`` (4×4, mm); the camera↔tracker offset is ``time_offset_ns`` (the synchroniser's
`offset_ns`) in any of them. YAML is parsed by OpenCV's `FileStorage` (no code execution).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from capture.session_errors import SessionExistsError, SessionFormatError

STEREO_YAML = "stereo.yaml"
HANDEYE_YAML = "handeye.yaml"
TIME_OFFSET_YAML = "time_offset.yaml"
RECT_SIZE = (256, 256)


@dataclass(frozen=True, eq=False)
class RigCalibration:
    """Stereo intrinsics/extrinsics (OpenCV: `R`, `T` map left-camera points into the right
    camera), image size (w, h), distortion `model`, hand-eye `T_sensor_cam` (None if absent)
    and `time_offset_ns`."""

    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray
    image_size: tuple[int, int]
    model: str = "pinhole"
    T_sensor_cam: np.ndarray | None = None
    time_offset_ns: int = 0

    def fingerprint(self, size: tuple[int, int] = RECT_SIZE) -> str:
        digest = hashlib.sha256()
        for array in (self.K1, self.D1, self.K2, self.D2, self.R, self.T):
            digest.update(np.ascontiguousarray(array, np.float64).tobytes())
        digest.update(repr((self.image_size, self.model, tuple(size))).encode())
        return digest.hexdigest()[:16]


def _read_nodes(path: Path) -> dict[str, np.ndarray | float | str]:
    """The top-level values of an OpenCV YAML file: matrices (``!!opencv-matrix``: rows, cols,
    dt, data), numbers, strings and sequences of numbers; other maps (a ROS camera_info's
    ``camera_matrix``, which has no ``dt``) are not ours to read and are left out. A file that
    OpenCV cannot parse (truncated, not YAML) is a `SessionFormatError` naming it."""
    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_FORMAT_YAML)
    except (cv2.error, SystemError) as exc:  # OpenCV's parser error, or it wrapped in this
        raise SessionFormatError(f"{path}: not OpenCV YAML ({opencv_reason(exc)})") from exc
    try:
        if not storage.isOpened():
            raise SessionFormatError(f"{path}: cannot be opened as OpenCV YAML")
        root = storage.root()
        out: dict[str, np.ndarray | float | str] = {}
        for key in root.keys():  # noqa: SIM118 - a FileNode, not a dict
            node = root.getNode(key)
            if node.isMap():
                if not node.getNode("dt").empty() and node.getNode("data").isSeq():
                    out[key] = _matrix(path, key, node)
            elif node.isReal() or node.isInt():
                out[key] = float(node.real())
            elif node.isString():
                out[key] = node.string()
            elif node.isSeq():
                out[key] = np.array([node.at(i).real() for i in range(node.size())])
        return out
    finally:
        storage.release()


def _matrix(path: Path, key: str, node: cv2.FileNode) -> np.ndarray:
    try:
        matrix = node.mat()
    except cv2.error as exc:
        raise SessionFormatError(f"{path}: {key}: not a matrix ({opencv_reason(exc)})") from exc
    if matrix is None:
        raise SessionFormatError(f"{path}: {key}: not a matrix")
    return np.asarray(matrix, np.float64)


def opencv_reason(error: BaseException) -> str:
    """The one-line reason in an OpenCV error (its message spans lines and names C++ files);
    a `SystemError` that wraps one gives the wrapped error's."""
    cause = error.__cause__ or error.__context__
    if isinstance(error, SystemError) and cause is not None:
        error = cause
    text = " ".join(str(error).split())
    return text.split(" error: ", 1)[-1]


def load_calibration(folder: str | Path) -> RigCalibration:
    """Every YAML in `folder` (see the module docstring); errors name the file and the key."""
    folder = Path(folder)
    if not folder.is_dir():
        raise SessionFormatError(f"{folder}: calibration folder not found")
    nodes: dict[str, np.ndarray | float | str] = {}
    where: dict[str, Path] = {}
    for path in sorted([*folder.rglob("*.yaml"), *folder.rglob("*.yml")]):
        for key, value in _read_nodes(path).items():
            nodes.setdefault(key, value)
            where.setdefault(key, path)

    def matrix(names: tuple[str, ...], shape: tuple[int, ...] | None) -> np.ndarray:
        for name in names:
            if name in nodes:
                value = np.asarray(nodes[name], np.float64)
                if shape is not None and value.size != int(np.prod(shape)):
                    raise SessionFormatError(
                        f"{where[name]}: {name} has {value.size} values, expected {shape}"
                    )
                if not np.all(np.isfinite(value)):
                    raise SessionFormatError(f"{where[name]}: {name} is not finite")
                return value.reshape(shape) if shape is not None else value.ravel()
        raise SessionFormatError(f"{folder}: no calibration file holds {' or '.join(names)}")

    if "image_size" in nodes:
        width, height = (int(v) for v in np.asarray(nodes["image_size"]).ravel()[:2])
    elif "image_width" in nodes and "image_height" in nodes:
        width, height = int(nodes["image_width"]), int(nodes["image_height"])  # type: ignore[arg-type]
    elif not (folder / STEREO_YAML).exists():
        raise SessionFormatError(f"{folder / STEREO_YAML}: missing, and no other YAML in {folder} "
                                 "holds the stereo calibration (image_width/image_height, M1, "
                                 "D1, M2, D2, R, T)")  # fmt: skip
    else:
        raise SessionFormatError(f"{folder / STEREO_YAML}: no image_width/image_height (or "
                                 "image_size)")  # fmt: skip
    T_sensor_cam = matrix(("T_sensor_cam",), (4, 4)) if "T_sensor_cam" in nodes else None
    model = nodes.get("model", "pinhole")
    return RigCalibration(
        K1=matrix(("M1", "K1"), (3, 3)),
        D1=matrix(("D1",), None),
        K2=matrix(("M2", "K2"), (3, 3)),
        D2=matrix(("D2",), None),
        R=matrix(("R",), (3, 3)),
        T=matrix(("T",), (3,)),
        image_size=(width, height),
        model=str(model),
        T_sensor_cam=T_sensor_cam,
        time_offset_ns=int(float(nodes.get("time_offset_ns", 0.0))),  # type: ignore[arg-type]
    )


def check_new_folder(folder: str | Path) -> None:
    """A `SessionExistsError` unless `folder` is new or an empty folder."""
    folder = Path(folder)
    if folder.is_symlink() or (folder.exists() and (not folder.is_dir() or any(folder.iterdir()))):
        raise SessionExistsError(f"{folder}: exists and is not an empty folder; a calibration is "
                                 "written only into a new or empty one")  # fmt: skip


def write_calibration(
    folder: str | Path,
    *,
    K1: np.ndarray,
    D1: np.ndarray,
    K2: np.ndarray,
    D2: np.ndarray,
    R: np.ndarray,
    T: np.ndarray,
    image_size: tuple[int, int],
    T_sensor_cam: np.ndarray,
    time_offset_ns: int = 0,
) -> Path:
    """Write `stereo.yaml`, `handeye.yaml` and `time_offset.yaml` into `folder`, a new or empty
    folder (`check_new_folder`: nothing is overwritten)."""
    folder = Path(folder)
    check_new_folder(folder)
    folder.mkdir(parents=True, exist_ok=True)
    flags = cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_FORMAT_YAML
    storage = cv2.FileStorage(str(folder / STEREO_YAML), flags)
    storage.write("model", "pinhole")
    storage.write("image_width", int(image_size[0]))
    storage.write("image_height", int(image_size[1]))
    for name, value in (("M1", K1), ("D1", D1), ("M2", K2), ("D2", D2), ("R", R), ("T", T)):
        storage.write(name, np.asarray(value, np.float64).reshape(-1, 1) if name[0] in "DT"
                      else np.asarray(value, np.float64))  # fmt: skip
    storage.release()
    storage = cv2.FileStorage(str(folder / HANDEYE_YAML), flags)
    storage.write("T_sensor_cam", np.asarray(T_sensor_cam, np.float64))
    storage.release()
    storage = cv2.FileStorage(str(folder / TIME_OFFSET_YAML), flags)
    storage.write("time_offset_ns", int(time_offset_ns))
    storage.release()
    return folder


def write_rig_truth(folder: str | Path, truth: object) -> Path:
    """The simulated rig's true calibration (`hw.sim.rig.RigTruth`) as a calibration folder.
    The offset is the one the synchroniser needs: tracker latency − camera latency."""
    stereo = truth.stereo  # type: ignore[attr-defined]
    T_right_left = stereo.T_right_left
    return write_calibration(
        folder,
        K1=stereo.left.K, D1=stereo.left.dist_coeffs, K2=stereo.right.K,
        D2=stereo.right.dist_coeffs, R=T_right_left[:3, :3], T=T_right_left[:3, 3],
        image_size=(stereo.left.width, stereo.left.height),
        T_sensor_cam=truth.T_sensor_cam,  # type: ignore[attr-defined]
        time_offset_ns=truth.tracker_latency_ns - truth.camera_latency_ns,  # type: ignore[attr-defined]
    )  # fmt: skip


# -- rectification --------------------------------------------------------------------------------
class StereoRectifier(Protocol):
    """What the dataset reader needs from a rectifier: rectified (left, right) of a raw pair,
    the rectified intrinsics `K` (3×3, both eyes), `baseline_mm`, `R1` (rotation from the raw
    left camera into the rectified one), `size` (w, h), and ground truth mapped alike."""

    K: np.ndarray
    baseline_mm: float
    R1: np.ndarray
    size: tuple[int, int]
    fingerprint: str

    def apply(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    def depth(self, depth_mm: np.ndarray) -> np.ndarray: ...

    def labels(self, labels: np.ndarray) -> np.ndarray: ...


class RemapRectifier:
    """`cv2.stereoRectify` straight to `size` and `cv2.remap`, through the calibration
    package's `Rectifier` (its remap tables), plus nearest-neighbour maps for ground truth.

    Depth is z along the rectified axis: a raw z-depth d seen along the rectified ray r
    (r_z = 1) lies at ``d / (R1ᵀ r)_z`` in the rect frame.
    """

    def __init__(self, calibration: RigCalibration, size: tuple[int, int] = RECT_SIZE) -> None:
        from capture.calibration.rectify import Rectifier, rectify
        from capture.calibration.stereo import StereoCalibration

        c = calibration
        zeros = np.zeros((3, 3))
        nan = float("nan")
        stereo = StereoCalibration(model=c.model, image_size=tuple(c.image_size), K1=c.K1,
                                   D1=c.D1, K2=c.K2, D2=c.D2, R=c.R, T=c.T, E=zeros, F=zeros,
                                   rms_px=nan, mono_rms_px=(nan, nan))  # fmt: skip
        rectification = rectify(stereo, tuple(size))
        self._rectifier = Rectifier(stereo, rectification)
        self.K = rectification.K
        self.baseline_mm = rectification.baseline_mm
        self.R1 = np.asarray(rectification.R1, np.float64)
        self.size = (int(size[0]), int(size[1]))
        self.fingerprint = c.fingerprint(self.size)
        self._nearest = cv2.initUndistortRectifyMap(
            c.K1, c.D1, rectification.R1, rectification.P1, self.size, cv2.CV_32FC1
        )
        u, v = np.meshgrid(np.arange(self.size[0]), np.arange(self.size[1]))
        rays = np.stack([(u - self.K[0, 2]) / self.K[0, 0], (v - self.K[1, 2]) / self.K[1, 1],
                         np.ones_like(u, float)], axis=-1)  # fmt: skip
        self._depth_factor = (1.0 / (rays @ self.R1)[..., 2]).astype(np.float32)

    def apply(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self._rectifier.apply(left, right)

    def depth(self, depth_mm: np.ndarray) -> np.ndarray:
        raw = cv2.remap(np.asarray(depth_mm, np.float32), *self._nearest, cv2.INTER_NEAREST)
        return raw * self._depth_factor

    def labels(self, labels: np.ndarray) -> np.ndarray:
        return cv2.remap(np.asarray(labels, np.uint8), *self._nearest, cv2.INTER_NEAREST)
