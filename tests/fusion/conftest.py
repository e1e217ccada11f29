"""One Open3D and OpenCV thread in these tests (the machine's cores are shared), and one short
recorded session of the ball phantom for the tests that read sessions."""

from __future__ import annotations

import cv2
import open3d as o3d
import pytest

from tests.fusion.support import record_ball_session


@pytest.fixture(autouse=True, scope="package")
def _one_thread() -> None:
    o3d.utility.set_max_threads(1)
    cv2.setNumThreads(1)


@pytest.fixture(scope="package")
def ball_session(tmp_path_factory, _one_thread):
    """4 frames, the third without a tracker pose (all with ground truth)."""
    return record_ball_session(tmp_path_factory.mktemp("fusion") / "ball", n=4, refuse=(2,))
