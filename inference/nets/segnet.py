"""The paper's spectral segmentation U-Net: RGB → 36 Otsu 2018 bands → U-Net → 5 class logits.

After Ali et al. (the paper's segmentation network, §"Segmentation training"): every level has
two 3×3 convolutions with dilation 2 and "same" padding (2), each followed by BatchNorm (our
addition, foldable into the convolution at export) and ReLU; 2×2 max-pooling down; up by a 2×2
transposed convolution (or bilinear upsampling and a 1×1 convolution) to half the channels,
concatenated with the skip of the same level; a final 1×1 convolution to the classes (`hw.classes`:
0 background, 1 cartilage, 2 meniscus, 3 ACL, 4 other); softmax at inference. Weights start
He-normal (fan-in), as Keras' ``he_normal`` kernel initializer does.

Level ``i`` (0 = full resolution) has ``base_channels * 2**i`` channels; ``depth`` poolings, so
the input's height and width must be multiples of ``2**depth``. Profiles (:data:`PROFILES`):

- ``paper``: base 64, depth 4 (64…1024 channels, 31 M parameters), for a GPU;
- ``realtime``: base 8, depth 4, depthwise-separable convolutions, run at half resolution
  (``input_scale`` 2: the RGB is 2×2 average-pooled before the front end and the logits are
  upsampled back bilinearly); 0.1 M parameters. At full resolution the front end alone costs
  about as much as the whole net at half resolution (onnxruntime, 2 threads, 256×256 input).

:class:`SegNet` takes RGB and runs :class:`~inference.nets.spectral.SpectralFrontEnd` inside, so
its ONNX graph takes (B, 3, H, W) RGB in [0, 1]; :class:`SpectralUNet` is the U-Net alone, on
precomputed (B, 36, H, W) bands.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from hw.classes import N_CLASSES
from inference.nets.spectral import (
    DEFAULT_MIN_LUMINANCE,
    N_BANDS,
    SpectralFrontEnd,
    SpectralMaps,
)


@dataclass(frozen=True)
class SegNetConfig:
    """Size and kind of the U-Net.

    Attributes:
        base_channels: channels at full resolution; level i has ``base_channels * 2**i``.
        depth: number of 2×2 poolings (levels = depth + 1).
        separable: 3×3 convolutions as depthwise (dilated) + pointwise 1×1 pairs.
        upsample: "transpose" (2×2 transposed convolution) or "bilinear" (+ 1×1 convolution).
        batch_norm: BatchNorm after every 3×3 convolution.
        dilation: of every 3×3 convolution (padding = dilation keeps the size).
        n_classes: output channels.
        in_channels: input channels of the U-Net (the spectral bands).
        input_scale: :class:`SegNet` works at 1/input_scale of the input resolution: the RGB
            is average-pooled by it before the front end, the logits upsampled back bilinearly.
    """

    base_channels: int = 64
    depth: int = 4
    separable: bool = False
    upsample: Literal["transpose", "bilinear"] = "transpose"
    batch_norm: bool = True
    dilation: int = 2
    n_classes: int = N_CLASSES
    in_channels: int = N_BANDS
    input_scale: int = 1

    def __post_init__(self) -> None:
        if min(self.base_channels, self.dilation, self.input_scale) < 1 or self.depth < 0:
            raise ValueError(
                f"base_channels ({self.base_channels}), dilation ({self.dilation}) and "
                f"input_scale ({self.input_scale}) must be >= 1 and depth ({self.depth}) >= 0"
            )
        if self.upsample not in ("transpose", "bilinear"):
            raise ValueError(f"upsample must be 'transpose' or 'bilinear', got {self.upsample!r}")

    def channels(self, level: int) -> int:
        return self.base_channels * 2**level


PROFILES: dict[str, SegNetConfig] = {
    "paper": SegNetConfig(base_channels=64, depth=4),
    "realtime": SegNetConfig(base_channels=8, depth=4, separable=True, input_scale=2),
}


def _conv3x3(c_in: int, c_out: int, config: SegNetConfig) -> list[nn.Module]:
    bias = not config.batch_norm
    pad = config.dilation
    if config.separable:
        layers: list[nn.Module] = [
            nn.Conv2d(c_in, c_in, 3, padding=pad, dilation=pad, groups=c_in, bias=False),
            nn.Conv2d(c_in, c_out, 1, bias=bias),
        ]
    else:
        layers = [nn.Conv2d(c_in, c_out, 3, padding=pad, dilation=pad, bias=bias)]
    if config.batch_norm:
        layers.append(nn.BatchNorm2d(c_out))
    layers.append(nn.ReLU(inplace=True))
    return layers


class _DoubleConv(nn.Sequential):
    """Two (3×3 dilated convolution, [BatchNorm], ReLU): (B, c_in, H, W) → (B, c_out, H, W)."""

    def __init__(self, c_in: int, c_out: int, config: SegNetConfig) -> None:
        super().__init__(*_conv3x3(c_in, c_out, config), *_conv3x3(c_out, c_out, config))


class _Up(nn.Module):
    """(B, c, H, W) → (B, c // 2, 2H, 2W) by transposed convolution or bilinear + 1×1."""

    def __init__(self, c_in: int, c_out: int, mode: str) -> None:
        super().__init__()
        self.mode = mode
        if mode == "transpose":
            self.conv: nn.Module = nn.ConvTranspose2d(c_in, c_out, 2, stride=2)
        else:
            self.conv = nn.Conv2d(c_in, c_out, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.mode == "transpose":
            return self.conv(x)
        x = F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)
        return self.conv(x)


class SpectralUNet(nn.Module):
    """The U-Net on spectral bands: (B, in_channels, H, W) → logits (B, n_classes, H, W).

    H and W must be multiples of ``2**config.depth``.
    """

    def __init__(self, config: SegNetConfig) -> None:
        super().__init__()
        self.config = config
        depth = config.depth
        self.down = nn.ModuleList(
            _DoubleConv(
                config.in_channels if i == 0 else config.channels(i - 1),
                config.channels(i),
                config,
            )
            for i in range(depth + 1)
        )
        self.up = nn.ModuleList(
            _Up(config.channels(i + 1), config.channels(i), config.upsample)
            for i in reversed(range(depth))
        )
        self.merge = nn.ModuleList(
            _DoubleConv(2 * config.channels(i), config.channels(i), config)
            for i in reversed(range(depth))
        )
        self.head = nn.Conv2d(config.channels(0), config.n_classes, 1)
        for module in self.modules():
            if isinstance(module, nn.Conv2d | nn.ConvTranspose2d):
                nn.init.kaiming_normal_(module.weight, mode="fan_in", nonlinearity="relu")
                if module.bias is not None:
                    nn.init.zeros_(module.bias)

    def forward(self, bands: torch.Tensor) -> torch.Tensor:
        """(B, in_channels, H, W) → logits (B, n_classes, H, W)."""
        multiple = 2**self.config.depth
        if bands.shape[-2] % multiple or bands.shape[-1] % multiple:
            raise ValueError(
                f"input height and width must be multiples of {multiple}, got "
                f"{tuple(bands.shape[-2:])}"
            )
        skips = []
        x = bands
        for i, block in enumerate(self.down):
            if i > 0:
                x = F.max_pool2d(x, 2)
            x = block(x)
            skips.append(x)
        skips.pop()
        for up, merge in zip(self.up, self.merge, strict=True):
            x = merge(torch.cat([up(x), skips.pop()], dim=1))
        return self.head(x)


class SegNet(nn.Module):
    """RGB → logits: the spectral front end then the U-Net, one exportable graph.

    Args:
        config: a :data:`PROFILES` name or a :class:`SegNetConfig`.
        maps: the Otsu 2018 maps for the front end (default: the shipped ones).
        min_luminance: pixels darker than this (relative luminance) get all-zero bands.

    Example:
        >>> net = SegNet("realtime").eval()
        >>> net(torch.rand(1, 3, 64, 64)).shape
        torch.Size([1, 5, 64, 64])
    """

    def __init__(
        self,
        config: SegNetConfig | str = "realtime",
        maps: SpectralMaps | None = None,
        *,
        min_luminance: float = DEFAULT_MIN_LUMINANCE,
    ) -> None:
        super().__init__()
        if isinstance(config, str):
            if config not in PROFILES:
                raise ValueError(f"unknown profile {config!r}; known: {sorted(PROFILES)}")
            config = PROFILES[config]
        self.config = config
        self.front = SpectralFrontEnd(maps, min_luminance=min_luminance)
        self.unet = SpectralUNet(config)

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) sRGB float in [0, 1] → logits (B, n_classes, H, W).

        H and W must be multiples of ``input_scale * 2**depth``. Dark pixels reach the U-Net as
        all-zero bands (the front end zeroes them).
        """
        scale = self.config.input_scale
        if scale == 1:
            return self.unet(self.front(rgb))
        multiple = scale * 2**self.config.depth
        if rgb.shape[-2] % multiple or rgb.shape[-1] % multiple:
            raise ValueError(
                f"input height and width must be multiples of {multiple}, got "
                f"{tuple(rgb.shape[-2:])}"
            )
        logits = self.unet(self.front(F.avg_pool2d(rgb, scale)))
        return F.interpolate(
            logits, scale_factor=float(scale), mode="bilinear", align_corners=False
        )

    @torch.no_grad()
    def predict(self, rgb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 3, H, W) RGB → probabilities (B, n_classes, H, W) float and labels (B, H, W)
        int64 (the most probable class)."""
        probs = class_probabilities(self, rgb)
        return probs, probs.argmax(dim=1)


