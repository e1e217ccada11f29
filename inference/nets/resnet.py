"""ResNet encoders with torchvision's parameter names, so that ImageNet weights saved from
torchvision (``torch.save(resnet50(weights=...).state_dict(), FILE)``) load into them.

The encoder returns the five feature maps a U-Net decoder takes its skips from:
``[relu(bn1(conv1)) at 1/2, layer1 at 1/4, layer2 at 1/8, layer3 at 1/16, layer4 at 1/32]``.
`in_frames` > 1 widens ``conv1`` to ``3·in_frames`` input channels (stacked RGB frames, as the
pose network takes ``(I_t, I_{t+1})``); pretrained ``conv1`` weights are then repeated once per
frame and divided by `in_frames`, so the response to identical frames is unchanged.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import nn

from inference.errors import InferenceDataError, torch_load_reason

LAYERS = {18: (2, 2, 2, 2), 34: (3, 4, 6, 3), 50: (3, 4, 6, 3)}


class EncoderWeightsError(InferenceDataError, ValueError):
    """A weights file that does not fit the encoder (missing or unexpected keys, shapes)."""


def conv3x3(c_in: int, c_out: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, c_in: int, width: int, stride: int = 1) -> None:
        super().__init__()
        c_out = width * self.expansion
        self.conv1 = conv3x3(c_in, width, stride)
        self.bn1 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = conv3x3(width, c_out)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.downsample = _shortcut(c_in, c_out, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(out)) + identity)


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, c_in: int, width: int, stride: int = 1) -> None:
        super().__init__()
        c_out = width * self.expansion
        self.conv1 = nn.Conv2d(c_in, width, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = conv3x3(width, width, stride)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = nn.Conv2d(width, c_out, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(c_out)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _shortcut(c_in, c_out, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        return self.relu(self.bn3(self.conv3(out)) + identity)


def _shortcut(c_in: int, c_out: int, stride: int) -> nn.Sequential | None:
    if stride == 1 and c_in == c_out:
        return None
    return nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out))


class ResNetEncoder(nn.Module):
    """ResNet-18/34/50 trunk (no pooling head, no ``fc``) over ``3·in_frames`` channels.

    `widths` (stem, layer1..4 base widths) defaults to torchvision's (64, 64, 128, 256, 512);
    narrower widths give the small encoders of the realtime profile (no pretrained weights fit
    those). ``channels`` lists the five output feature widths.
    """

    def __init__(
        self,
        depth: int = 18,
        in_frames: int = 1,
        widths: tuple[int, int, int, int, int] = (64, 64, 128, 256, 512),
    ) -> None:
        super().__init__()
        if depth not in LAYERS:
            raise ValueError(f"ResNet depth must be one of {sorted(LAYERS)}, got {depth}")
        if in_frames < 1:
            raise ValueError(f"in_frames must be >= 1, got {in_frames}")
        self.depth, self.in_frames = depth, in_frames
        block = Bottleneck if depth == 50 else BasicBlock
        stem, *layer_widths = widths
        self.conv1 = nn.Conv2d(3 * in_frames, stem, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(stem)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        c_in, channels = stem, [stem]
        for i, (count, width) in enumerate(zip(LAYERS[depth], layer_widths, strict=True)):
            blocks = []
            for j in range(count):
                stride = 2 if (i > 0 and j == 0) else 1
                blocks.append(block(c_in, width, stride))
                c_in = width * block.expansion
            setattr(self, f"layer{i + 1}", nn.Sequential(*blocks))
            channels.append(c_in)
        self.channels = tuple(channels)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """`x` (B, 3·in_frames, H, W), ImageNet-normalised → five feature maps (see module)."""
        f0 = self.relu(self.bn1(self.conv1(x)))
        f1 = self.layer1(self.maxpool(f0))
        f2 = self.layer2(f1)
        f3 = self.layer3(f2)
        f4 = self.layer4(f3)
        return [f0, f1, f2, f3, f4]

    def load_torchvision(self, state: Mapping[str, torch.Tensor]) -> None:
        """Load a torchvision ResNet state dict (``fc.*`` ignored); every other key must match.

        Raises `EncoderWeightsError` naming the missing, unexpected or misshaped keys.
        """
        state = {k: v for k, v in state.items() if not k.startswith("fc.")}
        if self.in_frames > 1 and "conv1.weight" in state:
            w = state["conv1.weight"]
            state["conv1.weight"] = w.repeat(1, self.in_frames, 1, 1) / self.in_frames
        own = self.state_dict()
        missing = sorted(set(own) - set(state))
        unexpected = sorted(set(state) - set(own))
        misshaped = sorted(k for k in set(own) & set(state) if own[k].shape != state[k].shape)
        if missing or unexpected or misshaped:
            parts = [
                f"{name}: {keys[:4]}{' ...' if len(keys) > 4 else ''}"
                for name, keys in (
                    ("missing", missing),
                    ("unexpected", unexpected),
                    ("wrong shape", misshaped),
                )
                if keys
            ]
            raise EncoderWeightsError(
                f"weights do not fit a ResNet-{self.depth} encoder ({'; '.join(parts)})"
            )
        self.load_state_dict(state)


def load_encoder_weights(encoder: ResNetEncoder, path: str) -> None:
    """`encoder.load_torchvision` from a file written by ``torch.save(state_dict)``, loaded with
    ``weights_only=True``."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a damaged or foreign file
        raise EncoderWeightsError(
            f"{path}: cannot read encoder weights ({torch_load_reason(exc)})"
        ) from exc
    if not isinstance(state, Mapping):
        raise EncoderWeightsError(f"{path}: not a state dict (got {type(state).__name__})")
    try:
        encoder.load_torchvision(state)
    except EncoderWeightsError as exc:
        raise EncoderWeightsError(f"{path}: {exc}") from exc
