"""The networks of a mapping run: the models folder (``--models``, default the shipped
`models/`) loaded as a `inference.runtime.frame_nets.FrameNets`, the depth model checked
against the session's rectified camera when one is given (`inference.runtime.models.check_rig`:
focal length and baseline within 1 %). The one place that finds a folder's model files:
offline fusion loads its nets with `load_nets`, and a caller with no rig to check against
(the live pipeline's ``--models``) calls ``load_nets(folder, threads=n)``."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from inference.fusion.errors import FusionUsageError

if TYPE_CHECKING:
    from inference.fusion.depth_gate import DepthGate

SHIPPED_MODELS = Path(__file__).resolve().parents[2] / "models"
NET_FILES = ("depth", "seg", "pose")  # FrameNets.load's order; one ``*_<kind>.onnx`` each


def add_refinement_options(parser: Any) -> None:
    """The ``--no-pose-refine`` and ``--no-depth-refine`` options of a command that loads the
    nets with `load_nets` (an `argparse.ArgumentParser`)."""
    parser.add_argument("--no-pose-refine", action="store_true",
                        help="--pose network/hybrid: the pose net's motions as they come, "
                        "without the photometric refinement through the depth")  # fmt: skip
    parser.add_argument("--no-depth-refine", action="store_true",
                        help="--depth network: the depth net's depth as it comes, without the "
                        "stereo refinement around it")  # fmt: skip


def add_depth_gate_options(parser: Any) -> None:
    """The ``--max-depth-mm`` and ``--no-depth-gate`` options of a command that fuses network
    depth (an `argparse.ArgumentParser`); `depth_gate` reads them."""
    from arthromap.cli import number
    from inference.fusion.depth_gate import DEFAULT_MIN_DISPARITY_PX

    parser.add_argument("--max-depth-mm", type=number(float, above=0), metavar="MM",
                        help="--depth network: the farthest depth fused, mm (default: where the "
                        f"disparity falls to {DEFAULT_MIN_DISPARITY_PX:g} px, f·B / "
                        f"{DEFAULT_MIN_DISPARITY_PX:g}: 24.7 mm on the shipped rig); the maps "
                        "are scored within it")  # fmt: skip
    parser.add_argument("--no-depth-gate", action="store_true",
                        help="--depth network: fuse every pixel of the net's depth to the "
                        "volume's range, depth edges and grazing views included")  # fmt: skip


def depth_gate(args: Any) -> DepthGate | None:
    """The `inference.fusion.depth_gate.DepthGate` of the options `add_depth_gate_options`
    added (None with ``--no-depth-gate``)."""
    from inference.fusion.depth_gate import DepthGate

    return None if args.no_depth_gate else DepthGate(max_depth_mm=args.max_depth_mm)


def model_files(folder: str | Path) -> list[Path]:
    """The depth, seg and pose model files of `folder`, one ``*_<kind>.onnx`` each; a
    `FusionUsageError` naming the folder and what it holds otherwise."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FusionUsageError(f"--models {folder}: no such folder")
    paths = []
    for kind in NET_FILES:
        found = sorted(folder.glob(f"*_{kind}.onnx"))
        if len(found) != 1:
            have = ", ".join(p.name for p in found) or "none"
            raise FusionUsageError(f"--models {folder}: needs exactly one *_{kind}.onnx, found "
                                   f"{have}")  # fmt: skip
        paths.append(found[0])
    return paths


def load_nets(folder: str | Path, *, threads: int, K: np.ndarray | None = None,
              baseline_mm: float | None = None, refine_pose: bool = True,
              refine_depth: bool = True) -> Any:  # fmt: skip
    """The `FrameNets` of `folder` (`model_files`); with the rig's rectified `K` (3×3, px) and
    `baseline_mm` (both or neither), the depth model is checked against them. `threads`:
    onnxruntime intra-op threads; `refine_pose`, `refine_depth`: the pose net's motions refined
    photometrically, the depth by stereo (`FrameNets.load`). The runtime's errors (bad model,
    another camera) pass through: they name the file."""
    from inference.runtime.frame_nets import FrameNets

    return FrameNets.load(*model_files(folder), threads=threads, K=K, baseline_mm=baseline_mm,
                          refine_pose=refine_pose, refine_depth=refine_depth)  # fmt: skip
