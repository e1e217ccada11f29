"""The depth and pose nets: torchvision-named ResNet weights load, shapes and scales, the pose
matrix against scipy, and the metric-depth mapping."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from inference.nets.pose import euler_xyz_to_matrix, pose_vector_to_matrix
from inference.nets.profiles import build_depth_net, build_pose_net
from inference.nets.resnet import LAYERS, EncoderWeightsError, ResNetEncoder, load_encoder_weights


def torchvision_names(depth: int) -> dict[str, tuple[int, ...]]:
    """The parameter names and shapes of torchvision's resnet{depth}, written out from its
    layout (conv1/bn1, layer1..4 of BasicBlock or Bottleneck with downsample.0/1, fc)."""
    names: dict[str, tuple[int, ...]] = {"conv1.weight": (64, 3, 7, 7)}

    def bn(prefix: str, c: int) -> None:
        for p in ("weight", "bias", "running_mean", "running_var"):
            names[f"{prefix}.{p}"] = (c,)
        names[f"{prefix}.num_batches_tracked"] = ()

    bn("bn1", 64)
    c_in, expansion = 64, 4 if depth == 50 else 1
    for i, (count, width) in enumerate(zip(LAYERS[depth], (64, 128, 256, 512), strict=True)):
        for j in range(count):
            p = f"layer{i + 1}.{j}"
            if depth == 50:
                shapes = [(width, c_in, 1, 1), (width, width, 3, 3), (width * 4, width, 1, 1)]
            else:
                shapes = [(width, c_in, 3, 3), (width, width, 3, 3)]
            for k, shape in enumerate(shapes, 1):
                names[f"{p}.conv{k}.weight"] = shape
                bn(f"{p}.bn{k}", shape[0])
            if j == 0 and (i > 0 or c_in != width * expansion):
                names[f"{p}.downsample.0.weight"] = (width * expansion, c_in, 1, 1)
                bn(f"{p}.downsample.1", width * expansion)
            c_in = width * expansion
    names["fc.weight"], names["fc.bias"] = (1000, c_in), (1000,)
    return names


@pytest.mark.parametrize("depth", [18, 34, 50])
def test_a_torchvision_state_dict_loads_into_the_encoder(depth, tmp_path):
    g = torch.Generator().manual_seed(depth)
    state = {
        k: (
            torch.randint(0, 9, s, generator=g)
            if k.endswith("tracked")
            else torch.randn(s, generator=g)
        )
        for k, s in torchvision_names(depth).items()
    }
    path = tmp_path / "resnet.pth"
    torch.save(state, path)
    encoder = ResNetEncoder(depth)
    load_encoder_weights(encoder, str(path))
    assert torch.equal(
        encoder.layer4[-1].conv2.weight, state[f"layer4.{LAYERS[depth][3] - 1}.conv2.weight"]
    )
    pose_encoder = ResNetEncoder(depth, in_frames=2)
    load_encoder_weights(pose_encoder, str(path))
    w = pose_encoder.conv1.weight
    assert w.shape == (64, 6, 7, 7)
    assert torch.allclose(w[:, :3], state["conv1.weight"] / 2) and torch.allclose(
        w[:, 3:], w[:, :3]
    )
    # the same frame twice gives the single-frame response of conv1
    x = torch.randn(1, 3, 32, 32, generator=g)
    single = torch.nn.functional.conv2d(x, state["conv1.weight"], stride=2, padding=3)
    assert torch.allclose(pose_encoder.conv1(torch.cat([x, x], 1)), single, atol=1e-4)


def test_weights_of_another_depth_or_a_foreign_file_are_refused_by_name(tmp_path):
    path = tmp_path / "r18.pth"
    torch.save({k: torch.zeros(s) for k, s in torchvision_names(18).items()}, path)
    with pytest.raises(EncoderWeightsError, match=r"r18.pth.*ResNet-50.*missing"):
        load_encoder_weights(ResNetEncoder(50), str(path))
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(EncoderWeightsError, match=r"junk\.pth: cannot read"):
        load_encoder_weights(ResNetEncoder(18), str(junk))


def test_encoder_feature_maps_halve_five_times():
    features = ResNetEncoder(18, 1, (8, 8, 16, 32, 64))(torch.rand(2, 3, 64, 64))
    assert [f.shape[-1] for f in features] == [32, 16, 8, 4, 2]


def test_euler_matrix_matches_scipy_xyz():
    angles = torch.tensor(
        [[0.3, -0.2, 1.1], [0.0, 0.0, 0.0], [-1.0, 0.5, 0.25]], dtype=torch.float64
    )
    expected = Rotation.from_euler("xyz", angles.numpy()).as_matrix()
    np.testing.assert_allclose(euler_xyz_to_matrix(angles).numpy(), expected, atol=1e-12)
    T = pose_vector_to_matrix(torch.cat([angles, torch.tensor([[1.0, 2, 3]] * 3).double()], 1))
    assert torch.equal(T[:, 3], torch.tensor([[0.0, 0, 0, 1]] * 3).double())
    np.testing.assert_allclose(T[:, :3, 3].numpy(), [[1, 2, 3]] * 3)


@pytest.mark.parametrize("profile", ["realtime", "paper"])
def test_profiles_give_metric_depth_in_range_and_six_pose_numbers(profile):
    depth_net = build_depth_net(profile, focal_px=122.0, baseline_mm=1.52).eval()
    pose_net = build_pose_net(profile).eval()
    x = torch.rand(1, 3, 256, 256)
    with torch.no_grad():
        depth, *sigmas = depth_net(x)
        pose, X = pose_net(x, x)
    assert depth.shape == (1, 1, 256, 256)
    assert [s.shape[-1] for s in sigmas] == [256, 128, 64, 32]
    nearest, farthest = depth_net.depth_range_mm
    assert nearest <= float(depth.min()) and float(depth.max()) <= farthest
    assert pose.shape == (1, 6) and X.shape == (1, 4, 4)


def test_sigma_maps_to_depth_through_focal_length_and_baseline():
    net = build_depth_net("realtime", focal_px=100.0, baseline_mm=2.0)
    fb = 200.0  # f·B: disparity (px) of a point at depth Z is fb / Z
    d_min, d_max = net.disparity_range_px
    sigma = torch.tensor([0.0, 1.0, 0.5])
    depth = net.depth_from_sigma(sigma)
    assert torch.allclose(depth[:2], torch.tensor([fb / d_min, fb / d_max]))
    assert torch.allclose(depth[2], torch.tensor(fb / (d_min + 0.5 * (d_max - d_min))))
    assert net.depth_range_mm == pytest.approx((fb / d_max, fb / d_min))
    # the same σ means twice the depth for twice the baseline: the scale is the rig's
    wide = build_depth_net("realtime", focal_px=100.0, baseline_mm=4.0)
    assert torch.allclose(wide.depth_from_sigma(torch.tensor(0.5)), 2 * depth[2])
