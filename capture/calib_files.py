"""The calibration folder: the one module that defines, writes and reads its files, the
calibration a session was recorded with (`RigCalibration`, `load_calibration`), and the
rectifier that the dataset reader uses.

A calibration folder (what ``arthromap calibrate stereo|handeye --out`` and ``arthromap sim
truth-calibration`` write, and a session's ``calibration/`` copy of one) holds OpenCV
FileStorage YAML, parsed by OpenCV (no code execution):

    stereo.yaml       ``model`` (pinhole, rational or fisheye), the raw ``image_width`` and
                      ``image_height``, ``M1 D1 M2 D2`` (each eye's intrinsics), ``R T``
                      (OpenCV's: they map left-camera points into the right camera, mm),
                      ``E F``, the fit (``rms_px``, ``mono_rms_left_px``, ``mono_rms_right_px``,
                      ``views``; NaN and 0 for a calibration known rather than measured, as the
                      simulator's truth), ``baseline_mm``, and when the calibration was made for
                      a rectified size, ``rect_width rect_height R1 R2 P1 P2 Q`` (P1/P2/Q are
                      for that size). Read back: the calibration; ``E F`` and the fit (derived
                      from it, and NaN, in a file without them); the rectification (None in a
                      file without one); ``baseline_mm`` and ``views`` are for people.
    handeye.yaml      ``T_sensor_cam`` (4×4, mm); from a hand-eye solve also ``T_world_board``,
                      ``T_sensor_cam_initial``, ``method``, ``views``, the residuals and
                      ``warnings``.
    time_offset.yaml  ``time_offset_ns``: the synchroniser's camera↔tracker ``offset_ns``.
    left.yaml, right.yaml   ROS ``camera_info`` at the raw resolution (camera_calibration_
                      parsers' layout; their P is for a rectified image of that size, as ROS
                      expects): written for ROS tools, never read here.

`load_calibration` finds each file by its name, at the top of the folder or in a subfolder (a
``calibrate --out`` folder copied in whole), and refuses two of one name. Errors are
`CalibrationFileError`s naming the file and the key.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import cv2
import numpy as np

from capture.calibration.rectify import Rectification, Rectifier, rectify
from capture.calibration.stereo import MODELS, StereoCalibration
from capture.errors import CalibrationError
from capture.session_errors import SessionExistsError, SessionFormatError

if TYPE_CHECKING:
    from capture.calibration.handeye import HandEyeResult
    from hw.sim.rig import RigTruth

STEREO_YAML = "stereo.yaml"
HANDEYE_YAML = "handeye.yaml"
TIME_OFFSET_YAML = "time_offset.yaml"
RECT_SIZE = (256, 256)
ROS_MODELS = {"pinhole": "plumb_bob", "rational": "rational_polynomial", "fisheye": "equidistant"}
# the distortion coefficients OpenCV takes, by model (cv2.fisheye: k1..k4)
_DISTORTION_SIZES = {"pinhole": (4, 5, 8, 12, 14), "rational": (8, 12, 14), "fisheye": (4,)}
_RECTIFICATION_KEYS = ("rect_width", "rect_height", "R1", "R2", "P1", "P2", "Q")


class CalibrationFileError(SessionFormatError, CalibrationError):
    """A calibration file is missing or malformed (the message names the file and the key): a
    bad calibration input, and in a session's ``calibration/`` a bad session file."""


@dataclass(frozen=True, eq=False)
class RigCalibration:
    """Stereo intrinsics/extrinsics (OpenCV: `R`, `T` map left-camera points into the right
    camera, mm), image size (w, h), distortion `model`, hand-eye `T_sensor_cam` (4×4, mm; None
    if absent) and `time_offset_ns`."""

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

    @property
    def stereo(self) -> StereoCalibration:
        """The stereo part, as the calibration package's `StereoCalibration` (known: no fit)."""
        return StereoCalibration.known(self.model, self.image_size, self.K1, self.D1, self.K2,
                                       self.D2, self.R, self.T)  # fmt: skip

    def fingerprint(self, size: tuple[int, int] = RECT_SIZE) -> str:
        digest = hashlib.sha256()
        for array in (self.K1, self.D1, self.K2, self.D2, self.R, self.T):
            digest.update(np.ascontiguousarray(array, np.float64).tobytes())
        digest.update(repr((self.image_size, self.model, tuple(size))).encode())
        return digest.hexdigest()[:16]


