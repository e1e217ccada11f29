"""The export's errors, a branch of `inference.errors.InferenceError`.

A bad checkpoint or option is the usual `InferenceDataError` / `InferenceUsageError`; what is
the export's own is a graph that does not reproduce the torch net (`ParityError`).
"""

from __future__ import annotations

from collections.abc import Mapping

from inference.errors import InferenceError


class ExportError(InferenceError):
    """Base of the errors that only an export raises."""


class ParityError(ExportError):
    """The ONNX graph's outputs differ from the torch net's by more than the tolerance; carries
    the measured `figures` (name → value). Nothing is written when it is raised."""

    def __init__(self, message: str, figures: Mapping[str, float]) -> None:
        super().__init__(message)
        self.figures = dict(figures)
