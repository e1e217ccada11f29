"""NDI Aurora: the Combined API (`protocol`, `replies`), the pyserial driver (`tracker`) and a
byte-exact simulator (`sim`)."""

from hw.ndi.errors import (
    NdiConnectionError,
    NdiCrcError,
    NdiDeviceError,
    NdiError,
    NdiProtocolError,
    NdiTimeoutError,
    NdiUsageError,
)
from hw.ndi.sample import ToolSample

__all__ = [
    "NdiConnectionError",
    "NdiCrcError",
    "NdiDeviceError",
    "NdiError",
    "NdiProtocolError",
    "NdiTimeoutError",
    "NdiUsageError",
    "ToolSample",
]