def opencv_reason(error: BaseException) -> str:
    """The one-line reason in an OpenCV error (its message spans lines and names C++ files);
    a `SystemError` that wraps one gives the wrapped error's."""
    cause = error.__cause__ or error.__context__
    if isinstance(error, SystemError) and cause is not None:
        error = cause
    text = " ".join(str(error).split())
    return text.split(" error: ", 1)[-1]


# -- reading and writing one file -----------------------------------------------------------------
class _Reader:
    """The top-level keys of one OpenCV YAML file; each getter names the file and the key."""

    def __init__(self, path: Path, storage: cv2.FileStorage) -> None:
        self.path, self._storage = path, storage

    def fail(self, key: str, message: str) -> CalibrationFileError:
        return CalibrationFileError(f"{self.path}: {key}: {message}")

    def has(self, key: str) -> bool:
        return not self._storage.getNode(key).empty()

    def _node(self, key: str) -> cv2.FileNode:
        node = self._storage.getNode(key)
        if node.empty():
            raise CalibrationFileError(f"{self.path}: missing {key}")
        return node

    def matrix(self, key: str, shape: tuple[int, ...] | None) -> np.ndarray:
        """An ``!!opencv-matrix`` of `shape` (None: any, returned flat), finite."""
        node = self._node(key)
        if not node.isMap() or node.getNode("dt").empty():
            raise self.fail(key, "not a matrix (!!opencv-matrix)")
        if node.getNode("data").empty():
            raise CalibrationFileError(f"{self.path}: not OpenCV YAML ({key}: an !!opencv-matrix "
                                       "without its data: a truncated file?)")  # fmt: skip
        try:
            value = node.mat()
        except cv2.error as exc:
            raise CalibrationFileError(
                f"{self.path}: not OpenCV YAML ({key}: {opencv_reason(exc)})"
            ) from exc
        if value is None:
            raise self.fail(key, "not a matrix")
        value = np.asarray(value, np.float64)
        if shape is not None and value.size != int(np.prod(shape)):
            raise self.fail(key, f"{value.size} values, expected {shape}")
        if not np.all(np.isfinite(value)):
            raise self.fail(key, "not finite")
        return value.reshape(shape) if shape is not None else value.ravel()

    def number(self, key: str) -> float:
        node = self._node(key)
        if not (node.isReal() or node.isInt()):
            raise self.fail(key, "not a number")
        return float(node.real())

    def integer(self, key: str, least: int) -> int:
        node = self._node(key)
        if not node.isInt() or node.real() < least:
            shown = f"{node.real():g}" if node.isInt() or node.isReal() else repr(node.string())
            raise self.fail(key, f"must be an integer >= {least}, got {shown}")
        return int(node.real())

    def text(self, key: str) -> str:
        node = self._node(key)
        if not node.isString():
            raise self.fail(key, "not a string")
        return node.string()


@contextlib.contextmanager
def _reading(path: Path) -> Iterator[_Reader]:
    if not path.is_file():
        raise CalibrationFileError(f"{path}: missing (no such calibration file)")
    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_FORMAT_YAML)
    except (cv2.error, SystemError) as exc:  # OpenCV's parser error, or it wrapped in this
        raise CalibrationFileError(f"{path}: not OpenCV YAML ({opencv_reason(exc)})") from exc
    try:
        if not storage.isOpened():
            raise CalibrationFileError(f"{path}: cannot be opened as OpenCV YAML")
        yield _Reader(path, storage)
    finally:
        storage.release()


@contextlib.contextmanager
def _writing(path: Path) -> Iterator[cv2.FileStorage]:
    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_FORMAT_YAML)
    except (cv2.error, SystemError) as exc:
        raise CalibrationFileError(f"{path}: cannot be written ({opencv_reason(exc)})") from exc
    if not storage.isOpened():
        raise CalibrationFileError(f"{path}: cannot be opened for writing")
    try:
        yield storage
    finally:
        storage.release()


def _column(value: np.ndarray) -> np.ndarray:
    """`value` as OpenCV's samples write it: a matrix, vectors as a column."""
    value = np.asarray(value, np.float64)
    return value.reshape(value.shape[0], -1)


