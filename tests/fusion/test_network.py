"""The models folder of a mapping run: one file of each kind found and loaded, with or without
a rig to check the depth model against; a folder that is not one is refused naming it."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from inference.fusion.errors import FusionUsageError
from inference.fusion.network import SHIPPED_MODELS, load_nets, model_files
from inference.runtime.errors import ModelError


def test_the_shipped_models_load_with_or_without_a_rig_to_check():
    nets = load_nets(SHIPPED_MODELS, threads=1)  # what live's --models needs
    assert [p.name.rsplit("_", 1)[1] for p in model_files(SHIPPED_MODELS)] == [
        "depth.onnx", "seg.onnx", "pose.onnx"]  # fmt: skip
    grey = np.full((256, 256, 3), 128, np.uint8)
    prediction = nets(grey, grey)  # the right eye, for a stereo depth model
    assert prediction.depth_mm.shape == (256, 256) and prediction.probs.shape == (5, 256, 256)
    camera = nets.depth.info["camera"]
    K = np.array(camera["K"], np.float64)
    checked = load_nets(SHIPPED_MODELS, threads=1, K=K, baseline_mm=camera["baseline_mm"])
    assert checked.pose_stride_frames == nets.pose_stride_frames >= 1
    with pytest.raises(ModelError):  # another rig: the focal length 20 % off
        load_nets(SHIPPED_MODELS, threads=1, K=K * [[1.2], [1.2], [1]],
                  baseline_mm=camera["baseline_mm"])  # fmt: skip


def test_a_folder_without_one_model_of_each_kind_is_refused_naming_it(tmp_path):
    with pytest.raises(FusionUsageError, match=rf"--models {tmp_path / 'none'}: no such folder"):
        load_nets(tmp_path / "none", threads=1)
    for path in model_files(SHIPPED_MODELS):
        shutil.copy(path, tmp_path / path.name)
    depth = model_files(SHIPPED_MODELS)[0]
    shutil.copy(depth, tmp_path / f"other_{depth.name.rsplit('_', 1)[1]}")
    with pytest.raises(FusionUsageError, match=r"needs exactly one \*_depth\.onnx, found .*, "):
        load_nets(tmp_path, threads=1)
    (tmp_path / f"other_{depth.name.rsplit('_', 1)[1]}").unlink()
    for path in tmp_path.glob("*_seg.onnx"):
        path.unlink()
    with pytest.raises(FusionUsageError, match=r"needs exactly one \*_seg\.onnx, found none"):
        model_files(tmp_path)
