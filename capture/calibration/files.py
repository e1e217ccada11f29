"""Calibration files: OpenCV FileStorage YAML, ROS camera_info YAML, and atomic output folders.

``stereo.yaml`` holds what OpenCV's stereo samples write (M1 D1 M2 D2 R T E F R1 R2 P1 P2 Q)
plus the model, the raw image size and the rectified size that P1/P2/Q are for; (R, T) map
left-camera points into the right camera (mm). ``left.yaml``/``right.yaml`` are ROS
``camera_info`` files at the raw resolution (their P is for a rectified image of that size, as
ROS expects). ``handeye.yaml`` holds ``T_sensor_cam`` and its residuals.

Everything a command writes goes to a temporary folder beside the output, moved into place only
when it is complete: a failed run leaves nothing half-written. The output folder is checked
before the work starts (`check_output_dir`): it must be new or empty; with ``--force`` an
existing folder is taken, and only the entries the command writes (`Output`, by name, and by a
mark of its content where another command writes a file of the same name) are replaced; what
else it holds is kept, and an input is never replaced, nor a file by a folder.
"""

from __future__ import annotations

import contextlib
import fnmatch
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from capture.calib_files import opencv_reason
from capture.calibration.handeye import HandEyeResult, rms
from capture.calibration.rectify import Rectification
from capture.calibration.stereo import StereoCalibration
from capture.errors import CalibrationError

ROS_MODELS = {"pinhole": "plumb_bob", "rational": "rational_polynomial", "fisheye": "equidistant"}


@dataclass(frozen=True)
class Output:
    """A file (or, with `holds`, a folder) that a command writes into its output folder.
    `mark`: text that every such file of the command contains in its first 4 KiB, telling it from
    a file of the same name that another command wrote (None: the name says it); `holds`: the
    name patterns of what such a folder contains."""

    name: str
    mark: str | None = None
    holds: tuple[str, ...] = ()

    def written_by_us(self, path: Path) -> bool:
        """Whether the entry `path` (named `name`) is an earlier output of the command."""
        if self.holds:
            return path.is_dir() and not path.is_symlink() and all(
                child.is_file() and any(fnmatch.fnmatch(child.name, p) for p in self.holds)
                for child in path.iterdir()
            )  # fmt: skip
        if not path.is_file() or path.is_symlink():
            return False
        if self.mark is None:
            return True
        with path.open("rb") as handle:
            return self.mark.encode() in handle.read(4096)


def is_within(path: Path, folder: Path) -> bool:
    """Whether `path` is `folder` or lies inside it (symbolic links resolved)."""
    return Path(path).resolve().is_relative_to(Path(folder).resolve())


def check_output_dir(
    out: Path, force: bool, outputs: Sequence[Output], inputs: Iterable[Path | None] = ()
) -> None:
    """Raise a `CalibrationError` unless `outputs` may be written into the folder `out`: it is
    new or empty; or `force` is given and each of `outputs` it already holds is an earlier
    output of the command and neither is nor holds one of `inputs` (None entries are
    ignored). Reads only: call it before the work, and again when writing."""
    out = Path(out)
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise CalibrationError(f"--out {out}: exists and is not a folder (--force never "
                               "replaces a file with a folder)")  # fmt: skip
    if not out.exists() or not any(out.iterdir()):
        return
    if not force:
        raise CalibrationError(f"--out {out}: already exists and is not empty (use --force "
                               "to replace the files this command writes there)")  # fmt: skip
    given = [Path(p) for p in inputs if p is not None]
    for output in outputs:
        path = out / output.name
        if not (path.exists() or path.is_symlink()):
            continue
        for source in given:
            if is_within(source, path):
                raise CalibrationError(f"{path}: is (or holds) the input {source}; --force "
                                       "never replaces an input")  # fmt: skip
        if not output.written_by_us(path):
            raise CalibrationError(f"{path}: not written by this command; --force replaces "
                                   "only its own earlier outputs (move it away first)")  # fmt: skip


@contextlib.contextmanager
def atomic_output_dir(
    out: Path, force: bool, outputs: Sequence[Output], inputs: Iterable[Path | None] = (),
) -> Iterator[Path]:  # fmt: skip
    """Yield a temporary folder beside `out` for the command to write `outputs` into; when the
    block succeeds, it becomes `out` (when `out` is new) or its entries replace theirs in `out`
    (`force`: `check_output_dir`, checked again here). A failed block leaves `out` as it was."""
    out = Path(out)
    inputs = list(inputs)
    check_output_dir(out, force, outputs, inputs)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        yield tmp
        if not out.exists():
            tmp.rename(out)
            return
        check_output_dir(out, force, outputs, inputs)
        for output in outputs:
            entry, target = tmp / output.name, out / output.name
            if not entry.exists():
                continue
            if output.holds and target.exists():  # an earlier output folder: removed with tmp
                target.rename(tmp / f".old.{output.name}")
            os.replace(entry, target)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _storage(path: Path, mode: int) -> cv2.FileStorage:
    try:
        storage = cv2.FileStorage(str(path), mode)
    except (cv2.error, SystemError) as error:  # OpenCV's parser error, or it wrapped in this
        raise CalibrationError(f"{path}: not OpenCV YAML ({opencv_reason(error)})") from error
    if not storage.isOpened():
        raise CalibrationError(f"{path}: cannot open as OpenCV FileStorage")
    return storage


