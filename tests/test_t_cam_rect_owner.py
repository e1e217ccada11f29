"""`T_cam_rect` (the rectified left camera in the raw one, rotation R1ᵀ) is built in one place,
`capture.calibration.rectify.Rectification.T_cam_rect`; the dataset reader's rectifier carries
it, and evaluation, offline fusion and the live run take it from there."""

from __future__ import annotations

import re

import numpy as np

from capture.calib_files import RemapRectifier, load_calibration, write_rig_truth
from hw.sim.rig import SimulatedRig
from tests.source_scan import modules_matching


def test_only_the_rectification_builds_t_cam_rect_from_r1() -> None:
    assert modules_matching(re.compile(r"R1\)?\.T\b")) == ["capture/calibration/rectify.py"]


def test_the_dataset_rectifier_carries_the_rectifications_t_cam_rect(tmp_path) -> None:
    rectifier = RemapRectifier(load_calibration(write_rig_truth(tmp_path, SimulatedRig().truth)))
    T = rectifier.T_cam_rect
    np.testing.assert_array_equal(T[:3, :3], rectifier.R1.T)
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
    np.testing.assert_array_equal(T[:3, 3], 0)
    assert not np.allclose(T, np.eye(4))  # the simulated rig's rectification rotates