# -- stereo.yaml ----------------------------------------------------------------------------------
def write_stereo_yaml(
    path: Path, calibration: StereoCalibration, rectification: Rectification | None = None
) -> None:
    """`calibration` (and the `rectification` made for it, if any) as stereo.yaml at `path`."""
    c = calibration
    with _writing(Path(path)) as fs:
        fs.write("model", c.model)
        fs.write("image_width", int(c.image_size[0]))
        fs.write("image_height", int(c.image_size[1]))
        if rectification is not None:
            fs.write("rect_width", int(rectification.size[0]))
            fs.write("rect_height", int(rectification.size[1]))
        for name, value in (("M1", c.K1), ("D1", c.D1), ("M2", c.K2), ("D2", c.D2), ("R", c.R),
                            ("T", c.T), ("E", c.E), ("F", c.F)):  # fmt: skip
            fs.write(name, _column(value))
        if rectification is not None:
            r = rectification
            for name, value in (("R1", r.R1), ("R2", r.R2), ("P1", r.P1), ("P2", r.P2),
                                ("Q", r.Q)):  # fmt: skip
                fs.write(name, _column(value))
        fs.write("rms_px", float(c.rms_px))
        fs.write("mono_rms_left_px", float(c.mono_rms_px[0]))
        fs.write("mono_rms_right_px", float(c.mono_rms_px[1]))
        fs.write("baseline_mm", c.baseline_mm)
        fs.write("views", len(c.views))


def read_stereo_yaml(path: str | Path) -> tuple[StereoCalibration, Rectification | None]:
    """The calibration in the stereo.yaml at `path` and its rectification (None when the file
    has none); see the module docstring for what is required."""
    with _reading(Path(path)) as f:
        model = f.text("model")
        if model not in MODELS:
            raise f.fail("model", f"{model!r} is not one of {', '.join(MODELS)}")
        size = (f.integer("image_width", 1), f.integer("image_height", 1))
        D1, D2 = (f.matrix(key, None) for key in ("D1", "D2"))
        for key, D in (("D1", D1), ("D2", D2)):
            if D.size not in _DISTORTION_SIZES[model]:
                raise f.fail(key, f"{D.size} coefficients; the {model} model takes "
                                  f"{' or '.join(map(str, _DISTORTION_SIZES[model]))}")  # fmt: skip
        known = StereoCalibration.known(model, size, f.matrix("M1", (3, 3)), D1,
                                        f.matrix("M2", (3, 3)), D2, f.matrix("R", (3, 3)),
                                        f.matrix("T", (3,)))  # fmt: skip
        fit: dict[str, Any] = {}
        if f.has("rms_px"):
            mono = (f.number("mono_rms_left_px"), f.number("mono_rms_right_px"))
            fit = {"rms_px": f.number("rms_px"), "mono_rms_px": mono}
        derived: dict[str, Any] = {}
        if f.has("E"):
            derived = {"E": f.matrix("E", (3, 3)), "F": f.matrix("F", (3, 3))}
        calibration = dataclasses.replace(known, **derived, **fit)
        rectification = None
        if any(f.has(key) for key in _RECTIFICATION_KEYS):
            rectification = Rectification(
                (f.integer("rect_width", 1), f.integer("rect_height", 1)),
                f.matrix("R1", (3, 3)), f.matrix("R2", (3, 3)), f.matrix("P1", (3, 4)),
                f.matrix("P2", (3, 4)), f.matrix("Q", (4, 4)),
            )  # fmt: skip
    return calibration, rectification


# -- handeye.yaml, time_offset.yaml ---------------------------------------------------------------
def write_handeye_yaml(
    path: Path, T_sensor_cam: np.ndarray, estimate: HandEyeResult | None = None
) -> None:
    """`T_sensor_cam` (4×4, mm) as handeye.yaml at `path`; `estimate`: the hand-eye solve it
    comes from, whose board pose, method, views and residuals are written beside it (None for a
    transform known rather than estimated: the simulator's truth)."""
    with _writing(Path(path)) as fs:
        fs.write("T_sensor_cam", np.asarray(T_sensor_cam, np.float64).reshape(4, 4))
        if estimate is None:
            return
        from capture.calibration.handeye import rms

        fs.write("T_world_board", estimate.T_world_board)
        fs.write("T_sensor_cam_initial", estimate.T_sensor_cam_initial)
        fs.write("method", estimate.method)
        fs.write("views", len(estimate.views))
        fs.write("rotation_residual_deg_rms", rms(estimate.rotation_residual_deg))
        fs.write("translation_residual_mm_rms", rms(estimate.translation_residual_mm))
        fs.write("projected_mm_rms", rms(estimate.projected_mm))
        fs.write("reprojection_rms_px", float(estimate.reprojection_rms_px))
        fs.write("rotation_spread_deg", float(estimate.rotation_spread_deg))
        fs.write("warnings", "; ".join(estimate.warnings))


