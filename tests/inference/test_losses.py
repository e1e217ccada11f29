"""The paper's losses on hand-computed cases, and the warp against a rendered knee: with the
true depth and motion it reconstructs the target, and the stereo term is lowest at the true
(metric) depth scale."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from inference.losses import (
    edge_aware_smoothness,
    photometric_error,
    self_supervised_loss,
    ssim,
    supervised_pose_loss,
    warp_image,
)
from inference.losses.photometric import C1
from inference.losses.warp import stereo_transform
from tests.inference.rendered import render_sequence


def constant(value: float, shape=(1, 3, 6, 6)) -> torch.Tensor:
    return torch.full(shape, value, dtype=torch.float64)


def test_ssim_and_photometric_error_of_constant_images_by_hand():
    a, b = 0.6, 0.2
    expected_ssim = (2 * a * b + C1) / (a * a + b * b + C1)  # σ terms cancel: (C2)/(C2)
    assert torch.allclose(
        ssim(constant(a), constant(b)), torch.tensor(expected_ssim, dtype=torch.float64)
    )
    error = photometric_error(constant(a), constant(b))
    expected = 0.85 * (1 - expected_ssim) / 2 + 0.15 * abs(a - b)
    assert error.shape == (1, 1, 6, 6)
    assert torch.allclose(error, torch.tensor(expected, dtype=torch.float64))
    assert float(photometric_error(constant(a), constant(a)).abs().max()) < 1e-12


def test_ssim_of_a_textured_image_with_itself_is_one_and_with_its_negative_below_zero():
    x = torch.rand(1, 3, 16, 16, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    assert torch.allclose(ssim(x, x), torch.ones_like(x))
    assert float(ssim(x, 1 - x).mean()) < 0


def test_edge_aware_smoothness_by_hand():
    disparity = torch.tensor([[[[1.0, 2.0], [3.0, 4.0]]]])  # mean 2.5
    flat = torch.zeros(1, 3, 2, 2)
    # |∂x d*| = 1/2.5 everywhere, |∂y d*| = 2/2.5, image gradients 0 → weights 1
    assert math.isclose(float(edge_aware_smoothness(disparity, flat)), 0.4 + 0.8, rel_tol=1e-6)
    edge = flat.clone()
    edge[..., :, 1] = 1.0  # a vertical edge between the columns: ∂x weight e^-1
    expected = 0.4 * math.exp(-1) + 0.8
    assert math.isclose(float(edge_aware_smoothness(disparity, edge)), expected, rel_tol=1e-6)
    # scale-invariant: mean normalisation
    assert math.isclose(float(edge_aware_smoothness(7 * disparity, flat)), 1.2, rel_tol=1e-6)


@pytest.mark.parametrize("lever_mm", [1.0, 20.0])
def test_supervised_pose_loss_by_hand(lever_mm):
    true = torch.tensor([[0.0, 0.0, 0.1, 1.0, 0.0, 0.0]])
    pred = torch.tensor([[0.0, 0.2, 0.0, 0.0, 2.0, 0.0]])
    terms = supervised_pose_loss(pred, true, angle_lever_mm=lever_mm)
    w = np.array([0.5, 0.5, 1.0])
    trl = np.linalg.norm(w * (np.array([1, 0, 0]) - np.array([0, 2, 0])))
    trl_unit = np.linalg.norm(w * (np.array([1, 0, 0]) - np.array([0, 1, 0])))
    ang = lever_mm * np.linalg.norm(np.array([0, 0, 0.1]) - np.array([0, 0.2, 0]))
    ang_unit = math.sqrt(2)
    assert math.isclose(float(terms["translation_mm"]), trl, rel_tol=1e-6)
    assert math.isclose(float(terms["translation_unit"]), trl_unit, rel_tol=1e-6)
    assert math.isclose(float(terms["angle_mm"]), ang, rel_tol=1e-6)
    assert math.isclose(float(terms["angle_unit"]), ang_unit, rel_tol=1e-6)
    assert math.isclose(float(terms["pose"]), trl + trl_unit + ang + ang_unit, rel_tol=1e-6)
    assert float(supervised_pose_loss(true, true)["pose"]) < 1e-6


def test_the_angle_lever_gives_rotation_the_gradient_of_the_translation_it_equals():
    """A rotation error of θ and a translation error of 20θ mm move a point at 20 mm by the
    same amount; with the lever they pull the pose head equally, in the paper's radians the
    rotation pulls 20x less."""
    true = torch.zeros(1, 6)
    for lever, ratio in ((20.0, 1.0), (1.0, 1 / 20)):
        pred = torch.tensor([[0.01, 0.0, 0.0, 0.0, 0.0, 0.2]], requires_grad=True)
        terms = supervised_pose_loss(pred, true, angle_lever_mm=lever)
        (terms["angle_mm"] + terms["translation_mm"]).backward()
        rotation_pull = float(pred.grad[0, 0]) * 0.01  # per unit of relative error
        translation_pull = float(pred.grad[0, 5]) * 0.2
        assert rotation_pull / translation_pull == pytest.approx(ratio, rel=1e-5)


def test_warp_of_a_fronto_parallel_plane_shifts_by_the_disparity():
    h, w, f, baseline, depth = 8, 32, 40.0, 1.5, 10.0  # disparity f·B/Z = 6 px
    K = torch.tensor([[[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]]], dtype=torch.float64)
    right = torch.rand(1, 3, h, w, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    warped, valid = warp_image(
        right,
        torch.full((1, 1, h, w), depth, dtype=torch.float64),
        K,
        stereo_transform(torch.tensor([baseline], dtype=torch.float64)),
    )
    # a left pixel u sees what the right camera sees at u − 6
    assert torch.allclose(warped[..., 6:], right[..., :-6])
    assert bool(valid[..., 6:].all()) and not bool(valid[..., :6].any())


@pytest.fixture(scope="module")
def knee(tmp_path_factory):
    return render_sequence(tmp_path_factory.mktemp("calib"), (0.0, 1.0))


def tensors(image: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(image).permute(2, 0, 1)[None].double() / 255


def grey_error(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor) -> float:
    return float(((a - b).abs().mean(1, keepdim=True) * 255)[mask].mean())


def test_true_depth_and_motion_reconstruct_the_rendered_target(knee):
    first, second = knee.frames
    target = tensors(first.left)
    depth = torch.from_numpy(first.depth_mm)[None, None].double()
    K = torch.from_numpy(knee.K)[None].double()
    has_depth = depth > 0
    stereo, valid = warp_image(
        tensors(first.right), depth, K, stereo_transform(torch.tensor([knee.baseline_mm]).double())
    )
    mask = valid & has_depth
    unwarped = grey_error(tensors(first.right), target, mask)  # ~18 grey levels
    # what is left is the renderer's sensor noise and the eyes' different highlights (~5.5)
    assert grey_error(stereo, target, mask) < min(0.4 * unwarped, 7.0)
    T = torch.from_numpy(knee.T_t_t1[0])[None]
    motion_mm = float(T[0, :3, 3].norm())
    assert motion_mm > 0.5  # enough motion for the test to mean something
    temporal, valid = warp_image(tensors(second.left), depth, K, torch.linalg.inv(T))
    mask = valid & has_depth
    identity = grey_error(tensors(second.left), target, mask)
    assert grey_error(temporal, target, mask) < 0.5 * identity


def test_stereo_photometric_loss_is_lowest_at_the_metric_depth_scale(knee):
    first = knee.frames[0]
    target, right = tensors(first.left), tensors(first.right)
    depth = torch.from_numpy(first.depth_mm)[None, None].double()
    K = torch.from_numpy(knee.K)[None].double()
    T = stereo_transform(torch.tensor([knee.baseline_mm]).double())
    mask = depth > 0
    losses = {}
    for scale in (0.5, 0.8, 1.0, 1.25, 2.0):
        warped, valid = warp_image(right, depth * scale, K, T)
        losses[scale] = float(photometric_error(warped, target)[mask & valid].mean())
    assert min(losses, key=losses.get) == 1.0, losses


def test_self_supervised_loss_prefers_the_true_depth_and_masks_static_pixels(knee):
    first, second = knee.frames
    target = tensors(first.left)
    K = torch.from_numpy(knee.K)[None].double()
    true_depth = torch.from_numpy(np.where(first.depth_mm > 0, first.depth_mm, 60.0))[
        None, None
    ].double()
    sources = [tensors(second.left), tensors(first.right)]
    motions = [
        torch.linalg.inv(torch.from_numpy(knee.T_t_t1[0])[None]),
        stereo_transform(torch.tensor([knee.baseline_mm]).double()),
    ]

    def loss(depth: torch.Tensor):
        identity = lambda sigma: sigma  # noqa: E731 - σ is the depth itself here
        return self_supervised_loss(target, sources, motions, [depth], identity, K)

    true, wrong = loss(true_depth), loss(true_depth * 1.6)
    assert float(true.photometric) < 0.7 * float(wrong.photometric)
    assert 0.5 < float(true.automask) <= 1.0
    # a source equal to the target is masked out entirely (no pixel beats the identity)
    still = self_supervised_loss(
        target, [target], [torch.eye(4).double()[None]], [true_depth], lambda s: s, K
    )
    assert float(still.automask) == 0.0 and float(still.photometric) == 0.0
