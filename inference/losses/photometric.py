"""Photometric error of the paper (Godard et al. 2017): ``α·(1 − SSIM)/2 + (1 − α)·|I − Î|``
with α = 0.85 and SSIM over 3×3 windows (reflection-padded, so the map keeps its size)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

ALPHA = 0.85
C1, C2 = 0.01**2, 0.03**2  # SSIM's constants for intensities in [0, 1]


def box3(x: torch.Tensor) -> torch.Tensor:
    """3×3 mean of a (…, H + 2, W + 2) tensor → (…, H, W), as two 1-D passes of slice sums
    (8× faster than ``avg_pool2d(x, 3, 1)`` on a CPU, forward and backward)."""
    rows = x[..., :-2, :] + x[..., 1:-1, :] + x[..., 2:, :]
    return (rows[..., :-2] + rows[..., 1:-1] + rows[..., 2:]) / 9


def ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Per-pixel SSIM (B, C, H, W) of images in [0, 1], over 3×3 windows (reflection-padded)
    with population statistics: ``(2μxμy + C1)(2σxy + C2) / ((μx² + μy² + C1)(σx² + σy² + C2))``."""
    c = x.shape[1]
    x, y = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")
    stats = box3(torch.cat([x, y, x * x, y * y, x * y], 1))
    mu_x, mu_y, xx, yy, xy = stats.split(c, 1)
    sigma_x, sigma_y, sigma_xy = xx - mu_x**2, yy - mu_y**2, xy - mu_x * mu_y
    numerator = (2 * mu_x * mu_y + C1) * (2 * sigma_xy + C2)
    denominator = (mu_x**2 + mu_y**2 + C1) * (sigma_x + sigma_y + C2)
    return numerator / denominator


def photometric_error(
    predicted: torch.Tensor, target: torch.Tensor, alpha: float = ALPHA
) -> torch.Tensor:
    """(B, 1, H, W): ``α·clamp((1 − SSIM)/2, 0, 1) + (1 − α)·|Î − I|``, each averaged over the
    colour channels."""
    l1 = (predicted - target).abs().mean(1, keepdim=True)
    dssim = ((1 - ssim(predicted, target)) / 2).clamp(0, 1).mean(1, keepdim=True)
    return alpha * dssim + (1 - alpha) * l1
