"""Inverse warping: a source image resampled into the target camera through the target's depth
and the rigid motion between the cameras.

A target pixel ``p = (u, v)`` (column, row; pixel centres at integers) with depth ``D`` is the
point ``P_tgt = D·K⁻¹·[u, v, 1]ᵀ``; ``P_src = T_src_tgt · P_tgt``; its source pixel is
``K·P_src / z``. Sampling uses ``grid_sample(..., align_corners=True)``, so the normalised
coordinate of pixel u is ``2u/(W − 1) − 1``: −1 and +1 are the centres of the first and last
pixels, the same convention as integer pixel centres.

Frames (mm): the pose net's ``X_{t→t+1}`` maps points of frame t+1 into frame t, so the source
t+1 is reached with ``T_src_tgt = inv(X)``; the rectified right camera sits at +B along the left
camera's x axis, so ``T_right_left`` translates by (−B, 0, 0).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def pixel_grid(height: int, width: int, like: torch.Tensor) -> torch.Tensor:
    """(3, H·W) homogeneous pixel coordinates ``[u, v, 1]`` in row-major order."""
    v, u = torch.meshgrid(
        torch.arange(height, dtype=like.dtype, device=like.device),
        torch.arange(width, dtype=like.dtype, device=like.device),
        indexing="ij",
    )
    return torch.stack([u.reshape(-1), v.reshape(-1), torch.ones_like(u).reshape(-1)])


def backproject(depth_mm: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Depth (B, 1, H, W) mm and intrinsics (B, 3, 3) → points (B, 3, H·W) in the camera (mm)."""
    b, _, h, w = depth_mm.shape
    rays = torch.linalg.inv(K) @ pixel_grid(h, w, depth_mm)
    return rays * depth_mm.reshape(b, 1, h * w)


def warp_image(
    source: torch.Tensor, depth_mm: torch.Tensor, K: torch.Tensor, T_src_tgt: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(warped source (B, C, H, W), valid (B, 1, H, W) bool): the source image seen from the
    target camera. `valid` marks pixels that land inside the source with positive depth;
    outside ones take the border colour (grid_sample's ``padding_mode="border"``)."""
    b, _, h, w = depth_mm.shape
    points = backproject(depth_mm, K)
    points = T_src_tgt[:, :3, :3] @ points + T_src_tgt[:, :3, 3:]
    pixels = K @ points
    z = pixels[:, 2:].clamp(min=1e-6)
    u, v = pixels[:, 0] / z[:, 0], pixels[:, 1] / z[:, 0]
    grid = torch.stack([2 * u / (w - 1) - 1, 2 * v / (h - 1) - 1], -1).reshape(b, h, w, 2)
    warped = F.grid_sample(source, grid, mode="bilinear", padding_mode="border", align_corners=True)
    inside = (grid.abs() <= 1).all(-1) & (points[:, 2] > 0).reshape(b, h, w)
    return warped, inside[:, None]


def stereo_transform(baseline_mm: torch.Tensor) -> torch.Tensor:
    """(B, 4, 4) ``T_right_left`` of a rectified pair from baselines (B,) in mm."""
    T = torch.eye(4, dtype=baseline_mm.dtype, device=baseline_mm.device).repeat(
        len(baseline_mm), 1, 1
    )
    T[:, 0, 3] = -baseline_mm
    return T