def read_handeye_yaml(path: str | Path) -> np.ndarray:
    """`T_sensor_cam` (4×4, mm) of the handeye.yaml at `path`, checked to be a rigid
    transform."""
    with _reading(Path(path)) as f:
        T = f.matrix("T_sensor_cam", (4, 4))
        R = T[:3, :3]
        if not (np.allclose(T[3], [0, 0, 0, 1]) and np.allclose(R @ R.T, np.eye(3), atol=1e-6)
                and np.linalg.det(R) > 0):  # fmt: skip
            raise f.fail("T_sensor_cam", "not a rigid transform (rotation and translation)")
    return T


def write_time_offset_yaml(path: Path, offset_ns: int) -> None:
    """The synchroniser's camera↔tracker `offset_ns` as time_offset.yaml at `path`."""
    with _writing(Path(path)) as fs:
        fs.write("time_offset_ns", int(offset_ns))


def read_time_offset_yaml(path: str | Path) -> int:
    """`time_offset_ns` (ns) of the time_offset.yaml at `path`."""
    with _reading(Path(path)) as f:
        value = f.number("time_offset_ns")
        if value != int(value):
            raise f.fail("time_offset_ns", f"{value!r} is not a whole number of ns")
    return int(value)


# -- ROS camera_info ------------------------------------------------------------------------------
def camera_info_yaml(
    name: str, size: tuple[int, int], model: str, K: np.ndarray, D: np.ndarray, R: np.ndarray,
    P: np.ndarray,
) -> str:  # fmt: skip
    """A ROS ``camera_info`` YAML document (camera_calibration_parsers' layout)."""

    def block(rows: int, cols: int, values: np.ndarray) -> str:
        data = ", ".join(f"{float(v):.10g}" for v in np.asarray(values).ravel())
        return f"  rows: {rows}\n  cols: {cols}\n  data: [{data}]\n"

    return (
        f"image_width: {size[0]}\nimage_height: {size[1]}\ncamera_name: {name}\n"
        f"camera_matrix:\n{block(3, 3, K)}"
        f"distortion_model: {ROS_MODELS[model]}\n"
        f"distortion_coefficients:\n{block(1, len(np.ravel(D)), D)}"
        f"rectification_matrix:\n{block(3, 3, R)}"
        f"projection_matrix:\n{block(3, 4, P)}"
    )


def write_camera_infos(out: Path, c: StereoCalibration, raw: Rectification) -> None:
    """``left.yaml`` and ``right.yaml`` into `out`, from a rectification at the raw size."""
    for name, K, D, R, P in (
        ("left", c.K1, c.D1, raw.R1, raw.P1),
        ("right", c.K2, c.D2, raw.R2, raw.P2),
    ):
        text = camera_info_yaml(f"arthroscope_{name}", c.image_size, c.model, K, D, R, P)
        (Path(out) / f"{name}.yaml").write_text(text)


# -- the folder -----------------------------------------------------------------------------------
def _find(folder: Path, name: str, required: bool) -> Path | None:
    """The one file called `name` in `folder` or below it; None when there is none and it is
    not `required`."""
    found = sorted(p for p in folder.rglob(name) if p.is_file())
    if len(found) > 1:
        raise CalibrationFileError(f"{folder}: holds {len(found)} {name} files "
                                   f"({', '.join(str(p) for p in found)}); keep one")  # fmt: skip
    if not found and required:
        raise CalibrationFileError(f"{folder / name}: missing (no stereo calibration in "
                                   f"{folder})")  # fmt: skip
    return found[0] if found else None


