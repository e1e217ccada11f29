"""Trained nets → ONNX files that `inference.runtime` loads, checked against torch first.

`export_checkpoint`: a depth-pose checkpoint gives ``<stem>_depth.onnx`` and
``<stem>_pose.onnx`` (or the one asked for), a seg checkpoint ``<stem>.onnx``. Each net is
wrapped (`inference.export.graphs`), exported at a fixed 256×256 with a dynamic batch axis,
given the metadata of `inference.runtime.contract`, checked by `onnx.checker` and loaded the
way the runtime loads it (`inference.runtime.models.net_from_bytes`: names, types, shapes,
metadata), then compared with the torch net on the same frames (`inference.export.parity`).
Only when every net passes are the files written, each atomically (a temporary file in the same
folder, fsync, rename). Existing files are replaced only with ``force``.

The exporter is torch's TorchScript-based one (``dynamo=False``): the dynamo exporter needs
`onnxscript`, which is not a dependency; its deprecation warnings are silenced around the call.
torch folds constants itself (``do_constant_folding``, the default).

onnxruntime's offline graph optimisation (a session's ``optimized_model_filepath``, basic
level: the portable one; the extended level writes operators of onnxruntime's own CPU provider)
is not applied: `bench/nets.py` (``ort_offline_ms``, 2 threads, batch 1, 256², medians of 30,
interleaved, load average 3 on 2 cores) found the same run time as the plain export under the
runtime's own ``ORT_ENABLE_ALL`` — trained realtime nets: depth 14.5 / 14.6 ms, pose 2.64 /
2.66 ms, seg 17.2 / 17.8 ms (plain / offline) — and slower for the paper nets (depth 449 / 465,
pose 216 / 261, seg 1965 / 2239 ms, 5 repeats); it saves 5–27 ms of session creation, once.
"""

from __future__ import annotations

import io
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import onnx
import torch
from torch import nn

from inference.atomic import write_bytes_atomic
from inference.errors import InferenceUsageError
from inference.export import parity
from inference.export.errors import ExportError
from inference.export.graphs import DepthGraph, PoseGraph, SegGraph
from inference.nets.depth import DepthNet
from inference.nets.pose import PoseNet
from inference.runtime.contract import (
    BATCH,
    MOTION_CONVENTION,
    OUTPUTS,
    encode_metadata,
    input_description,
    input_specs,
    model_eyes,
    output_description,
)
from inference.runtime.models import net_from_bytes

MIN_OPSET = 17
DEFAULT_OPSET = 17
CHECKPOINT_NETS = {"depth-pose": ("depth", "pose"), "seg": ("seg",)}


@dataclass(frozen=True, eq=False)
class NetExport:
    """One net to export: its `kind`, the wrapped `graph` (see `inference.export.graphs`) and
    its metadata beyond what the export adds (``profile``, ``training`` and the kind's key)."""

    kind: str
    graph: nn.Module
    metadata: Mapping[str, Any]


@dataclass(frozen=True)
class Written:
    """A model file written: its `kind`, `path` and parity `figures`."""

    kind: str
    path: Path
    figures: Mapping[str, float]


def output_paths(out: Path, kinds: Sequence[str]) -> dict[str, Path]:
    """Where each net goes: `out` itself for one seg net, ``<stem>_<kind>.onnx`` beside it for
    the nets of a depth-pose checkpoint."""
    if out.suffix != ".onnx":
        raise InferenceUsageError(f"--out {out}: must end in .onnx")
    if tuple(kinds) == ("seg",):
        return {"seg": out}
    return {kind: out.with_name(f"{out.stem}_{kind}.onnx") for kind in kinds}


