"""One Open3D and OpenCV thread in these tests (the machine's cores are shared), one short
recorded session of the ball phantom for the tests that read sessions, and two short
recordings of the simulated rig's cadaver knee through the real drivers (slow: ~0.3 s a
rendered stereo pair): one without truth, as a real rig records it, and one with truth whose
sensor leaves the field for half a second."""

from __future__ import annotations

import cv2
import open3d as o3d
import pytest

from arthromap.cli import main
from capture.calib_files import write_rig_truth
from capture.session import RecorderConfig
from capture.sim_record import record_simulated, sim_rig_config
from hw.sim.rig import SimulatedRig
from tests.fusion.support import record_ball_session

GAP_S = (0.8, 1.3)  # the sensor out of the field (trajectory seconds) in `gap_session`


@pytest.fixture(autouse=True, scope="package")
def _one_thread() -> None:
    o3d.utility.set_max_threads(1)
    cv2.setNumThreads(1)


@pytest.fixture(scope="package")
def ball_session(tmp_path_factory, _one_thread):
    """4 frames, the third without a tracker pose (all with ground truth)."""
    return record_ball_session(tmp_path_factory.mktemp("fusion") / "ball", n=4, refuse=(2,))


@pytest.fixture(scope="package")
def sim_calib(tmp_path_factory):
    return write_rig_truth(tmp_path_factory.mktemp("calib") / "calib", SimulatedRig().truth)


@pytest.fixture(scope="package")
def no_truth_session(tmp_path_factory, sim_calib):
    """1.6 s (40 frames) of the cadaver knee, ``record --sim --no-truth``."""
    out = tmp_path_factory.mktemp("no_truth") / "knee"
    code = main(["record", "--sim", "--look", "cadaver", "--seconds", "1.6", "--no-truth",
                 "--calib", str(sim_calib), "--out", str(out), "--no-fsync"])  # fmt: skip
    assert code == 0
    return out


@pytest.fixture(scope="package")
def gap_session(tmp_path_factory, sim_calib):
    """2.4 s (60 frames) of the cadaver knee with truth, the sensor out of the field for
    `GAP_S`, no dropped frames."""
    out = tmp_path_factory.mktemp("gap") / "gap"
    config = sim_rig_config(2.4, look="cadaver", drop_probability=0.0, sensor_missing_s=GAP_S)
    record_simulated(out, sim_calib, rig_config=config, status=None,
                     recorder_config=RecorderConfig(durable=False))  # fmt: skip
    return out
