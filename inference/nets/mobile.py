"""A narrow encoder of depthwise-separable blocks for the `realtime` profile.

Same interface as `ResNetEncoder`: five feature maps at 1/2, 1/4, 1/8, 1/16 and 1/32 of the
input, widths in ``channels``. A plain 3×3 convolution at full resolution dominates a small
ResNet's cost on a CPU (`docs/measurements.md`: a 16-24-48-96-128 ResNet costs ~37 ms); a
3×3 stride-2 stem followed by depthwise 3×3 + pointwise 1×1 pairs costs a fraction of it.
"""

from __future__ import annotations

import torch
from torch import nn


def separable(c_in: int, c_out: int, stride: int) -> nn.Sequential:
    """Depthwise 3×3 (stride) → BN → ReLU → pointwise 1×1 → BN → ReLU."""
    return nn.Sequential(
        nn.Conv2d(c_in, c_in, 3, stride, 1, groups=c_in, bias=False),
        nn.BatchNorm2d(c_in),
        nn.ReLU(inplace=True),
        nn.Conv2d(c_in, c_out, 1, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


class SeparableEncoder(nn.Module):
    """Stem (3×3, stride 2) then four stages; stage i starts with a stride-2 separable block and
    repeats ``blocks[i] - 1`` stride-1 ones with a residual connection."""

    def __init__(
        self,
        in_frames: int = 1,
        widths: tuple[int, int, int, int, int] = (16, 24, 40, 64, 96),
        blocks: tuple[int, int, int, int] = (1, 2, 2, 2),
    ) -> None:
        super().__init__()
        if in_frames < 1:
            raise ValueError(f"in_frames must be >= 1, got {in_frames}")
        self.in_frames = in_frames
        self.stem = nn.Sequential(
            nn.Conv2d(3 * in_frames, widths[0], 3, 2, 1, bias=False),
            nn.BatchNorm2d(widths[0]),
            nn.ReLU(inplace=True),
        )
        self.stages = nn.ModuleList()
        for c_in, c_out, count in zip(widths[:-1], widths[1:], blocks, strict=True):
            self.stages.append(
                nn.ModuleList(
                    [separable(c_in, c_out, 2)]
                    + [separable(c_out, c_out, 1) for _ in range(count - 1)]
                )
            )
        self.channels = tuple(widths)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        features = [self.stem(x)]
        for stage in self.stages:
            y = stage[0](features[-1])
            for block in stage[1:]:
                y = y + block(y)
            features.append(y)
        return features
