"""Edge-aware smoothness (Godard et al. 2017): ``|∂x d*|·e^{−|∂x I|} + |∂y d*|·e^{−|∂y I|}`` on
the mean-normalised disparity ``d* = d / mean(d)`` (per image), the image gradients averaged
over the colour channels."""

from __future__ import annotations

import torch

SMOOTHNESS_WEIGHT = 1e-3


def edge_aware_smoothness(disparity: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Scalar loss for disparity (B, 1, H, W) and the image (B, C, H, W) at the same size."""
    d = disparity / disparity.mean(dim=(2, 3), keepdim=True).clamp(min=1e-7)
    dx_d = (d[..., :, :-1] - d[..., :, 1:]).abs()
    dy_d = (d[..., :-1, :] - d[..., 1:, :]).abs()
    dx_i = (image[..., :, :-1] - image[..., :, 1:]).abs().mean(1, keepdim=True)
    dy_i = (image[..., :-1, :] - image[..., 1:, :]).abs().mean(1, keepdim=True)
    return (dx_d * torch.exp(-dx_i)).mean() + (dy_d * torch.exp(-dy_i)).mean()
