"""Colour jitter for depth+pose training (Monodepth2's recipe, as in the paper): with
probability p, brightness, contrast and saturation factors in [0.8, 1.2] and a hue shift in
[−0.1, 0.1] (fraction of the colour circle), the same for every image of a sample. The nets
see the jittered images; the losses compare the original ones.

Deterministic: the draws of sample `index` in `epoch` come from a generator seeded with
``(seed, epoch, index)``, so a resumed run and a run on several processes see the same jitter.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

GREY = (0.299, 0.587, 0.114)


def _grey(x: torch.Tensor) -> torch.Tensor:
    w = x.new_tensor(GREY).view(3, 1, 1)
    return (x * w).sum(0, keepdim=True)


def shift_hue(x: torch.Tensor, shift: float) -> torch.Tensor:
    """(3, H, W) RGB in [0, 1] with its hue rotated by `shift` (fraction of a turn)."""
    r, g, b = x
    value, _ = x.max(0)
    minimum, _ = x.min(0)
    delta = value - minimum
    safe = torch.where(delta > 0, delta, torch.ones_like(delta))
    hue = torch.where(
        value == r,
        ((g - b) / safe) % 6,
        torch.where(value == g, (b - r) / safe + 2, (r - g) / safe + 4),
    )
    hue = torch.where(delta > 0, hue / 6, torch.zeros_like(hue))
    saturation = torch.where(value > 0, delta / torch.where(value > 0, value, 1), 0)
    hue = (hue + shift) % 1.0
    k = (torch.tensor([5.0, 3.0, 1.0]).view(3, 1, 1) + hue * 6) % 6
    return value - value * saturation * torch.clamp(torch.minimum(k, 4 - k), 0, 1)


def jitter_sample(
    images: Sequence[torch.Tensor], generator: torch.Generator, p: float = 0.5
) -> list[torch.Tensor]:
    """The same random jitter applied to each (3, H, W) image (or none, with prob. 1 − p)."""
    u = torch.rand(5, generator=generator)
    if u[0] >= p:
        return list(images)
    brightness, contrast, saturation = (0.8 + 0.4 * u[1:4]).tolist()
    hue = float(-0.1 + 0.2 * u[4])
    out = []
    for x in images:
        x = (x * brightness).clamp(0, 1)
        x = ((x - _grey(x).mean()) * contrast + _grey(x).mean()).clamp(0, 1)
        x = ((x - _grey(x)) * saturation + _grey(x)).clamp(0, 1)
        out.append(shift_hue(x, hue).clamp(0, 1))
    return out


def jitter_batch(
    batches: Sequence[torch.Tensor], indices: torch.Tensor, *, seed: int, epoch: int, p: float
) -> list[torch.Tensor]:
    """Jitter each sample of the (B, 3, H, W) `batches` (one tensor per image of a sample);
    `indices` (B,) are the samples' dataset indices."""
    rows: list[list[torch.Tensor]] = []
    for j, index in enumerate(indices.tolist()):
        g = torch.Generator().manual_seed((seed * 1_000_003 + epoch) * 1_000_003 + index)
        rows.append(jitter_sample([b[j] for b in batches], g, p))
    return [torch.stack([row[i] for row in rows]) for i in range(len(batches))]
