"""The OpenCV fallback: drop inference from timestamps, and the capture path on a video file
(the V4L2 backend needs a device this machine does not have)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from hw.endoscope import EndoscopeDeviceError
from hw.endoscope.opencv import OpenCVStereoSource, inferred_drops

PERIOD_NS = 40_000_000


@pytest.mark.parametrize(
    "gap_ns, drops",
    [(40_000_000, 0), (47_000_000, 0), (61_000_000, 1), (80_000_000, 1), (200_000_000, 4)],
)
def test_drops_are_inferred_from_timestamp_gaps(gap_ns, drops):
    assert inferred_drops(10**12, 10**12 + gap_ns, PERIOD_NS) == drops
    assert inferred_drops(None, 10**12, PERIOD_NS) == 0


def test_side_by_side_frames_through_opencv(tmp_path):
    path = tmp_path / "stereo.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25, (768, 384))
    for i in range(4):
        image = np.zeros((384, 768, 3), np.uint8)
        image[:, :384] = 20 + 10 * i
        image[:, 384:] = 200 - 10 * i
        writer.write(image)
    writer.release()
    source = OpenCVStereoSource(str(path), backend=cv2.CAP_ANY, queue_size=8)
    with source:
        frames = list(source)
    assert [f.sequence for f in frames] == [0, 1, 2, 3]
    assert [f.t_device_ns for f in frames] == [i * PERIOD_NS for i in range(4)]
    for i, f in enumerate(frames):
        assert f.left.shape == f.right.shape == (384, 384, 3)
        assert abs(int(np.median(f.left)) - (20 + 10 * i)) <= 3
        assert abs(int(np.median(f.right)) - (200 - 10 * i)) <= 3


def test_a_source_opencv_cannot_open_is_a_device_error(tmp_path):
    with pytest.raises(EndoscopeDeviceError, match="OpenCV cannot open it"):
        OpenCVStereoSource(str(tmp_path / "none.avi"), backend=cv2.CAP_ANY).open()
