"""Network profiles: `paper` (the paper's sizes, for a GPU) and `realtime` (CPU real time).

`realtime` was chosen from onnxruntime measurements on the 2-core development machine (batch 1,
256², 2 intra-op threads, no spinning; the machine loaded by other work, so ±30 %):

| depth net                                            | params | ort ms |
|------------------------------------------------------|--------|--------|
| ResNet-18 encoder, full decoder (paper-like)         | 14.3 M | 195    |
| ResNet-18 at widths 16-16-24-48-96, decoder to 1/2   | 0.61 M | 33     |
| separable 16-24-40-64-96, decoder 16…64 to full res  | 0.24 M | 48     |
| separable 16-24-40-64-96, decoder 16…64 to 1/2       | 0.24 M | 19     |
| separable 16-24-40-64-96, decoder 8…48 to 1/2 (pick) | 0.22 M | 15–18  |

The separable encoder alone costs ~1.4 ms: the decoder's convolutions at 1/2 resolution are
most of the cost, so the pick stops the decoder at 1/2 and upsamples σ bilinearly. The pose net
(separable encoder over the stacked pair, run at 128² inside the graph) costs ~2 ms against
52 ms for a ResNet-18 at 256². The segmentation net is `inference.nets.segnet`'s profile of
the same name.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from torch import nn

from inference.nets.depth import DepthNet, DispDecoder
from inference.nets.mobile import SeparableEncoder
from inference.nets.pose import PoseNet
from inference.nets.resnet import ResNetEncoder
from inference.nets.stereo_encoder import StereoEncoder

PROFILES = ("paper", "realtime")


@dataclass(frozen=True)
class DepthPoseProfile:
    """The architecture of a profile's depth and pose nets."""

    name: str
    encoder: str  # "resnet" or "separable"
    resnet_depth: int
    encoder_widths: tuple[int, int, int, int, int]
    decoder_widths: tuple[int, int, int, int, int]
    decoder_stop_level: int
    pose_widths: tuple[int, int, int, int, int]
    pose_hidden: int
    pose_input_scale: float

    def as_dict(self) -> dict:
        return asdict(self)


DEPTH_POSE_PROFILES = {
    "paper": DepthPoseProfile(
        name="paper",
        encoder="resnet",
        resnet_depth=50,
        encoder_widths=(64, 64, 128, 256, 512),
        decoder_widths=(16, 32, 64, 128, 256),
        decoder_stop_level=0,
        pose_widths=(64, 64, 128, 256, 512),
        pose_hidden=256,
        pose_input_scale=1.0,
    ),
    "realtime": DepthPoseProfile(
        name="realtime",
        encoder="separable",
        resnet_depth=0,
        encoder_widths=(16, 24, 40, 64, 96),
        decoder_widths=(8, 8, 16, 32, 48),
        decoder_stop_level=1,
        pose_widths=(16, 24, 40, 64, 96),
        pose_hidden=64,
        pose_input_scale=0.5,
    ),
}


def profile(name: str) -> DepthPoseProfile:
    if name not in DEPTH_POSE_PROFILES:
        raise ValueError(f"unknown profile {name!r}; known: {', '.join(PROFILES)}")
    return DEPTH_POSE_PROFILES[name]


def _encoder(p: DepthPoseProfile, in_frames: int, widths: tuple[int, ...]) -> nn.Module:
    if p.encoder == "resnet":
        return ResNetEncoder(p.resnet_depth, in_frames, widths)
    return SeparableEncoder(in_frames, widths)


def build_depth_net(name: str, *, focal_px: float, baseline_mm: float, eyes: int = 1) -> DepthNet:
    """The depth net of profile `name` for a rectified camera of focal `focal_px` (px) and
    stereo baseline `baseline_mm` (see `inference.nets.depth` for how they fix the scale);
    `eyes` 2: the stereo net, both rectified eyes in (`inference.nets.stereo_encoder`, the
    realtime profile's widths)."""
    p = profile(name)
    if eyes == 2:
        if p.encoder != "separable":
            raise ValueError(f"the stereo depth net has the realtime profile's encoder, not {name}")
        encoder: nn.Module = StereoEncoder(p.encoder_widths)
    elif eyes == 1:
        encoder = _encoder(p, 1, p.encoder_widths)
    else:
        raise ValueError(f"eyes must be 1 or 2, got {eyes}")
    decoder = DispDecoder(encoder.channels, p.decoder_widths, p.decoder_stop_level)
    return DepthNet(encoder, decoder, focal_px=focal_px, baseline_mm=baseline_mm)


def build_pose_net(name: str, *, input_scale: float | None = None) -> PoseNet:
    """The pose net of profile `name`; `input_scale`: the factor it resizes its pair by inside
    the graph (None: the profile's). Its weights do not depend on it (the head pools)."""
    p = profile(name)
    scale = p.pose_input_scale if input_scale is None else input_scale
    return PoseNet(_encoder(p, 2, p.pose_widths), p.pose_hidden, scale)