def nets_of_checkpoint(
    path: Path,
    net: str | None = None,
    *,
    seg_flip_average: bool = False,
    seg_flip_vertical: bool = False,
) -> list[NetExport]:
    """The nets of the checkpoint at `path` (all, or only `net`), with their metadata;
    `seg_flip_average`: a seg net's graph averages over the image and its mirror image,
    `seg_flip_vertical` over their upside-down images too (`seg_export`); both refused for a
    depth-pose checkpoint."""
    from inference.train.checkpoint import (
        depth_net_trained,
        load_checkpoint,
        load_depth_pose,
        load_seg,
    )

    checkpoint = load_checkpoint(path)
    kind = checkpoint["kind"]
    kinds = CHECKPOINT_NETS.get(kind)
    if kinds is None:
        raise InferenceUsageError(
            f"{path}: a {kind!r} checkpoint; export reads {' and '.join(CHECKPOINT_NETS)} ones"
        )
    if net is not None and net not in kinds:
        raise InferenceUsageError(
            f"{path}: a {kind} checkpoint has no {net} net (it holds: {', '.join(kinds)})"
        )
    if kind == "depth-pose" and net != "pose" and not depth_net_trained(checkpoint):
        raise InferenceUsageError(
            f"{path}: its depth net was never trained (a pose stage without --init): give "
            "--net pose"
        )
    if (seg_flip_average or seg_flip_vertical) and kind != "seg":
        option = "--seg-flip-average" if seg_flip_average else "--seg-flip-vertical"
        raise InferenceUsageError(f"{path}: {option} is for a seg checkpoint, not a "
                                  f"{kind} one")  # fmt: skip
    if seg_flip_vertical and not seg_flip_average:
        raise InferenceUsageError("--seg-flip-vertical averages the mirror images too: give "
                                  "--seg-flip-average with it")  # fmt: skip
    if kind == "seg":
        state, seg_net = load_seg(path)
        training = training_metadata(path, state)
        exports = [seg_export(seg_net, state["profile"], training, flip_average=seg_flip_average,
                              flip_vertical=seg_flip_vertical)]  # fmt: skip
    else:
        state, depth_net, pose_net = load_depth_pose(path)
        training = training_metadata(path, state)
        rect = state["rectified"]
        exports = [
            depth_export(depth_net, state["profile"], training, K=rect["K"], metric=rect["metric"]),
            pose_export(pose_net, state["profile"], training, stride=state["config"]["stride"]),
        ]
    return [e for e in exports if net is None or e.kind == net]


def depth_export(
    net: DepthNet,
    profile: str,
    training: Mapping[str, Any],
    *,
    K: Sequence[Sequence[float]],
    metric: bool,
) -> NetExport:
    """The depth net `net` of `profile` for the rectified camera `K` (3×3, whose ``fx`` must be
    the net's own `focal_px`; the baseline is the net's); `metric`: whether training fixed the
    scale."""
    if abs(float(K[0][0]) - float(net.focal_px)) > 1e-6 * float(net.focal_px):
        raise InferenceUsageError(
            f"K's fx {K[0][0]} is not the depth net's focal length {float(net.focal_px)} px"
        )
    camera = {
        "K": [[float(v) for v in row] for row in K],
        "focal_px": float(net.focal_px),
        "baseline_mm": float(net.baseline_mm),
        "metric": bool(metric),
        "disparity_range_px": list(net.disparity_range_px),
        "depth_range_mm": list(net.depth_range_mm),
        "eyes": int(net.eyes),
        "frame": "rectified left camera (OpenCV axes: x right, y down, z forward)",
    }
    return NetExport("depth", DepthGraph(net), _metadata(profile, training, camera=camera))


def pose_export(
    net: PoseNet, profile: str, training: Mapping[str, Any], *, stride: int
) -> NetExport:
    """The pose net `net` of `profile`, trained on pairs `stride` frames apart."""
    motion = {
        "convention": MOTION_CONVENTION,
        "stride_frames": int(stride),
        "input_scale": float(net.input_scale),
    }
    return NetExport("pose", PoseGraph(net), _metadata(profile, training, motion=motion))


