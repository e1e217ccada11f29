"""The live pipeline's errors, a branch of `inference.errors.InferenceError`: misuse
(`LiveUsageError`, also a `ValueError`), an output folder that holds something
(`LiveOutputExistsError`, also a `FileExistsError`) and a device that stopped delivering
(`DeviceStalledError`). Messages name the device, file or option and the value."""

from __future__ import annotations

from inference.errors import InferenceError


class LiveError(InferenceError):
    """Base of the live pipeline's errors."""


class LiveUsageError(LiveError, ValueError):
    """An option or input that cannot be used as given."""


class LiveOutputExistsError(LiveError, FileExistsError):
    """The output folder is not empty and ``--force`` was not given."""


class DeviceStalledError(LiveError):
    """A device delivered nothing for longer than the stall bound (stalled or unplugged)."""
