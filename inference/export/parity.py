"""Parity of an exported graph with the torch net it came from, on the same frames.

The frames are either rectified images of a recorded session (left pairs `stride` frames
apart, the pose net's training stride, and the right image at t) or synthetic ones: smooth
random colour fields (bilinear over a 6×6 grid of colours, with a dark corner that the spectral
front end masks), the frame at t+1 the one at t shifted by a few pixels, the right one at t
shifted 8 pixels left (a disparity). All frames go through both in one batch (the graph's
dynamic batch axis is exercised), as float32 from the uint8 images exactly as the runtime makes
them (`inference.runtime.inputs`).

Figures per kind (all maxima over every pixel or number of the batch):

- depth: ``depth_mm_max_abs`` (mm), ``disparity_max_abs``;
- pose: ``pose_max_abs`` (rad and mm), ``T_max_abs``;
- seg: ``label_agreement`` (fraction of pixels with the same class), ``probs_max_abs``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch
import torch.nn.functional as F
from torch import nn

from inference.errors import InferenceDataError
from inference.export.errors import ParityError
from inference.runtime.contract import OUTPUTS, SIZE
from inference.runtime.inputs import image_batch, pair_batch

DEFAULT_FRAMES = 4


@dataclass(frozen=True)
class Tolerances:
    """The largest differences an export accepts (the smallest label agreement)."""

    depth_mm: float = 0.01
    pose: float = 1e-4
    label_agreement: float = 0.999


TOLERANCES = Tolerances()  # the targets: depth 0.01 mm, pose 1e-4, labels 99.9 %


@dataclass(frozen=True, eq=False)
class ParityFrames:
    """RGB uint8 (n, 256, 256, 3) left frames at t and at t+1, the right frames at t, and
    where they came from."""

    frames_t: np.ndarray
    frames_t1: np.ndarray
    right_t: np.ndarray
    source: str


def synthetic_frames(count: int = DEFAULT_FRAMES, seed: int = 0) -> ParityFrames:
    """`count` smooth random frames and their shifted successors (see module)."""
    generator = torch.Generator().manual_seed(seed)
    grid = 0.05 + 0.9 * torch.rand(count, 3, 6, 6, generator=generator)
    images = F.interpolate(grid, size=(SIZE, SIZE), mode="bilinear", align_corners=False)
    images[:, :, :40, :40] *= 0.02
    frames = (images.permute(0, 2, 3, 1).numpy() * 255).round().astype(np.uint8)
    shifted = np.roll(frames, shift=(3, -2), axis=(1, 2))
    right = np.roll(frames, shift=-8, axis=2)
    return ParityFrames(frames, shifted, right, f"synthetic (seed {seed})")


def session_frames(path: Path, count: int = DEFAULT_FRAMES, stride: int = 1) -> ParityFrames:
    """`count` pairs `stride` frames apart, evenly spread over the recorded session `path`,
    rectified to 256×256 (RGB); their `source` names the session by its name and checksum
    (`inference.train.run.session_digest`), not by its path."""
    from capture.dataset import StereoPairDataset
    from capture.errors import CaptureError
    from inference.train.run import session_digest

    try:
        pairs = StereoPairDataset([path], stride=stride)
        if len(pairs) == 0:
            raise InferenceDataError(f"{path}: no frame pairs {stride} apart with poses")
        picks = np.unique(np.linspace(0, len(pairs) - 1, count).round().astype(int))
        samples = [pairs[int(i)] for i in picks]
    except CaptureError as exc:
        raise InferenceDataError(f"{path}: cannot read parity frames ({exc})") from exc
    digest = session_digest(Path(path))
    return ParityFrames(
        np.stack([s.left_t[..., ::-1] for s in samples]),
        np.stack([s.left_t1[..., ::-1] for s in samples]),
        np.stack([s.right_t[..., ::-1] for s in samples]),
        f"session {digest['name']} (sha256 {digest['sha256']}, frames "
        f"{', '.join(str(s.index_t) for s in samples)}, stride {stride})",
    )


def graph_input(kind: str, frames: ParityFrames, eyes: int = 1) -> np.ndarray:
    """The graph input of `kind` (taking `eyes` camera eyes) for `frames`: the left images at
    t; for pose both frames stacked, for a stereo depth graph the left and right at t."""
    images_t = image_batch(frames.frames_t)
    if kind == "pose":
        return pair_batch(images_t, image_batch(frames.frames_t1))
    if eyes == 2:
        return pair_batch(images_t, image_batch(frames.right_t))
    return images_t


def measure(
    kind: str,
    graph: nn.Module,
    session: ort.InferenceSession,
    frames: ParityFrames,
    eyes: int = 1,
) -> dict[str, float]:
    """The parity figures of `kind` (see module) of `session` against `graph`."""
    x = graph_input(kind, frames, eyes)
    with torch.no_grad():
        expected = [t.numpy() for t in graph(torch.from_numpy(x))]
    names = [spec.name for spec in OUTPUTS[kind]]
    got = session.run(names, {session.get_inputs()[0].name: x})
    diff = {
        name: float(np.abs(g.astype(np.float64) - e.astype(np.float64)).max())
        for name, g, e in zip(names, got, expected, strict=True)
    }
    if kind == "depth":
        return {"depth_mm_max_abs": diff["depth_mm"], "disparity_max_abs": diff["disparity"]}
    if kind == "pose":
        return {"pose_max_abs": diff["pose"], "T_max_abs": diff["T"]}
    agreement = float((got[1] == expected[1]).mean())
    return {"label_agreement": agreement, "probs_max_abs": diff["probs"]}


def check(kind: str, figures: dict[str, float], tolerances: Tolerances, where: str) -> None:
    """Raise `ParityError` (naming `where`) when `figures` of `kind` miss `tolerances`."""
    if kind == "depth":
        ok = figures["depth_mm_max_abs"] <= tolerances.depth_mm
        wanted = f"depth within {tolerances.depth_mm} mm"
    elif kind == "pose":
        ok = max(figures["pose_max_abs"], figures["T_max_abs"]) <= tolerances.pose
        wanted = f"pose and T within {tolerances.pose}"
    else:
        ok = figures["label_agreement"] >= tolerances.label_agreement
        wanted = f"labels equal on >= {tolerances.label_agreement:.2%} of pixels"
    if not ok:
        shown = ", ".join(f"{k} {v:.3g}" for k, v in figures.items())
        raise ParityError(
            f"{where}: the ONNX {kind} graph does not match torch ({shown}; wanted {wanted}); "
            "nothing written",
            figures,
        )