def seg_export(
    net: nn.Module,
    profile: str,
    training: Mapping[str, Any],
    *,
    flip_average: bool = False,
    flip_vertical: bool = False,
) -> NetExport:
    """The segmentation net `net` (RGB → logits) of `profile`, with the class names and
    colours; `flip_average`: its probabilities averaged over the image and its mirror image
    (a second pass, in one batch; metadata ``flip_average``), `flip_vertical`: over their
    upside-down images too (four passes; metadata ``flip_vertical``)."""
    from hw.classes import class_records

    flips = {"flip_average": flip_average, "flip_vertical": flip_vertical}
    metadata = _metadata(profile, training, classes=class_records(), **flips)
    return NetExport("seg", SegGraph(net, **flips), metadata)


def training_metadata(path: Path, state: Mapping[str, Any]) -> dict[str, Any]:
    """What the models say of their training, with no path of the machine that trained them:
    the checkpoint's file name (``best.pt``, ``checkpoint.pt``), run id, epoch, step, config
    (the files it names, ``encoder_weights`` and ``init``, by their names only) and the
    sessions trained on by name and checksum (`inference.train.run.session_digest`)."""
    config = dict(state["config"])
    for name in ("encoder_weights", "init"):  # files the run read: by their names only
        if config.get(name):
            config[name] = Path(str(config[name])).name
    return {
        "checkpoint": path.name,
        "kind": state["kind"],
        "run_id": state["run_id"],
        "epoch": int(state["epoch"]),
        "step": int(state["step"]),
        "config": config,
        "data": [
            {"name": str(d.get("name") or Path(str(d["path"])).name), "sha256": str(d["sha256"])}
            for d in state["data"]
        ],
    }


def export_nets(
    exports: Sequence[NetExport],
    paths: Mapping[str, Path],
    *,
    opset: int = DEFAULT_OPSET,
    force: bool = False,
    frames: parity.ParityFrames | None = None,
    tolerances: parity.Tolerances = parity.TOLERANCES,
) -> list[Written]:
    """Export, check and write every net of `exports` to ``paths[kind]`` (see module); raises
    before writing anything when an output exists (without `force`) or a net fails parity."""
    if opset < MIN_OPSET:
        raise InferenceUsageError(f"--opset must be >= {MIN_OPSET}, got {opset}")
    for export in exports:
        path = paths[export.kind]
        if path.is_dir():
            raise InferenceUsageError(f"{path}: is a folder")
        if not path.parent.is_dir():
            raise InferenceUsageError(f"{path}: no folder {path.parent}")
        if path.exists() and not force:
            raise InferenceUsageError(f"{path}: exists; --force replaces it")
    frames = parity.synthetic_frames() if frames is None else frames
    ready = [_checked_model(e, paths[e.kind], opset, frames, tolerances) for e in exports]
    for written, data in ready:
        write_bytes_atomic(written.path, data)
    return [written for written, _ in ready]


def export_checkpoint(
    checkpoint: Path,
    out: Path,
    *,
    net: str | None = None,
    opset: int = DEFAULT_OPSET,
    force: bool = False,
    parity_session: Path | None = None,
    seg_flip_average: bool = False,
    seg_flip_vertical: bool = False,
) -> list[Written]:
    """`export_nets` of the checkpoint's nets (all, or `net`) to `output_paths`; parity on
    `parity_session`'s frames (pairs at the run's stride) when given, else on synthetic ones;
    `seg_flip_average`, `seg_flip_vertical`: see `nets_of_checkpoint`."""
    if opset < MIN_OPSET:
        raise InferenceUsageError(f"--opset must be >= {MIN_OPSET}, got {opset}")
    exports = nets_of_checkpoint(checkpoint, net, seg_flip_average=seg_flip_average,
                                 seg_flip_vertical=seg_flip_vertical)  # fmt: skip
    paths = output_paths(out, [e.kind for e in exports])
    if any(p.resolve() == checkpoint.resolve() for p in paths.values()):
        raise InferenceUsageError(f"--out {out}: would replace the checkpoint {checkpoint}")
    frames = None
    if parity_session is not None:
        stride = int(exports[0].metadata["training"]["config"].get("stride", 1))
        frames = parity.session_frames(parity_session, stride=stride)
    return export_nets(exports, paths, opset=opset, force=force, frames=frames)