def write_stereo_yaml(path: Path, c: StereoCalibration, r: Rectification) -> None:
    fs = _storage(path, cv2.FILE_STORAGE_WRITE)
    try:
        fs.write("model", c.model)
        fs.write("image_width", int(c.image_size[0]))
        fs.write("image_height", int(c.image_size[1]))
        fs.write("rect_width", int(r.size[0]))
        fs.write("rect_height", int(r.size[1]))
        for name, value in (
            ("M1", c.K1),
            ("D1", c.D1),
            ("M2", c.K2),
            ("D2", c.D2),
            ("R", c.R),
            ("T", c.T),
            ("E", c.E),
            ("F", c.F),
            ("R1", r.R1),
            ("R2", r.R2),
            ("P1", r.P1),
            ("P2", r.P2),
            ("Q", r.Q),
        ):
            fs.write(name, np.asarray(value, dtype=np.float64).reshape(value.shape[0], -1))
        fs.write("rms_px", float(c.rms_px))
        fs.write("mono_rms_left_px", float(c.mono_rms_px[0]))
        fs.write("mono_rms_right_px", float(c.mono_rms_px[1]))
        fs.write("baseline_mm", c.baseline_mm)
        fs.write("views", len(c.views))
    finally:
        fs.release()


def read_stereo_yaml(path: str | Path) -> tuple[StereoCalibration, Rectification]:
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"{path}: no such stereo calibration file")
    fs = _storage(path, cv2.FILE_STORAGE_READ)
    try:

        def mat(name: str) -> np.ndarray:
            node = fs.getNode(name)
            if node.empty():
                raise CalibrationError(
                    f"{path}: missing {name} (not a stereo.yaml from arthromap calibrate stereo?)"
                )
            return node.mat()

        model = fs.getNode("model").string() or "pinhole"
        size = (int(fs.getNode("image_width").real()), int(fs.getNode("image_height").real()))
        rect = (int(fs.getNode("rect_width").real()), int(fs.getNode("rect_height").real()))
        R, T = mat("R"), mat("T").reshape(3)
        calibration = StereoCalibration(
            model=model,
            image_size=size,
            K1=mat("M1"),
            D1=mat("D1").ravel(),
            K2=mat("M2"),
            D2=mat("D2").ravel(),
            R=R,
            T=T,
            E=mat("E"),
            F=mat("F"),
            rms_px=fs.getNode("rms_px").real(),
            mono_rms_px=(
                fs.getNode("mono_rms_left_px").real(),
                fs.getNode("mono_rms_right_px").real(),
            ),
        )
        rectification = Rectification(rect, mat("R1"), mat("R2"), mat("P1"), mat("P2"), mat("Q"))
    finally:
        fs.release()
    return calibration, rectification


def camera_info_yaml(
    name: str,
    size: tuple[int, int],
    model: str,
    K: np.ndarray,
    D: np.ndarray,
    R: np.ndarray,
    P: np.ndarray,
) -> str:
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
    """``left.yaml`` and ``right.yaml`` from a rectification at the raw image size."""
    for name, K, D, R, P in (
        ("left", c.K1, c.D1, raw.R1, raw.P1),
        ("right", c.K2, c.D2, raw.R2, raw.P2),
    ):
        text = camera_info_yaml(f"arthroscope_{name}", c.image_size, c.model, K, D, R, P)
        (out / f"{name}.yaml").write_text(text)


def write_handeye_yaml(path: Path, result: HandEyeResult) -> None:
    fs = _storage(path, cv2.FILE_STORAGE_WRITE)
    try:
        fs.write("T_sensor_cam", result.T_sensor_cam)
        fs.write("T_world_board", result.T_world_board)
        fs.write("T_sensor_cam_initial", result.T_sensor_cam_initial)
        fs.write("method", result.method)
        fs.write("views", len(result.views))
        fs.write("rotation_residual_deg_rms", rms(result.rotation_residual_deg))
        fs.write("translation_residual_mm_rms", rms(result.translation_residual_mm))
        fs.write("projected_mm_rms", rms(result.projected_mm))
        fs.write("reprojection_rms_px", float(result.reprojection_rms_px))
        fs.write("rotation_spread_deg", float(result.rotation_spread_deg))
        fs.write("warnings", "; ".join(result.warnings))
    finally:
        fs.release()


def read_handeye_yaml(path: str | Path) -> np.ndarray:
    """`T_sensor_cam` from a hand-eye YAML."""
    fs = _storage(Path(path), cv2.FILE_STORAGE_READ)
    try:
        node = fs.getNode("T_sensor_cam")
        if node.empty():
            raise CalibrationError(f"{path}: no T_sensor_cam")
        return node.mat()
    finally:
        fs.release()
