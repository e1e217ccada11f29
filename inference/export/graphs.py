"""The exported graphs: thin wrappers that give each trained net the plain tensor inputs and
outputs of `inference.runtime.contract` (names there; shapes fixed at 256×256 by the export).

Each wrapper is put in eval mode and kept there: `torch.onnx.export` restores the training flag
of the module it is given on every submodule, so a wrapper in training mode would leave the
wrapped net's BatchNorm layers in training mode after an export.
"""

from __future__ import annotations

import torch
from torch import nn

from inference.nets.depth import DepthNet
from inference.nets.pose import PoseNet
from inference.nets.segnet import class_probabilities


class DepthGraph(nn.Module):
    """``image`` (N, 3, H, W) RGB in [0, 1] (a stereo net's ``images`` (N, 6, H, W), left ‖
    right) → ``depth_mm`` (N, 1, H, W) mm and ``disparity`` (N, 1, H, W), the finest-scale
    sigmoid disparity σ."""

    def __init__(self, net: DepthNet) -> None:
        super().__init__()
        self.net = net
        self.eval()

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        depth_mm, sigma_0, *_ = self.net(image)
        return depth_mm, sigma_0


class PoseGraph(nn.Module):
    """``frames`` (N, 6, H, W), ``(I_t, I_{t+1})`` RGB in [0, 1] stacked on channels →
    ``pose`` (N, 6) (Euler xyz rad, translation mm) and ``T`` (N, 4, 4), of ``X_{t→t+1}``."""

    def __init__(self, net: PoseNet) -> None:
        super().__init__()
        self.net = net
        self.eval()

    def forward(self, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.net(frames[:, :3], frames[:, 3:])


class SegGraph(nn.Module):
    """``image`` (N, 3, H, W) RGB in [0, 1] → ``probs`` (N, C, H, W) softmax and ``labels``
    (N, H, W) uint8, the most probable class; with `flip_average`, the probabilities averaged
    over the image and its mirror image, with `flip_vertical` too over their upside-down images
    (`inference.nets.segnet.class_probabilities`).

    The softmax is written out (max, exp, sum, divide): onnxruntime's ``Softmax`` over the
    channel axis of an NCHW tensor transposes around a last-axis kernel and took 25 ms for
    (1, 5, 256, 256) here (2 threads), the written-out form 2 ms, equal to 2.4e-7.
    """

    def __init__(
        self, net: nn.Module, *, flip_average: bool = False, flip_vertical: bool = False
    ) -> None:
        super().__init__()
        self.net, self.flip_average, self.flip_vertical = net, flip_average, flip_vertical
        self.eval()

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        probs = class_probabilities(
            self.net, image, flip_average=self.flip_average, flip_vertical=self.flip_vertical
        )
        return probs, probs.argmax(dim=1).to(torch.uint8)