def load_calibration(folder: str | Path) -> RigCalibration:
    """The calibration in `folder`: its stereo.yaml (required), handeye.yaml and
    time_offset.yaml (optional: no `T_sensor_cam`, an offset of 0)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise CalibrationFileError(f"{folder}: calibration folder not found")
    stereo_path = _find(folder, STEREO_YAML, required=True)
    assert stereo_path is not None
    stereo, _ = read_stereo_yaml(stereo_path)
    handeye = _find(folder, HANDEYE_YAML, required=False)
    offset = _find(folder, TIME_OFFSET_YAML, required=False)
    return RigCalibration(
        K1=stereo.K1, D1=stereo.D1, K2=stereo.K2, D2=stereo.D2, R=stereo.R, T=stereo.T,
        image_size=stereo.image_size, model=stereo.model,
        T_sensor_cam=None if handeye is None else read_handeye_yaml(handeye),
        time_offset_ns=0 if offset is None else read_time_offset_yaml(offset),
    )  # fmt: skip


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
    model: str = "pinhole",
) -> Path:
    """A known calibration (intrinsics, `R`, `T` in mm, `T_sensor_cam` 4×4 mm, the offset in
    ns) as `stereo.yaml` (E and F derived, no fit, no rectification: it was made for no
    rectified size), `handeye.yaml` and `time_offset.yaml` in `folder`, a new or empty folder
    (`check_new_folder`: nothing is overwritten)."""
    folder = Path(folder)
    check_new_folder(folder)
    stereo = StereoCalibration.known(model, image_size, K1, D1, K2, D2, R, T)
    folder.mkdir(parents=True, exist_ok=True)
    write_stereo_yaml(folder / STEREO_YAML, stereo)
    write_handeye_yaml(folder / HANDEYE_YAML, T_sensor_cam)
    write_time_offset_yaml(folder / TIME_OFFSET_YAML, time_offset_ns)
    return folder


def write_rig_truth(folder: str | Path, truth: RigTruth) -> Path:
    """The simulated rig's true calibration as a calibration folder (`write_calibration`).
    The offset is the one the synchroniser needs: tracker latency − camera latency."""
    stereo = truth.stereo
    T_right_left = stereo.T_right_left
    return write_calibration(
        folder,
        K1=stereo.left.K, D1=stereo.left.dist_coeffs, K2=stereo.right.K,
        D2=stereo.right.dist_coeffs, R=T_right_left[:3, :3], T=T_right_left[:3, 3],
        image_size=(stereo.left.width, stereo.left.height), T_sensor_cam=truth.T_sensor_cam,
        time_offset_ns=truth.tracker_latency_ns - truth.camera_latency_ns,
    )  # fmt: skip


# -- rectification --------------------------------------------------------------------------------
class StereoRectifier(Protocol):
    """What the dataset reader needs from a rectifier: rectified (left, right) of a raw pair
    (`apply_eye`: one eye of it), the rectified intrinsics `K` (3×3, both eyes), `baseline_mm`,
    `R1` (rotation from the raw left camera into the rectified one), `T_cam_rect` (4×4, the
    rect frame in the raw left camera: rotation ``R1ᵀ``, so ``T_world_rect = T_world_cam @
    T_cam_rect``), `size` (w, h), and ground truth mapped alike."""

    K: np.ndarray
    baseline_mm: float
    R1: np.ndarray
    T_cam_rect: np.ndarray
    size: tuple[int, int]
    fingerprint: str

    def apply(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    def apply_eye(self, eye: str, image: np.ndarray) -> np.ndarray: ...

    def depth(self, depth_mm: np.ndarray) -> np.ndarray: ...

    def labels(self, labels: np.ndarray) -> np.ndarray: ...


class RemapRectifier:
    """`cv2.stereoRectify` straight to `size` and `cv2.remap`, through the calibration
    package's `Rectifier` (its remap tables), plus nearest-neighbour maps for ground truth.

    Depth is z along the rectified axis: a raw z-depth d seen along the rectified ray r
    (r_z = 1) lies at ``d / (R1ᵀ r)_z`` in the rect frame.
    """

    def __init__(self, calibration: RigCalibration, size: tuple[int, int] = RECT_SIZE) -> None:
        c = calibration
        stereo = c.stereo
        rectification = rectify(stereo, tuple(size))
        self._rectifier = Rectifier(stereo, rectification)
        self.K = rectification.K
        self.baseline_mm = rectification.baseline_mm
        self.R1 = np.asarray(rectification.R1, np.float64)
        self.T_cam_rect = rectification.T_cam_rect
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

    def apply_eye(self, eye: str, image: np.ndarray) -> np.ndarray:
        """One eye's raw image rectified (`eye`: "left" or "right")."""
        return self._rectifier.apply_eye(eye, image)

    def depth(self, depth_mm: np.ndarray) -> np.ndarray:
        raw = cv2.remap(np.asarray(depth_mm, np.float32), *self._nearest, cv2.INTER_NEAREST)
        return raw * self._depth_factor

    def labels(self, labels: np.ndarray) -> np.ndarray:
        return cv2.remap(np.asarray(labels, np.uint8), *self._nearest, cv2.INTER_NEAREST)
