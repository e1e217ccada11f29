"""The errors of fusion and mapping: misuse of the API or bad input data (`FusionUsageError`,
also a `ValueError`, naming the argument or field and its value), a malformed map file
(`FusionFormatError`, naming the file and field) and refusing to write into an output folder
that holds something (`FusionOutputExistsError`, also a `FileExistsError`)."""

from __future__ import annotations

from inference.errors import InferenceError


class FusionError(InferenceError):
    """Base of the fusion package's errors."""


class FusionUsageError(FusionError, ValueError):
    """An argument or an input array is wrong (shape, dtype, range); the message names it."""


class FusionOutputExistsError(FusionError, FileExistsError):
    """The output folder is not empty and ``--force`` was not given."""


class FusionFormatError(FusionError, ValueError):
    """A map file (PLY) is malformed or not in our format; the message names file and field."""
