"""The live outputs' errors, a branch of `inference.errors.InferenceError`: an option that
cannot be used as given (`OutputUsageError`, also a `ValueError`: a bad ``[HOST:]PORT``, a
recording that exists without ``--force``), an address that cannot be listened on
(`OutputAddressError`, also an `OSError`), the viewer's SDK missing
(`ViewerUnavailableError`, also an `ImportError`) and an output that failed while it ran
(`OutputFailedError`). Messages name the option, address or file and the value.

The OpenIGTLink transport below (`hw.igtl`) has a tree of its own (`hw.igtl.errors`); the
outputs raise its errors as these, chained to them (``raise ... from``), so that a caller
catches one hierarchy: this one."""

from __future__ import annotations

from inference.errors import InferenceError


class OutputError(InferenceError):
    """Base of the live outputs' errors."""


class OutputUsageError(OutputError, ValueError):
    """An option of an output that cannot be used as given."""


class OutputAddressError(OutputError, OSError):
    """The address of a listener is in use or cannot be bound."""


class ViewerUnavailableError(OutputError, ImportError):
    """The viewer needs the rerun SDK, an optional extra that is not installed."""


class OutputFailedError(OutputError):
    """An output's own thread failed while the run went on; raised by its `close()`."""
