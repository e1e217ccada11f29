"""The runtime's errors, a branch of `inference.errors.InferenceDataError`: a model file that
cannot be used as it is. Every message names the file."""

from __future__ import annotations

from inference.errors import InferenceDataError


class ModelError(InferenceDataError):
    """The model at `source` (a path, or a label for bytes in memory) is not a usable arthromap
    model: not a file, not ONNX, the wrong net, other tensors, missing or malformed metadata, a
    depth model without metric scale where metric depth is needed."""

    def __init__(self, source: str, problem: str) -> None:
        super().__init__(f"{source}: {problem}")
        self.source = source


class CalibrationMismatchError(ModelError):
    """A depth model made for another rectified camera: its focal length, principal point or
    baseline differs from the rig's by more than the tolerance (its metric depth would be off
    by as much, or its rays point elsewhere)."""