def class_probabilities(
    net: nn.Module, rgb: torch.Tensor, *, flip_average: bool = False, flip_vertical: bool = False
) -> torch.Tensor:
    """(B, n_classes, H, W) class probabilities of the seg net `net` (RGB → logits) for `rgb`
    (B, 3, H, W) sRGB in [0, 1]: the softmax of its logits, or with `flip_average` the mean of
    that and the mirrored softmax of the left-right mirror image (one pass of batch 2B; the
    classes have no side, so the mirror image is an image of the same tissues); with
    `flip_vertical` too, also of the upside-down image and of its mirror image (one pass of
    batch 4B: a scope turns freely about its axis, so the knee is seen either way up).

    The softmax is written out (max, exp, sum, divide), as the exported graph needs it
    (`inference.export.graphs.SegGraph`)."""
    if flip_vertical and not flip_average:
        raise ValueError("flip_vertical averages the mirror images too: it needs flip_average")
    flips = [()]
    if flip_average:
        flips.append((3,))
    if flip_vertical:
        flips += [(2,), (2, 3)]
    logits = net(torch.cat([torch.flip(rgb, dims=d) if d else rgb for d in flips]))
    exp = torch.exp(logits - logits.amax(dim=1, keepdim=True))
    probs = exp / exp.sum(dim=1, keepdim=True)
    if len(flips) == 1:
        return probs
    parts = probs.chunk(len(flips))
    total = parts[0]
    for d, part in zip(flips[1:], parts[1:], strict=True):
        total = total + torch.flip(part, dims=d)
    return total * (1.0 / len(flips))
