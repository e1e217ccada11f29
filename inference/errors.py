"""The inference package's errors: one base, so that a command can catch them at its edge.

`InferenceUsageError`: the caller asked for something that cannot be done (bad option, empty
split, a checkpoint of another profile). `InferenceDataError`: a file or session does not hold
what the work needs (no poses for supervised training, no ground truth, a corrupt checkpoint).
Messages name the file, field and value.
"""

from __future__ import annotations


class InferenceError(Exception):
    """Base of every error raised on purpose by `inference`."""


class InferenceUsageError(InferenceError, ValueError):
    """A request that cannot be honoured as given."""


class InferenceDataError(InferenceError):
    """Input data (a session, a checkpoint, a weights file) that does not hold what is needed."""
