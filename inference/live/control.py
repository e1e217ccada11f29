"""How a live run is told to finish (`RunControl`): `stop` (the user, the end of `seconds`, or
a failure) ends the input; `fail` records what went wrong, from any thread, and stops too.
The first failure is the run's error; later ones (a stage that fails while another is closing)
are kept beside it."""

from __future__ import annotations

import threading


class RunControl:
    """See the module docstring."""

    def __init__(self) -> None:
        self.stopping = threading.Event()
        self._lock = threading.Lock()
        self._failures: list[BaseException] = []

    def stop(self) -> None:
        self.stopping.set()

    def fail(self, error: BaseException) -> None:
        with self._lock:
            self._failures.append(error)
        self.stopping.set()

    @property
    def failures(self) -> list[BaseException]:
        with self._lock:
            return list(self._failures)
