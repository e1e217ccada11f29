"""Depth network: an encoder, a DispNet-style decoder with U-Net skips, sigmoid disparities at
four scales, and metric depth in millimetres.

How the scale is fixed: the sigmoid output σ ∈ (0, 1) is a normalised *stereo disparity* of the
rectified pair the net was trained on, in pixels of its 256² input,

    disparity_px = d_min + (d_max − d_min)·σ,   depth_mm = f·B / disparity_px,

with ``[d_min, d_max]`` fixed in pixels (default 1–80 px), and f the rectified focal length (px)
and B the baseline (mm), both buffers of the module (saved in checkpoints and exported with the
graph). With the simulated rig (f·B ≈ 186 px·mm) that spans 2.3–186 mm. Training warps the
right image with this depth and the true baseline (stereo), and the next frame with the
supervised, metric pose (mono): both make σ metric, so no median scaling is needed at test
time. A net trained with neither (the self-supervised mono baseline) has no scale; its
checkpoint says so.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
SCALES = 4


class Normalise(nn.Module):
    """RGB in [0, 1] → ImageNet-normalised, for ``in_frames`` stacked frames."""

    def __init__(self, in_frames: int = 1) -> None:
        super().__init__()
        mean = torch.tensor(IMAGENET_MEAN * in_frames).view(1, -1, 1, 1)
        std = torch.tensor(IMAGENET_STD * in_frames).view(1, -1, 1, 1)
        self.register_buffer("mean", mean, persistent=False)
        self.register_buffer("std", std, persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std


class ConvELU(nn.Sequential):
    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__(nn.ReflectionPad2d(1), nn.Conv2d(c_in, c_out, 3), nn.ELU(inplace=True))


class DispDecoder(nn.Module):
    """Decoder levels 4 → `stop_level`; level i upsamples ×2 and concatenates the encoder's
    feature i−1 (none at level 0). Disparity heads at levels 3, 2, 1, 0 give σ at 1/8, 1/4,
    1/2 and full resolution; levels below `stop_level` are not built and their σ is the last
    head's output upsampled bilinearly (the realtime profile stops at 1/2)."""

    def __init__(
        self, enc_channels: tuple[int, ...], dec_channels: tuple[int, ...], stop_level: int = 0
    ) -> None:
        super().__init__()
        if len(enc_channels) != 5 or len(dec_channels) != 5:
            raise ValueError("DispDecoder needs 5 encoder and 5 decoder widths")
        if stop_level not in (0, 1):
            raise ValueError(f"stop_level must be 0 or 1, got {stop_level}")
        self.stop_level = stop_level
        self.up0, self.up1, self.heads = nn.ModuleDict(), nn.ModuleDict(), nn.ModuleDict()
        c_in = enc_channels[4]
        for level in range(4, stop_level - 1, -1):
            c_out = dec_channels[level]
            self.up0[str(level)] = ConvELU(c_in, c_out)
            skip = enc_channels[level - 1] if level > 0 else 0
            self.up1[str(level)] = ConvELU(c_out + skip, c_out)
            if level < SCALES:
                self.heads[str(level)] = nn.Sequential(
                    nn.ReflectionPad2d(1), nn.Conv2d(c_out, 1, 3)
                )
            c_in = c_out

    def forward(self, features: list[torch.Tensor]) -> list[torch.Tensor]:
        """→ σ at scales [full, 1/2, 1/4, 1/8] (each (B, 1, H/2^s, W/2^s))."""
        x = features[4]
        sigmas: dict[int, torch.Tensor] = {}
        for level in range(4, self.stop_level - 1, -1):
            x = F.interpolate(self.up0[str(level)](x), scale_factor=2.0, mode="nearest")
            if level > 0:
                x = torch.cat([x, features[level - 1]], 1)
            x = self.up1[str(level)](x)
            if level < SCALES:
                sigmas[level] = torch.sigmoid(self.heads[str(level)](x))
        for level in range(self.stop_level - 1, -1, -1):
            sigmas[level] = F.interpolate(
                sigmas[level + 1], scale_factor=2.0, mode="bilinear", align_corners=False
            )
        return [sigmas[s] for s in range(SCALES)]


