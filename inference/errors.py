"""The inference package's errors: one base, so that a command can catch them at its edge.

`InferenceUsageError`: the caller asked for something that cannot be done (bad option, empty
split, a checkpoint of another profile). `InferenceDataError`: a file or session does not hold
what the work needs (no poses for supervised training, no ground truth, a corrupt checkpoint).
`TrainingDivergedError`: a training run whose losses stopped being finite. Messages name the
file, field and value.
"""

from __future__ import annotations


class InferenceError(Exception):
    """Base of every error raised on purpose by `inference`."""


class InferenceUsageError(InferenceError, ValueError):
    """A request that cannot be honoured as given."""


class InferenceDataError(InferenceError):
    """Input data (a session, a checkpoint, a weights file) that does not hold what is needed."""


class TrainingDivergedError(InferenceError):
    """A training run stopped because its loss was not finite on too many steps."""


_UNPICKLER = "WeightsUnpickler error:"  # where torch's weights-only refusal says what it met


def torch_load_reason(error: BaseException) -> str:
    """Why ``torch.load`` refused a file, in one line: its weights-only refusal is a paragraph
    in which "WeightsUnpickler error: ..." says what it met; other errors keep their first
    line."""
    text = str(error)
    start = text.find(_UNPICKLER)
    if start >= 0:  # the reason may follow on a line of its own
        said = [line.strip() for line in text[start + len(_UNPICKLER) :].splitlines()]
        return " ".join([_UNPICKLER, *[line for line in said if line][:1]])
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return lines[0] if lines else type(error).__name__
