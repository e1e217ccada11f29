"""Pose network: an encoder over two stacked frames ``(I_t, I_{t+1})`` → the six numbers of
``X_{t→t+1}`` (the pose of the camera at t+1 in the camera frame at t, the convention of
`capture.dataset`): Euler angles ``xyz`` in radians (scipy's extrinsic ``as_euler("xyz")``:
``R = Rz(γ)·Ry(β)·Rx(α)``) and the translation in millimetres, and its 4×4 matrix.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from inference.nets.depth import Normalise

ROTATION_SCALE = 0.01  # rad per unit of the head's output: frame-to-frame angles are small
TRANSLATION_SCALE = 1.0  # mm per unit: frame-to-frame translations are ~0.1–3 mm


def euler_xyz_to_matrix(euler: torch.Tensor) -> torch.Tensor:
    """(B, 3) angles (rad) → (B, 3, 3), ``Rz(γ)·Ry(β)·Rx(α)`` as scipy's ``from_euler("xyz")``."""
    a, b, c = euler[:, 0], euler[:, 1], euler[:, 2]
    ca, sa, cb, sb, cc, sc = a.cos(), a.sin(), b.cos(), b.sin(), c.cos(), c.sin()
    row0 = torch.stack([cb * cc, sa * sb * cc - ca * sc, ca * sb * cc + sa * sc], -1)
    row1 = torch.stack([cb * sc, sa * sb * sc + ca * cc, ca * sb * sc - sa * cc], -1)
    row2 = torch.stack([-sb, sa * cb, ca * cb], -1)
    return torch.stack([row0, row1, row2], -2)


def pose_vector_to_matrix(pose: torch.Tensor) -> torch.Tensor:
    """(B, 6) ``[α, β, γ, tx, ty, tz]`` (rad, mm) → (B, 4, 4) ``X_{t→t+1}``."""
    rotation = euler_xyz_to_matrix(pose[:, :3])
    top = torch.cat([rotation, pose[:, 3:, None]], 2)
    bottom = torch.zeros_like(top[:, :1])
    bottom[..., 3] = 1.0
    return torch.cat([top, bottom], 1)


class PoseNet(nn.Module):
    """``(I_t, I_{t+1})`` RGB in [0, 1], each (B, 3, H, W) → ``(pose (B, 6), X (B, 4, 4))``.

    `input_scale` < 1 resizes the pair inside the graph first (bilinear, the realtime profile
    runs the pose encoder at 128² on 256² frames).
    """

    def __init__(self, encoder: nn.Module, hidden: int = 256, input_scale: float = 1.0) -> None:
        super().__init__()
        if getattr(encoder, "in_frames", 2) != 2:
            raise ValueError("the pose encoder must take two stacked frames (in_frames=2)")
        if not 0 < input_scale <= 1:
            raise ValueError(f"input_scale must be in (0, 1], got {input_scale}")
        self.input_scale = float(input_scale)
        self.normalise = Normalise(2)
        self.encoder = encoder
        c = encoder.channels[-1]
        self.head = nn.Sequential(
            nn.Conv2d(c, hidden, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(hidden, hidden, 3, 1, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(hidden, hidden, 3, 1, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(hidden, 6, 1),
        )

    def forward(
        self, frame_t: torch.Tensor, frame_t1: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([frame_t, frame_t1], 1)
        if self.input_scale < 1:
            x = F.interpolate(
                x,
                scale_factor=self.input_scale,
                mode="bilinear",
                align_corners=False,
                antialias=False,
            )
        out = self.head(self.encoder(self.normalise(x))[-1]).mean(dim=(2, 3))
        pose = torch.cat([out[:, :3] * ROTATION_SCALE, out[:, 3:] * TRANSLATION_SCALE], 1)
        return pose, pose_vector_to_matrix(pose)