class DepthNet(nn.Module):
    """RGB (B, 3·eyes, H, W) in [0, 1] → ``(depth_mm, σ_0, σ_1, σ_2, σ_3)``: metric depth
    (B, 1, H, W) float mm of the left eye at full resolution and the sigmoid disparities at the
    four scales (see module). ``eyes`` is the encoder's ``in_frames``: 1 for the mono net (the
    rectified left image), 2 for the stereo net (left ‖ right on channels,
    `inference.nets.stereo_encoder`)."""

    def __init__(
        self,
        encoder: nn.Module,
        decoder: DispDecoder,
        *,
        focal_px: float,
        baseline_mm: float,
        disparity_range_px: tuple[float, float] = (1.0, 80.0),
    ) -> None:
        super().__init__()
        d_min, d_max = disparity_range_px
        if not 0 < d_min < d_max:
            raise ValueError(f"need 0 < d_min < d_max, got {disparity_range_px}")
        if focal_px <= 0 or baseline_mm <= 0:
            raise ValueError(f"focal_px and baseline_mm must be > 0, got {focal_px}, {baseline_mm}")
        self.eyes = int(encoder.in_frames)
        if self.eyes not in (1, 2):
            raise ValueError(f"a depth net sees 1 or 2 eyes, this encoder takes {self.eyes}")
        self.normalise = Normalise(self.eyes)
        self.encoder, self.decoder = encoder, decoder
        self.register_buffer("focal_px", torch.tensor(float(focal_px), dtype=torch.float64))
        self.register_buffer("baseline_mm", torch.tensor(float(baseline_mm), dtype=torch.float64))
        self.disparity_range_px = (float(d_min), float(d_max))

    def start_from_mono(self, mono: DepthNet) -> None:
        """A stereo net (``eyes`` 2) set to begin as the trained mono net `mono` of the same
        camera and widths: its decoder, and its encoder's matching layers
        (`inference.nets.stereo_encoder.StereoEncoder.start_from_mono`)."""
        if self.eyes != 2 or mono.eyes != 1:
            raise ValueError(f"a stereo net starts from a mono one, not {mono.eyes} → {self.eyes}")
        if mono.focal_baseline != self.focal_baseline or (
            mono.disparity_range_px != self.disparity_range_px
        ):
            raise ValueError("the mono net was made for another camera or disparity range")
        self.encoder.start_from_mono(mono.encoder)
        self.decoder.load_state_dict(mono.decoder.state_dict())

    @property
    def depth_range_mm(self) -> tuple[float, float]:
        """(nearest, farthest) depth the net can output, mm."""
        fb = float(self.focal_px * self.baseline_mm)
        return fb / self.disparity_range_px[1], fb / self.disparity_range_px[0]

    @property
    def focal_baseline(self) -> float:
        """f·B (px·mm): depth (mm) = f·B / disparity (px)."""
        return float(self.focal_px * self.baseline_mm)

    def disparity_from_sigma(self, sigma: torch.Tensor) -> torch.Tensor:
        """Stereo disparity (px of the 256² input) of a normalised disparity σ (any shape)."""
        d_min, d_max = self.disparity_range_px
        return d_min + (d_max - d_min) * sigma

    def depth_from_sigma(self, sigma: torch.Tensor) -> torch.Tensor:
        """Metric depth (mm) of a normalised disparity σ (any shape)."""
        fb = (self.focal_px * self.baseline_mm).float()
        return fb / self.disparity_from_sigma(sigma)

    def forward(self, rgb: torch.Tensor) -> tuple[torch.Tensor, ...]:
        sigmas = self.decoder(self.encoder(self.normalise(rgb)))
        return (self.depth_from_sigma(sigmas[0]), *sigmas)
