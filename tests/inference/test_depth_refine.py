"""The stereo refinement of a depth map (`inference.runtime.depth_refine`) on rendered, rectified
stereo frames of the simulated knee, against their true depth: given the true depth 8 % too far
(as a depth net errs), the matches bring it back where the tissue has texture."""

from __future__ import annotations

import numpy as np
import pytest

from inference.errors import InferenceUsageError
from inference.runtime.depth_refine import StereoRefiner, StereoRefinerConfig
from tests.inference.rendered import render_sequence


@pytest.fixture(scope="module", params=["printed", "cadaver"])
def frame(request, tmp_path_factory):
    sequence = render_sequence(tmp_path_factory.mktemp(request.param), (0.0,), look=request.param)
    return request.param, sequence


def abs_rel(depth: np.ndarray, truth: np.ndarray, where: np.ndarray) -> float:
    return float(np.mean(np.abs(depth[where] - truth[where]) / truth[where]))


def test_a_depth_8_percent_off_is_brought_back_where_it_matches(frame):
    look, sequence = frame
    (pair,) = sequence.frames
    truth = pair.depth_mm
    known = truth > 0
    guess = np.where(known, 1.08 * truth, 0).astype(np.float32)
    refiner = StereoRefiner(sequence.K[0, 0], sequence.baseline_mm)
    result = refiner.refine(pair.left, pair.right, guess)
    matched = result.matched
    # measured: 0.91 / 0.75 of the pixels matched (printed / cadaver), abs-rel there 0.009 /
    # 0.051, over every pixel 0.015 / 0.059 against the guess's 0.080: the cadaver look's smooth
    # shading matches weakly
    bounds = {"printed": (0.8, 0.02, 0.3), "cadaver": (0.6, 0.07, 0.9)}[look]
    assert matched.mean() > bounds[0]
    assert abs_rel(result.depth_mm, truth, matched) < bounds[1]
    assert abs_rel(result.depth_mm, truth, known) < bounds[2] * abs_rel(guess, truth, known)
    np.testing.assert_array_equal(result.depth_mm[~matched], guess[~matched])


def test_without_depth_nothing_is_matched(frame):
    _, sequence = frame
    (pair,) = sequence.frames
    refiner = StereoRefiner(sequence.K[0, 0], sequence.baseline_mm)
    result = refiner.refine(pair.left, pair.right, np.zeros_like(pair.depth_mm))
    assert not result.matched.any() and not result.depth_mm.any()


def test_bad_input_is_refused():
    with pytest.raises(InferenceUsageError, match="0 < step_px <= search_px"):
        StereoRefinerConfig(step_px=0)
    with pytest.raises(InferenceUsageError, match="window_px must be odd"):
        StereoRefinerConfig(window_px=8)
    with pytest.raises(InferenceUsageError, match="max_relative_change must be in"):
        StereoRefinerConfig(max_relative_change=1.0)
    with pytest.raises(InferenceUsageError, match="min_zncc in"):
        StereoRefinerConfig(min_zncc=1.5)
    with pytest.raises(InferenceUsageError, match="focal_px and baseline_mm > 0"):
        StereoRefiner(122.0, 0.0)
    refiner = StereoRefiner(122.0, 1.5)
    image = np.zeros((256, 256, 3), np.uint8)
    with pytest.raises(InferenceUsageError, match="right image must be RGB uint8"):
        refiner.refine(image, image[..., 0], np.ones((256, 256), np.float32))
    with pytest.raises(InferenceUsageError, match="must be of one size"):
        refiner.refine(image, image, np.ones((128, 128), np.float32))
