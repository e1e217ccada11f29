"""What the training configs share: a dict form for JSON and checkpoints, read back strictly."""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

from inference.errors import InferenceUsageError

C = TypeVar("C", bound="DictConfig")

SCHEDULES = ("step", "cosine")
"""Learning-rate schedules: ``step`` (×0.1 every ``lr_step_epochs``, the paper's) and
``cosine`` (linear warm-up over ``warmup_steps``, then a cosine decay to 0 at the last step)."""
DEVICES = ("auto", "cpu", "cuda")
"""Where a run trains: ``auto`` is CUDA when torch sees a GPU, else the CPU."""


class DictConfig:
    """Mixin for frozen config dataclasses: `as_dict` (tuples as lists) and `from_dict`
    (unknown keys refused, lists back to tuples, the fields' own checks in ``__post_init__``)."""

    def as_dict(self) -> dict[str, Any]:
        return {
            k: list(v) if isinstance(v, tuple) else v
            for k, v in dataclasses.asdict(self).items()  # type: ignore[call-overload]
        }

    @classmethod
    def from_dict(cls: type[C], values: dict[str, Any]) -> C:
        known = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        unknown = sorted(set(values) - known)
        if unknown:
            raise InferenceUsageError(
                f"unknown {cls.__name__} keys {unknown}; known: {sorted(known)}"
            )
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})
