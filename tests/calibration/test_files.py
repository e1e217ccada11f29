"""The calibration folder's files (`capture.calib_files`, their one owner): what `calibrate`
writes reads back exactly; the simulated rig's truth is a complete stereo.yaml whose derived
matrices hold for its cameras; a file without the derived matrices still reads; errors name the
file and the key."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from capture.calib_files import (
    CalibrationFileError,
    load_calibration,
    read_handeye_yaml,
    read_stereo_yaml,
    read_time_offset_yaml,
    write_handeye_yaml,
    write_rig_truth,
    write_stereo_yaml,
)
from capture.calibration.commands import STEREO_OUTPUTS, StereoOutcome
from capture.calibration.rectify import rectify
from capture.errors import CalibrationError
from capture.session_errors import SessionFormatError
from hw.sim.rig import SimulatedRig


@pytest.fixture(scope="module")
def truth_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """What `arthromap sim truth-calibration` writes."""
    return write_rig_truth(tmp_path_factory.mktemp("truth") / "calib", SimulatedRig().truth)


def test_a_stereo_calibration_reads_back_exactly(tmp_path: Path, outcome: StereoOutcome) -> None:
    write_stereo_yaml(tmp_path / "stereo.yaml", outcome.calibration, outcome.rectification)
    calibration, rectification = read_stereo_yaml(tmp_path / "stereo.yaml")
    want, want_rect = outcome.calibration, outcome.rectification
    for name in ("K1", "D1", "K2", "D2", "R", "T", "E", "F"):
        got, expected = getattr(calibration, name), getattr(want, name)
        assert np.array_equal(got, expected.reshape(got.shape)), name
    assert (calibration.model, calibration.image_size) == (want.model, want.image_size)
    assert calibration.rms_px == want.rms_px and calibration.mono_rms_px == want.mono_rms_px
    assert rectification is not None and rectification.size == want_rect.size
    for name in ("R1", "R2", "P1", "P2", "Q"):
        assert np.array_equal(getattr(rectification, name), getattr(want_rect, name)), name


def test_the_truth_holds_e_and_f_of_its_cameras(truth_folder: Path) -> None:
    """The simulated rig's truth (made for no rectified size, and not fitted) has E and F of
    its cameras: a point seen by both projects to pixels on each other's epipolar lines
    (x2ᵀ F x1 = 0, here to 1e-9 px of the line)."""
    rig = SimulatedRig().truth.stereo
    calibration, rectification = read_stereo_yaml(truth_folder / "stereo.yaml")
    assert rectification is None and "rect_width" not in (truth_folder / "stereo.yaml").read_text()
    assert np.isnan(calibration.rms_px) and calibration.image_size == (384, 384)
    assert np.allclose(calibration.K1, rig.left.K) and np.allclose(calibration.T_right_left,
                                                                   rig.T_right_left)  # fmt: skip
    rng = np.random.default_rng(0)
    X_left = rng.uniform([-5, -5, 10], [5, 5, 40], (20, 3))
    X_right = X_left @ calibration.R.T + calibration.T
    x1 = (X_left / X_left[:, 2:]) @ calibration.K1.T
    x2 = (X_right / X_right[:, 2:]) @ calibration.K2.T
    lines = x1 @ calibration.F.T  # the epipolar line of each x1 in the right image
    distance_px = np.abs(np.sum(lines * x2, axis=1)) / np.hypot(lines[:, 0], lines[:, 1])
    assert distance_px.max() < 1e-9
    assert np.isclose(np.linalg.norm(calibration.T), 1.52, atol=0.01)  # the rig's baseline, mm


def test_the_truth_folder_loads_whole(truth_folder: Path) -> None:
    truth = SimulatedRig().truth
    rig = load_calibration(truth_folder)
    assert np.allclose(rig.T_sensor_cam, truth.T_sensor_cam)
    assert rig.time_offset_ns == truth.tracker_latency_ns - truth.camera_latency_ns == -15_000_000
    assert read_time_offset_yaml(truth_folder / "time_offset.yaml") == -15_000_000


def test_a_file_without_the_derived_matrices_reads(tmp_path: Path, truth_folder: Path) -> None:
    """Only the calibration itself is required: E and F are derived from it when absent (as in
    truth calibrations written before they were kept), with no fit and no rectification."""
    full, _ = read_stereo_yaml(truth_folder / "stereo.yaml")
    fs = cv2.FileStorage(str(tmp_path / "stereo.yaml"), cv2.FILE_STORAGE_WRITE)
    for name, value in (("model", "pinhole"), ("image_width", 384), ("image_height", 384),
                        ("M1", full.K1), ("D1", full.D1), ("M2", full.K2), ("D2", full.D2),
                        ("R", full.R), ("T", full.T)):  # fmt: skip
        fs.write(name, value)
    fs.release()
    calibration, rectification = read_stereo_yaml(tmp_path / "stereo.yaml")
    assert rectification is None and np.isnan(calibration.rms_px)
    assert np.allclose(calibration.E, full.E, atol=1e-12)
    assert np.allclose(calibration.F, full.F, rtol=1e-9, atol=1e-15)


def _edit(source: Path, target: Path, key: str, value: object) -> Path:
    """`source` with `key` set to `value` (None: left out)."""
    read = cv2.FileStorage(str(source), cv2.FILE_STORAGE_READ)
    write = cv2.FileStorage(str(target), cv2.FILE_STORAGE_WRITE)
    for name in read.root().keys():  # noqa: SIM118 - a FileNode, not a dict
        node = read.getNode(name)
        if name == key:
            if value is not None:
                write.write(name, value)
            continue
        write.write(name, node.mat() if node.isMap() else node.string() if node.isString()
                    else node.real() if node.isReal() else int(node.real()))  # fmt: skip
    read.release()
    write.release()
    return target


@pytest.mark.parametrize(("key", "value", "message"), [
    ("M1", None, "stereo.yaml: missing M1"),
    ("R", np.eye(2), "stereo.yaml: R: 4 values, expected (3, 3)"),
    ("D1", np.array([[np.nan], [0.0]]), "stereo.yaml: D1: not finite"),
    ("D2", np.zeros((3, 1)), "stereo.yaml: D2: 3 coefficients; the pinhole model takes 4 or 5"),
    ("T", "far", "stereo.yaml: T: not a matrix"),
    ("model", "spherical", "stereo.yaml: model: 'spherical' is not one of pinhole, rational"),
    ("image_width", -3, "stereo.yaml: image_width: must be an integer >= 1, got -3"),
    ("Q", None, "stereo.yaml: missing Q"),  # a rectification is whole or absent
])  # fmt: skip
def test_errors_name_the_file_and_the_key(tmp_path: Path, truth_folder: Path, key: str,
                                          value: object, message: str) -> None:  # fmt: skip
    known, _ = read_stereo_yaml(truth_folder / "stereo.yaml")
    write_stereo_yaml(tmp_path / "rectified.yaml", known, rectify(known, (256, 256)))
    path = _edit(tmp_path / "rectified.yaml", tmp_path / "stereo.yaml", key, value)
    with pytest.raises(CalibrationFileError, match=message.replace("(", r"\(").replace(")", r"\)")):
        read_stereo_yaml(path)


def test_a_calibration_file_error_is_both_a_calibration_and_a_session_error(
    tmp_path: Path,
) -> None:
    """So that `calibrate` (CalibrationError) and the session readers (SessionFormatError)
    each report it as theirs."""
    with pytest.raises(CalibrationError) as caught:
        read_stereo_yaml(tmp_path / "stereo.yaml")
    assert isinstance(caught.value, SessionFormatError)
    assert str(caught.value) == f"{tmp_path / 'stereo.yaml'}: missing (no such calibration file)"


def test_a_handeye_that_is_not_rigid_is_refused(tmp_path: Path) -> None:
    T = np.eye(4)
    T[0, 0] = 1.5  # a scale, not a rotation
    write_handeye_yaml(tmp_path / "handeye.yaml", T)
    with pytest.raises(CalibrationFileError, match=r"handeye\.yaml: T_sensor_cam: not a rigid"):
        read_handeye_yaml(tmp_path / "handeye.yaml")


def test_a_folder_with_two_stereo_files_is_refused(tmp_path: Path, truth_folder: Path) -> None:
    shutil.copytree(truth_folder, tmp_path / "calib" / "a")
    shutil.copytree(truth_folder, tmp_path / "calib" / "b")
    with pytest.raises(CalibrationFileError, match=r"holds 2 stereo\.yaml files .*a/stereo"):
        load_calibration(tmp_path / "calib")
    shutil.rmtree(tmp_path / "calib" / "b")
    assert load_calibration(tmp_path / "calib").image_size == (384, 384)  # one, in a subfolder


def test_calibrate_stereo_force_never_takes_the_truth_for_its_own(truth_folder: Path) -> None:
    """`calibrate stereo --force` replaces only a stereo.yaml it wrote (one with its
    rectification): the truth's is not one."""
    stereo_yaml = next(o for o in STEREO_OUTPUTS if o.name == "stereo.yaml")
    assert not stereo_yaml.written_by_us(truth_folder / "stereo.yaml")
