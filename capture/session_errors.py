"""The errors of recording and reading sessions (a branch of `capture.CaptureError`).

Two kinds, as elsewhere: the *data* is bad (`SessionFormatError`: a manifest, index or image
that does not parse, naming the file, line and field) or the *disk* failed us
(`DiskWriteError`, also an `OSError` with the errno; `RecorderBehindError` when the writers
cannot keep up; `WriterStuckError`, also a `TimeoutError`, when a writer does not finish at
close). Misuse of the API is a `SessionUsageError` (also a `ValueError`); refusing to
overwrite a session is a `SessionExistsError` (also a `FileExistsError`).

Not an error: `RecordingStopped` (a `KeyboardInterrupt`) is how a stop signal that cannot wait
for the recording loop interrupts it; `stop_signal` names the signal behind any interrupt.
"""

from __future__ import annotations

from capture.errors import CaptureError


class SessionError(CaptureError):
    """Base of the session recorder's and reader's errors."""


class SessionUsageError(SessionError, ValueError):
    """The caller used the recorder or reader wrongly (bad argument, wrong state)."""


class SessionExistsError(SessionError, FileExistsError):
    """The output folder already holds something: a recording never overwrites."""


class SessionFormatError(SessionError, ValueError):
    """A session file is missing, unreadable or malformed (the message names file and field)."""


class DiskWriteError(SessionError, OSError):
    """Writing the session failed (disk full, I/O error, read-only folder): the recording
    stops; what was written is kept."""

    def __init__(self, message: str, errno: int | None = None) -> None:
        super().__init__(message)
        self.errno = errno


class RecorderBehindError(SessionError):
    """The writers could not keep up: the frame queue stayed full past the allowed wait.
    Nothing was dropped silently: this frame was refused, and the owner must stop or slow."""


class WriterStuckError(SessionError, TimeoutError):
    """A writer thread did not finish within `RecorderConfig.close_timeout_s` of `close()` (a
    hung disk, or a bug): the message names the thread. The session is marked interrupted, and
    its files stay open until that thread ends, never closed under it."""


class RecordingStopped(KeyboardInterrupt):
    """A stop signal interrupted the recording at once (`capture.rig_record.StopSignals`: the
    second SIGINT or SIGTERM); `signal` is its name. A `KeyboardInterrupt`, so that whatever
    ends on Ctrl-C (the recorder's ``with`` closes the session) ends on it too."""

    def __init__(self, signal: str) -> None:
        super().__init__(signal)
        self.signal = signal


def stop_signal(interrupt: KeyboardInterrupt) -> str:
    """The name of the signal behind `interrupt`: a `RecordingStopped`'s, else SIGINT (the one
    for which Python raises `KeyboardInterrupt`)."""
    return interrupt.signal if isinstance(interrupt, RecordingStopped) else "SIGINT"
