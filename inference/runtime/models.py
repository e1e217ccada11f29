"""Loading an exported model and checking it before use (a file is untrusted): the bytes are
ONNX and pass `onnx.checker`, the metadata follows `inference.runtime.contract` and names the
expected net, its values pass `inference.runtime.metadata_values`, the session's inputs and
outputs have the contract's names, types and shapes, and (for a depth model) its camera agrees
with the rig's (`check_rig`). Every failure is a `ModelError` naming the file.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort

from inference.runtime.contract import (
    BATCH,
    NET_KINDS,
    OUTPUTS,
    MetadataError,
    ModelInfo,
    TensorSpec,
    decode_metadata,
    input_specs,
    model_eyes,
)
from inference.runtime.errors import CalibrationMismatchError, ModelError
from inference.runtime.metadata_values import check_values
from inference.runtime.sessions import create_session

RIG_TOLERANCE = 0.01  # relative: a depth model's camera against the rig's (`check_rig`)
_ORT_TYPES = {"float32": "tensor(float)", "uint8": "tensor(uint8)", "int64": "tensor(int64)"}


@dataclass(frozen=True, eq=False)
class OnnxNet:
    """A checked model: its `source` (file), decoded metadata `info` and onnxruntime `session`."""

    source: str
    info: ModelInfo
    session: ort.InferenceSession

    @property
    def kind(self) -> str:
        """ "depth", "pose" or "seg"."""
        return self.info.net

    @property
    def eyes(self) -> int:
        """The camera eyes its input takes: 2 for a stereo depth model, else 1."""
        return model_eyes(self.kind, self.info.values)

    @property
    def provider(self) -> str:
        """The execution provider that runs the graph (onnxruntime drops one it cannot start,
        so this is the first of those it kept)."""
        return self.session.get_providers()[0]

    def run(self, x: np.ndarray) -> dict[str, np.ndarray]:
        """The outputs (name → array) for the input batch `x` (see the contract)."""
        names = [spec.name for spec in OUTPUTS[self.kind]]
        values = self.session.run(names, {input_specs(self.kind, self.info.values)[0].name: x})
        return dict(zip(names, values, strict=True))


def load_net(
    path: str | Path,
    kind: str,
    *,
    threads: int | None = None,
    providers: Sequence[str] | None = None,
) -> OnnxNet:
    """The model file at `path`, checked to be an arthromap `kind` model (see module)."""
    path = Path(path)
    if not path.is_file():
        raise ModelError(str(path), "no such model file")
    return net_from_bytes(path.read_bytes(), str(path), kind, threads=threads, providers=providers)


def net_from_bytes(
    data: bytes,
    source: str,
    kind: str,
    *,
    threads: int | None = None,
    providers: Sequence[str] | None = None,
) -> OnnxNet:
    """A model from its serialised bytes, checked as `load_net` does; `source` names it in
    errors."""
    if kind not in NET_KINDS:
        raise ValueError(f"kind must be one of {NET_KINDS}, got {kind!r}")
    if not data:
        raise ModelError(source, "empty file, not an ONNX model")
    try:
        model = onnx.load_model_from_string(data)
        onnx.checker.check_model(model)
    except Exception as exc:  # protobuf's DecodeError, onnx's ValidationError, ...
        raise ModelError(source, f"not a valid ONNX model ({_first_line(exc)})") from exc
    try:
        info = decode_metadata({p.key: p.value for p in model.metadata_props})
        check_values(info)
    except MetadataError as exc:
        raise ModelError(source, str(exc)) from exc
    if info.net != kind:
        raise ModelError(source, f"a {info.net} model, not a {kind} model")
    try:
        session = create_session(data, threads=threads, providers=providers)
    except Exception as exc:  # onnxruntime's own error types (Fail, InvalidGraph, ...)
        raise ModelError(source, f"onnxruntime cannot load it ({_first_line(exc)})") from exc
    _check_tensors(source, "input", session.get_inputs(), input_specs(kind, info.values))
    _check_tensors(source, "output", session.get_outputs(), OUTPUTS[kind])
    return OnnxNet(source, info, session)


def check_rig(
    net: OnnxNet, K: np.ndarray, baseline_mm: float, *, tolerance: float = RIG_TOLERANCE
) -> None:
    """Raise `CalibrationMismatchError` when the depth model's rectified camera is not the
    rig's (`K` 3×3 and `baseline_mm`): its focal lengths ``fx``, ``fy`` (px) or baseline (mm)
    more than `tolerance` apart (relative), or its principal point ``cx``, ``cy`` more than
    `tolerance` × the rig's ``fx`` pixels apart (the same angle, `tolerance` rad, off the
    optical axis: 1.2 px at f = 122 px)."""
    if net.kind != "depth":
        raise ValueError(f"{net.source}: only a depth model has a camera, this is {net.kind}")
    camera = net.info["camera"]
    model_K = np.asarray(camera["K"], dtype=float)
    K = np.asarray(K, dtype=float)
    scale = {"focal length fx (px)": (model_K[0, 0], K[0, 0], abs(K[0, 0])),
             "focal length fy (px)": (model_K[1, 1], K[1, 1], abs(K[1, 1])),
             "baseline (mm)": (camera["baseline_mm"], float(baseline_mm), abs(baseline_mm)),
             "principal point cx (px)": (model_K[0, 2], K[0, 2], abs(K[0, 0])),
             "principal point cy (px)": (model_K[1, 2], K[1, 2], abs(K[0, 0]))}  # fmt: skip
    for what, (model, rig, reference) in scale.items():
        if abs(model - rig) > tolerance * reference:
            raise CalibrationMismatchError(
                net.source,
                f"made for a camera with {what} {model:.6g}, the rig has {rig:.6g} "
                f"({abs(model - rig) / reference:.2%} of {reference:.6g} apart, more than "
                f"{tolerance:.0%}); export a model trained for this rig",
            )


def _check_tensors(
    source: str, what: str, actual: Sequence[ort.NodeArg], wanted: Sequence[TensorSpec]
) -> None:
    have = [(a.name, a.type, _shape(a.shape)) for a in actual]
    want = [(w.name, _ORT_TYPES[w.dtype], w.shape) for w in wanted]
    if have != want:
        raise ModelError(source, f"{what}s are {have}, wanted {want}")


def _shape(shape: Sequence[int | str | None]) -> tuple[int | str, ...]:
    """A session's shape with the batch axis (the first; symbolic or unknown) as `BATCH`."""
    first = shape[0] if shape else None
    dynamic = BATCH if first is None or isinstance(first, str) else first
    return (dynamic, *shape[1:]) if shape else ()


def _first_line(exc: Exception) -> str:
    text = str(exc).strip() or type(exc).__name__
    return text.splitlines()[0]
