"""The endoscope package's exceptions: one tree, each message naming the device or file, the
field and the offending value.

As in `hw.ndi.errors`, two kinds of trouble: the *device* misbehaved (`EndoscopeDeviceError`,
`EndoscopeFormatError`, `EndoscopeFrameError` and its `EndoscopeCorruptFrameError`,
`EndoscopeTimeoutError`), or the *caller* misused the API (`EndoscopeUsageError`). Members also
subclass the matching builtin, so a timeout is a `TimeoutError`, a vanished device a
`ConnectionError` and the end of a finite stream an `EOFError`.
"""

from __future__ import annotations


class EndoscopeError(Exception):
    """Base of every error raised by `hw.endoscope`."""


class EndoscopeUsageError(EndoscopeError, ValueError):
    """The caller asked for something the API does not allow (a bad argument, wrong state)."""


class EndoscopeDeviceError(EndoscopeError, OSError):
    """A system call on a capture device failed: `device` is its path, `errno` the code."""

    def __init__(self, device: str, message: str, errno: int | None = None) -> None:
        self.device = device
        super().__init__(f"{device}: {message}")
        # OSError's own `errno` slot, set after the message so that str() stays ours.
        self.errno = errno


class EndoscopeDisconnectedError(EndoscopeDeviceError, ConnectionError):
    """The device went away (ENODEV, unplugged) while it was open or streaming."""


class EndoscopeFormatError(EndoscopeError, ValueError):
    """The device cannot, or did not, give the pixel format, size or rate asked for."""


class EndoscopeFrameError(EndoscopeError, ValueError):
    """A buffer whose content does not decode as the negotiated format (short, corrupt)."""


class EndoscopeCorruptFrameError(EndoscopeFrameError):
    """A payload that does not decode at all (an empty or corrupt MJPG buffer): one bad frame,
    which a stream counts and skips rather than ending."""


class EndoscopeTimeoutError(EndoscopeError, TimeoutError):
    """No frame within the allowed time."""


class EndoscopeEndOfStream(EndoscopeError, EOFError):
    """The source has delivered its last frame (end of a recording or of a finite simulation)."""
