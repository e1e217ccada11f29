"""The NDI package's exceptions: one tree, each carrying the data a caller needs.

Two kinds of trouble, as in h11: the *device* misbehaved or refused (`NdiDeviceError`,
`NdiProtocolError`, `NdiTimeoutError`, `NdiConnectionError`), or the *caller* misused the API
(`NdiUsageError`). Members also subclass the matching builtin, so a timeout is a `TimeoutError`
and a connection problem an `ConnectionError`.
"""

from __future__ import annotations

# Meanings of the device's ERRORxx codes (Aurora API guide, "Error codes").
ERROR_MEANINGS: dict[int, str] = {
    0x01: "invalid command",
    0x02: "command too long",
    0x03: "command too short",
    0x04: "invalid CRC calculated for command",
    0x05: "time-out on command execution",
    0x06: "unable to set up new communication parameters",
    0x07: "incorrect number of parameters",
    0x08: "invalid port handle selected",
    0x09: "invalid mode selected",
    0x0A: "invalid LED selected",
    0x0B: "invalid LED state selected",
    0x0C: "command is invalid while in the current operating mode",
    0x0D: "no tool is assigned to the selected port handle",
    0x0E: "selected port handle not initialised",
    0x0F: "selected port handle not enabled",
    0x10: "system not initialised",
    0x11: "unable to stop tracking",
    0x12: "unable to start tracking",
    0x13: "unable to initialise the port handle (no tool definition: load one with PVWR)",
    0x14: "invalid field generator characterisation parameters",
    0x15: "unable to initialise the system",
    0x1A: "internal system error",
    0x23: "parameter out of range",
    0x2A: "heap full",
    0x2B: "port handle not allocated",
    0x2C: "port handle has become unoccupied",
    0x2D: "all port handles have been allocated",
    0x33: "feature not available",
    0x34: "user parameter does not exist",
    0x42: "device not present",
    0xC5: "8 data bits are needed for BX replies",
}


def error_meaning(code: int) -> str:
    """The guide's meaning of an ERRORxx code, or 'unknown error' for codes it does not list."""
    return ERROR_MEANINGS.get(code, "unknown error")


class NdiError(Exception):
    """Base of every error raised by `hw.ndi`."""


class NdiUsageError(NdiError, ValueError):
    """The caller asked for something the API does not allow (a bad argument, wrong state)."""


class NdiProtocolError(NdiError):
    """Bytes from the device that do not form the reply expected (bad CRC, malformed fields)."""


class NdiCrcError(NdiProtocolError):
    """A reply whose CRC16 does not match its content."""


class NdiDeviceError(NdiError):
    """The device answered `ERRORxx`: `code` is the number, `meaning` the guide's text."""

    def __init__(self, code: int, command: str = "") -> None:
        self.code = code
        self.meaning = error_meaning(code)
        self.command = command
        where = f" to {command}" if command else ""
        super().__init__(f"ERROR{code:02X}{where}: {self.meaning}")


class NdiTimeoutError(NdiError, TimeoutError):
    """No complete reply within the allowed time."""


class NdiConnectionError(NdiError, ConnectionError):
    """The port cannot be opened, nothing answers on it, it is not an NDI tracker, or it went
    away."""