def to_onnx(export: NetExport, opset: int) -> onnx.ModelProto:
    """The ONNX model of `export.graph` (fixed 256×256, dynamic batch axis), no metadata."""
    eyes = model_eyes(export.kind, export.metadata)
    example = torch.from_numpy(parity.graph_input(export.kind, parity.synthetic_frames(1), eyes))
    inputs = [s.name for s in input_specs(export.kind, export.metadata)]
    outputs = [s.name for s in OUTPUTS[export.kind]]
    buffer = io.BytesIO()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(
                export.graph,
                (example,),
                buffer,
                opset_version=opset,
                dynamo=False,
                input_names=inputs,
                output_names=outputs,
                dynamic_axes={name: {0: BATCH} for name in inputs + outputs},
            )
    except Exception as exc:  # torch raises many types for an op or opset it cannot export
        raise ExportError(
            f"torch cannot export the {export.kind} net at opset {opset}: {exc}"
        ) from exc
    return onnx.load_model_from_string(buffer.getvalue())


def _checked_model(
    export: NetExport,
    path: Path,
    opset: int,
    frames: parity.ParityFrames,
    tolerances: parity.Tolerances,
) -> tuple[Written, bytes]:
    """The model of `export` with its metadata, checked by `onnx.checker` and as the runtime
    checks it, and its parity with torch measured and checked (the figures go into the
    metadata of the bytes returned)."""
    model = to_onnx(export, opset)
    values = {
        "net": export.kind,
        "input": _input(export.kind, export.metadata),
        "outputs": _outputs(export.kind, export.metadata),
        **export.metadata,
    }
    exported: dict[str, Any] = {
        "opset": opset,
        "exporter": "torch.onnx.export (TorchScript), constants folded",
        "versions": _versions(),
    }
    _set_metadata(model, {**values, "export": exported})
    onnx.checker.check_model(model, full_check=True)
    net = net_from_bytes(model.SerializeToString(), str(path), export.kind, threads=1)
    figures = parity.measure(export.kind, export.graph, net.session, frames, net.eyes)
    parity.check(export.kind, figures, tolerances, str(path))
    exported["parity"] = {"frames": frames.source, **figures, "targets": asdict(tolerances)}
    _set_metadata(model, {**values, "export": exported})
    return Written(export.kind, path, figures), model.SerializeToString()


def _set_metadata(model: onnx.ModelProto, values: Mapping[str, Any]) -> None:
    from arthromap import __version__

    del model.metadata_props[:]
    onnx.helper.set_model_props(model, encode_metadata(values))
    model.producer_name, model.producer_version = "arthromap", __version__
    model.doc_string = input_description(values["net"], values)


def _input(kind: str, metadata: Mapping[str, Any]) -> dict[str, Any]:
    spec = input_specs(kind, metadata)[0]
    return {
        "name": spec.name,
        "dtype": spec.dtype,
        "shape": list(spec.shape),
        "range": [0.0, 1.0],
        "colour": "RGB",
        "description": input_description(kind, metadata),
    }


def _outputs(kind: str, metadata: Mapping[str, Any]) -> list[dict[str, Any]]:
    description = output_description(kind, metadata)
    return [
        {"name": s.name, "dtype": s.dtype, "shape": list(s.shape),
         "description": description[s.name]}
        for s in OUTPUTS[kind]
    ]  # fmt: skip


def _metadata(profile: str, training: Mapping[str, Any], **kind_keys: Any) -> dict[str, Any]:
    return {"profile": profile, "training": dict(training), **kind_keys}


def _versions() -> dict[str, str]:
    import onnxruntime

    from inference.train.run import versions

    return {**versions(), "onnx": onnx.__version__, "onnxruntime": onnxruntime.__version__}
