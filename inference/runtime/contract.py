"""What an arthromap ONNX model is: its tensors and its metadata, per net kind.

This module owns the format: `inference.export` writes models to it, `inference.runtime.models`
checks them against it. No torch, numpy or onnxruntime here.

Tensors (fixed 256×256, batch axis ``N`` dynamic, NCHW):

- ``depth``: ``image`` (N, 3, 256, 256) float32 → ``depth_mm`` (N, 1, 256, 256) float32
  (z-depth along the rectified left camera's optical axis, mm) and ``disparity`` (N, 1, 256,
  256) float32 (the finest-scale sigmoid disparity σ ∈ (0, 1), see `inference.nets.depth`);
  a *stereo* depth model (``camera.eyes`` 2) takes ``images`` (N, 6, 256, 256) instead, the
  rectified left and right images stacked on channels, and gives the same outputs (the left
  eye's depth; `input_specs`);
- ``pose``: ``frames`` (N, 6, 256, 256) float32, ``(I_t, I_{t+1})`` stacked on channels →
  ``pose`` (N, 6) float32 (scipy extrinsic Euler ``xyz`` rad, translation mm) and ``T``
  (N, 4, 4) float32, both of ``X_{t→t+1}`` (the camera at t+1 in the camera at t);
- ``seg``: ``image`` (N, 3, 256, 256) float32 → ``probs`` (N, 5, 256, 256) float32 softmax and
  ``labels`` (N, 256, 256) uint8 argmax.

Every image input is sRGB in [0, 1] (uint8 / 255) of the *rectified* left camera, RGB order;
the graphs normalise it themselves (ImageNet mean and std for depth and pose, the spectral front
end for seg), so the caller divides by 255 and nothing else.

Metadata (``metadata_props``, every value a JSON string): the keys of :data:`COMMON_KEYS`
(``input`` and ``outputs`` say in words what the tensors hold, ``training`` the run id, epoch,
config and the checksums of the sessions the net was trained on, ``export`` the software
versions, the opset and the parity figures), and
per kind those of :data:`KIND_KEYS` (``camera`` for depth: ``K``, ``focal_px``,
``baseline_mm``, ``disparity_range_px``, ``depth_range_mm``, ``metric`` and ``eyes``, 1 or 2,
absent in the mono models made before stereo ones were); ``classes`` for seg:
a list of ``{"id", "name", "colour_bgr"}``, and ``flip_average`` (true: ``probs`` is the mean
over the image and its left-right mirror image, `output_description`; absent in the models
made before it, which do not), and ``flip_vertical`` (true: over the upside-down image and its
mirror image too; absent: false); ``motion`` for pose: the convention and the training
``stride_frames``).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from hw.classes import N_CLASSES
from inference.errors import InferenceDataError

FORMAT = 1
SIZE = 256  # input height and width, pixels
NET_KINDS = ("depth", "pose", "seg")
BATCH = "N"  # the dynamic batch axis


@dataclass(frozen=True)
class TensorSpec:
    """A graph input or output: `name`, numpy `dtype` name and `shape` (ints; `BATCH` for the
    dynamic batch axis)."""

    name: str
    dtype: str
    shape: tuple[int | str, ...]


IMAGE = TensorSpec("image", "float32", (BATCH, 3, SIZE, SIZE))
INPUTS: dict[str, tuple[TensorSpec, ...]] = {
    "depth": (IMAGE,),
    "pose": (TensorSpec("frames", "float32", (BATCH, 6, SIZE, SIZE)),),
    "seg": (IMAGE,),
}
OUTPUTS: dict[str, tuple[TensorSpec, ...]] = {
    "depth": (
        TensorSpec("depth_mm", "float32", (BATCH, 1, SIZE, SIZE)),
        TensorSpec("disparity", "float32", (BATCH, 1, SIZE, SIZE)),
    ),
    "pose": (
        TensorSpec("pose", "float32", (BATCH, 6)),
        TensorSpec("T", "float32", (BATCH, 4, 4)),
    ),
    "seg": (
        TensorSpec("probs", "float32", (BATCH, N_CLASSES, SIZE, SIZE)),
        TensorSpec("labels", "uint8", (BATCH, SIZE, SIZE)),
    ),
}

STEREO_DEPTH_INPUTS = (TensorSpec("images", "float32", (BATCH, 6, SIZE, SIZE)),)

COMMON_KEYS = ("arthromap_format", "net", "profile", "input", "outputs", "training", "export")
KIND_KEYS = {"depth": ("camera",), "pose": ("motion",), "seg": ("classes",)}

INPUT_DESCRIPTION = {
    "depth": "image: (N, 3, 256, 256) float32 sRGB in [0, 1] (uint8 / 255), RGB order, of the "
    "rectified left camera; ImageNet mean/std normalisation is inside the graph",
    "pose": "frames: (N, 6, 256, 256) float32, channels 0-2 the frame at t and 3-5 the frame at "
    "t+1, each sRGB in [0, 1] (uint8 / 255), RGB order, rectified left camera; ImageNet "
    "mean/std normalisation is inside the graph",
    "seg": "image: (N, 3, 256, 256) float32 sRGB in [0, 1] (uint8 / 255), RGB order, of the "
    "rectified left camera; the RGB to 36-band spectral front end is inside the graph",
}
STEREO_DEPTH_INPUT_DESCRIPTION = (
    "images: (N, 6, 256, 256) float32, channels 0-2 the rectified left camera and 3-5 the "
    "rectified right camera of the same instant, each sRGB in [0, 1] (uint8 / 255), RGB order; "
    "ImageNet mean/std normalisation is inside the graph"
)
OUTPUT_DESCRIPTION = {
    "depth": {
        "depth_mm": "(N, 1, 256, 256) float32 z-depth along the rectified left camera's optical "
        "axis, mm, within camera.depth_range_mm",
        "disparity": "(N, 1, 256, 256) float32 finest-scale sigmoid disparity in (0, 1): "
        "disparity_px = d_min + (d_max - d_min) * sigma, d = camera.disparity_range_px",
    },
    "pose": {
        "pose": "(N, 6) float32 X_{t->t+1}: scipy extrinsic Euler xyz (rad), translation (mm)",
        "T": "(N, 4, 4) float32 X_{t->t+1} as a matrix (mm)",
    },
    "seg": {
        "probs": "(N, 5, 256, 256) float32 class probabilities (softmax), classes as in 'classes'",
        "labels": "(N, 256, 256) uint8 the most probable class",
    },
}
FLIP_AVERAGED_PROBS = (
    "(N, 5, 256, 256) float32 class probabilities: the mean of the softmax for the image and "
    "the mirrored softmax for its left-right mirror image (flip_average), classes as in 'classes'"
)
FOUR_FLIP_AVERAGED_PROBS = (
    "(N, 5, 256, 256) float32 class probabilities: the mean of the softmax for the image and "
    "the softmax, flipped back, for its left-right mirror image, its upside-down image and the "
    "mirror image of that (flip_average, flip_vertical), classes as in 'classes'"
)
MOTION_CONVENTION = (
    "X_{t->t+1}: the pose of the camera at t+1 in the camera frame at t (maps points of frame "
    "t+1 into frame t), rectified left camera; pose = scipy extrinsic Euler xyz (rad) and "
    "translation (mm)"
)


def model_eyes(net: str, values: Mapping[str, Any]) -> int:
    """The camera eyes a model of kind `net` with metadata `values` takes: 2 for a stereo
    depth model (``camera.eyes`` 2), else 1."""
    camera = values.get("camera") if net == "depth" else None
    return 2 if isinstance(camera, Mapping) and camera.get("eyes") == 2 else 1


def input_specs(net: str, values: Mapping[str, Any]) -> tuple[TensorSpec, ...]:
    """The inputs of a model of kind `net` with metadata `values` (see module)."""
    return STEREO_DEPTH_INPUTS if model_eyes(net, values) == 2 else INPUTS[net]


def input_description(net: str, values: Mapping[str, Any]) -> str:
    """What the inputs of a model of kind `net` with metadata `values` hold, in words."""
    if model_eyes(net, values) == 2:
        return STEREO_DEPTH_INPUT_DESCRIPTION
    return INPUT_DESCRIPTION[net]


def output_description(net: str, values: Mapping[str, Any]) -> dict[str, str]:
    """What each output of a model of kind `net` with metadata `values` holds, in words."""
    if net == "seg" and values.get("flip_average") is True:
        both = values.get("flip_vertical") is True
        return {**OUTPUT_DESCRIPTION[net], "probs": FOUR_FLIP_AVERAGED_PROBS if both
                else FLIP_AVERAGED_PROBS}  # fmt: skip
    return OUTPUT_DESCRIPTION[net]


@dataclass(frozen=True)
class ModelInfo:
    """A model's decoded metadata: `net` kind, `profile`, and every key's value (`values`)."""

    net: str
    profile: str
    values: Mapping[str, Any]

    def __getitem__(self, key: str) -> Any:
        return self.values[key]


def encode_metadata(values: Mapping[str, Any]) -> dict[str, str]:
    """``metadata_props`` of a model: every value as a JSON string. `values` must hold the keys
    its net kind needs (see module); raises `ValueError` otherwise."""
    values = {"arthromap_format": FORMAT, **values}
    net = values.get("net")
    if net not in NET_KINDS:
        raise ValueError(f"metadata 'net' must be one of {NET_KINDS}, got {net!r}")
    missing = [k for k in (*COMMON_KEYS, *KIND_KEYS[net]) if k not in values]
    if missing:
        raise ValueError(f"metadata of a {net} model lacks {missing}")
    return {k: json.dumps(v, sort_keys=True) for k, v in values.items()}


class MetadataError(InferenceDataError, ValueError):
    """Metadata that does not follow the format; the message names the key."""


def decode_metadata(props: Mapping[str, str]) -> ModelInfo:
    """The `ModelInfo` of a model's ``metadata_props``; `MetadataError` names the missing or
    malformed key."""
    if "net" not in props:
        raise MetadataError("no arthromap metadata (key 'net' missing)")
    values: dict[str, Any] = {}
    for key, text in props.items():
        try:
            values[key] = json.loads(text)
        except json.JSONDecodeError as exc:
            raise MetadataError(f"metadata key {key!r} is not JSON ({exc})") from exc
    if values.get("arthromap_format") != FORMAT:
        raise MetadataError(
            f"metadata format {values.get('arthromap_format')!r}, this version reads {FORMAT}"
        )
    net = values["net"]
    if net not in NET_KINDS:
        raise MetadataError(f"metadata 'net' is {net!r}, not one of {NET_KINDS}")
    missing = [k for k in (*COMMON_KEYS, *KIND_KEYS[net]) if k not in values]
    if missing:
        raise MetadataError(f"metadata of a {net} model lacks key(s) {missing}")
    return ModelInfo(net=net, profile=str(values["profile"]), values=values)
