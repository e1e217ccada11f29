"""A stereo encoder: both rectified eyes in, a correlation cost volume at 1/4 resolution, and
the five feature maps `inference.nets.depth.DispDecoder` decodes (the same interface as
`inference.nets.mobile.SeparableEncoder`, so a `DepthNet` built on it is the mono net's graph
with a second eye).

How it sees depth. A shared tower (the separable stem and first stage) gives each eye's
features at 1/2 and 1/4 of the input. At 1/4, the correlation of the left features with the
right features shifted by d = 0 … D−1 quarter pixels (the channel mean of their product, in the
manner of DispNetC) gives a D-channel cost volume: at 256² input and D = 16 it spans 0–60 px of
disparity, which holds the simulated rig's 2.5–50 px (depth 3.7–74 mm at f·B ≈ 186 px·mm). The
volume, beside the left eye's own features, goes through three more stride-2 stages; the
decoder's skips then carry the left eye's 1/2 and 1/4 features and the volume back up. Where
the two eyes' images do not tell the disparity (textureless tissue, occlusions), the decoder
falls back on what the left eye's features say, as the mono net does everywhere.
"""

from __future__ import annotations

import itertools

import torch
import torch.nn.functional as F
from torch import nn

from inference.nets.mobile import SeparableEncoder, separable

CORRELATION_STEPS = 16  # disparities 0 … 15 at 1/4 resolution: 0–60 px of the input


def correlation(left: torch.Tensor, right: torch.Tensor, steps: int) -> torch.Tensor:
    """(B, steps, H, W) cost volume of two (B, C, H, W) feature maps of rectified eyes: channel
    d is the mean over channels of ``left[..., x] · right[..., x − d]`` (0 where x − d < 0)."""
    padded = F.pad(right, (steps - 1, 0))  # the slices' ends count from the right: constants
    shifted = [padded[..., steps - 1 - d : -d if d else None] for d in range(steps)]
    return torch.cat([(left * r).mean(1, keepdim=True) for r in shifted], 1)


class StereoEncoder(nn.Module):
    """(B, 6, H, W) normalised left ‖ right → five feature maps at 1/2 … 1/32 (see module);
    ``channels`` their widths, ``in_frames`` 2 (the eyes, stacked on channels)."""

    def __init__(
        self,
        widths: tuple[int, int, int, int, int] = (16, 24, 40, 64, 96),
        steps: int = CORRELATION_STEPS,
    ) -> None:
        super().__init__()
        if steps < 2:
            raise ValueError(f"steps must be >= 2, got {steps}")
        self.in_frames, self.steps = 2, steps
        self.stem = nn.Sequential(
            nn.Conv2d(3, widths[0], 3, 2, 1, bias=False),
            nn.BatchNorm2d(widths[0]),
            nn.ReLU(inplace=True),
        )
        self.quarter = separable(widths[0], widths[1], 2)
        self.quarter_refine = separable(widths[1], widths[1], 1)
        # no BatchNorm: `start_from_mono` makes it pass the left features through exactly
        self.fuse = nn.Sequential(
            nn.Conv2d(steps + widths[1], widths[1], 3, 1, 1), nn.ReLU(inplace=True)
        )
        self.stages = nn.ModuleList(
            nn.ModuleList([separable(c_in, c_out, 2), separable(c_out, c_out, 1)])
            for c_in, c_out in itertools.pairwise(widths[1:])
        )
        self.channels = tuple(widths)

    @torch.no_grad()
    def start_from_mono(self, mono: SeparableEncoder) -> None:
        """Start as the mono encoder `mono` of the same widths: its stem, first and later
        stages for the matching layers, the refinement adding nothing and the fuse layer
        passing the left features through with the cost volume weighted 0, so that the stereo
        net begins as the mono net it starts from (whatever the right image) and learns from
        the volume from there."""
        if mono.channels != self.channels or mono.in_frames != 1 or len(mono.stages[0]) != 1:
            raise ValueError(
                f"a stereo encoder of widths {self.channels} starts from a one-frame separable "
                f"encoder of the same widths with one block in its first stage"
            )
        self.stem.load_state_dict(mono.stem.state_dict())
        self.quarter.load_state_dict(mono.stages[0][0].state_dict())
        for mine, theirs in zip(self.stages, mono.stages[1:], strict=True):
            mine.load_state_dict(theirs.state_dict())
        last_norm = self.quarter_refine[4]
        last_norm.weight.zero_()
        last_norm.bias.zero_()
        conv = self.fuse[0]
        conv.weight.zero_()
        conv.bias.zero_()
        for c in range(self.channels[1]):  # the left features (ReLU'd, >= 0) pass through
            conv.weight[c, self.steps + c, 1, 1] = 1.0

    def tower(self, eye: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One eye's (B, 3, H, W) features at 1/2 and 1/4 (the same weights for both eyes)."""
        half = self.stem(eye)
        quarter = self.quarter(half)
        return half, quarter + self.quarter_refine(quarter)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        left_half, left = self.tower(x[:, :3])
        _, right = self.tower(x[:, 3:])
        volume = correlation(left, right, self.steps)
        features = [left_half, self.fuse(torch.cat([volume, left], 1))]
        for stage in self.stages:
            y = stage[0](features[-1])
            features.append(y + stage[1](y))
        return features
