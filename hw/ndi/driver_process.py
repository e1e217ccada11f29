"""The tracker driver in a process of its own, so that nothing else in the program can make it
late.

The Aurora answers each poll with its latest frame: a poll more than half a frame period late
loses a frame for good. In one process with a busy pipeline (networks, fusion, a renderer) the
driver's reader thread waits for the interpreter lock and for a core, and frames are lost.
`TrackerProcess` runs the real `hw.ndi.tracker.Tracker` in a child ``python -m
hw.ndi.driver_process FD`` (a fresh interpreter that imports only the driver and pyserial),
raised in scheduling priority where the system allows it (`raise_priority`: the real-time
round-robin class, or a negative nice value; both need root or CAP_SYS_NICE, otherwise it runs
at the normal priority; `priority` says which), and gives
the parent the surface of a `Tracker` the recording and live loops use: `connect`, `start`,
`get`, `close`, `tools`, `stats`.

Wire: a socket pair wrapped in a `multiprocessing.connection.Connection`. The parent sends
the port and the `TrackerConfig` first (at `connect`; `spawn` may start the child earlier, to
wait for them), then ``("start",)`` and ``("close",)``; the child sends ``("connected", tools,
firmware, priority)`` once the device is configured, batches ``("samples", [ToolSample...],
stats)`` as samples arrive (at most every `BATCH_S`), ``("error", kind, message)`` when the
driver gives up, and ``("closed", stats)`` at the end. A receiver thread in the parent puts
the samples on a local queue in arrival order; `ToolSample.t_ns` is the child's
`time.monotonic_ns()` at receipt, which is the same system-wide clock as the parent's.

No orphans: the child closes the device and exits when the socket reaches end-of-file (the
parent died, even by SIGKILL); it runs in its own session and ignores SIGINT, so that Ctrl-C
reaches only the parent, which then closes it in order.
"""

from __future__ import annotations

import contextlib
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from multiprocessing.connection import Connection
from typing import Any

from hw.ndi.child import reap, spawn_child
from hw.ndi.errors import NdiConnectionError, NdiError, NdiTimeoutError, NdiUsageError
from hw.ndi.sample import ToolSample
from hw.ndi.tracker import ToolDescription, Tracker, TrackerConfig, TrackerStats

BATCH_S = 0.005  # the child forwards what it has at least this often
RT_PRIORITY = 10  # SCHED_RR priority (1-99) where allowed: above every normal process
NICE = -10  # else this nice value where allowed (lower is more urgent)
CONNECT_TIMEOUT_S = 60.0  # a reset after a serial break takes up to ~15 s, then the flow
CLOSE_TIMEOUT_S = 10.0


def main(argv: list[str] | None = None) -> int:
    """The child: ``python -m hw.ndi.driver_process FD`` with FD its control socket; the port
    and the `TrackerConfig` come as the first message."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    (fd,) = sys.argv[1:] if argv is None else argv
    conn = Connection(int(fd))
    try:
        port, config = conn.recv()
    except EOFError:
        return 0
    priority = raise_priority()
    tracker = Tracker(port, config)
    try:
        try:
            tracker.connect()
        except NdiError as error:
            conn.send(("error", type(error).__name__, str(error)))
            return 1
        conn.send(("connected", tracker.tools, tracker.firmware, priority))
        if _wait_for(conn, "start"):
            tracker.start()
            _forward(conn, tracker)
    except (EOFError, BrokenPipeError, ConnectionResetError):
        return 0  # the parent is gone: close the device and leave quietly
    finally:
        tracker.close()
    with contextlib.suppress(OSError):
        conn.send(("closed", tracker.stats))
    return 0


def raise_priority(pid: int = 0) -> str:
    """Give every thread of process `pid` (0: this one; threads started later inherit it) the
    scheduling it needs to poll on time: the real-time round-robin class where allowed (root
    or CAP_SYS_NICE; the driver sleeps between polls, so it takes a few percent of a core),
    else a raised nice value, else nothing; what was done, in words."""
    threads = _threads(pid or os.getpid())
    try:
        for tid in threads:
            os.sched_setscheduler(tid, os.SCHED_RR, os.sched_param(RT_PRIORITY))
        return f"real-time (SCHED_RR {RT_PRIORITY})"
    except (OSError, AttributeError):
        pass
    try:
        for tid in threads:
            os.setpriority(os.PRIO_PROCESS, tid, NICE)
    except OSError as error:
        return f"normal (nice {os.getpriority(os.PRIO_PROCESS, pid)}: {error.strerror})"
    return f"raised (nice {NICE})"


def _threads(pid: int) -> list[int]:
    """The thread ids of process `pid` (Linux: /proc/PID/task), or just `pid`."""
    try:
        return [int(tid) for tid in os.listdir(f"/proc/{pid}/task")]
    except OSError:
        return [pid]


def _wait_for(conn: Connection, wanted: str) -> bool:
    """True when the parent sent `wanted`, False when it sent close."""
    while True:
        (name,) = conn.recv()
        if name == wanted:
            return True
        if name == "close":
            return False


def _forward(conn: Connection, tracker: Tracker) -> None:
    """Send samples in batches until the parent says close; a driver failure is sent once."""
    batch: list[ToolSample] = []
    last_send = time.monotonic()
    while not conn.poll(0):
        try:
            sample = tracker.get(timeout=BATCH_S)
        except NdiError as error:
            conn.send(("samples", batch, tracker.stats))
            conn.send(("error", type(error).__name__, str(error)))
            _wait_for(conn, "close")
            return
        if sample is not None:
            batch.append(sample)
        if batch and time.monotonic() - last_send >= BATCH_S:
            conn.send(("samples", batch, tracker.stats))
            batch, last_send = [], time.monotonic()
    conn.send(("samples", batch, tracker.stats))
    _wait_for(conn, "close")


_ERRORS: dict[str, type[NdiError]] = {
    cls.__name__: cls for cls in (NdiConnectionError, NdiTimeoutError, NdiUsageError)
}


class TrackerProcess:
    """A `Tracker` on `port` running in a child process; see the module docstring. No I/O
    until `connect()`; use it as a context manager to connect, start and always close."""

    def __init__(self, port: str, config: TrackerConfig | None = None) -> None:
        self.port = port
        self.config = config or TrackerConfig()
        self.tools: tuple[ToolDescription, ...] = ()
        self.firmware: tuple[str, ...] = ()
        self.priority = ""
        self.state = "closed"
        self._stats = TrackerStats()
        self._process: subprocess.Popen[bytes] | None = None
        self._conn: Connection | None = None
        self._queue: queue.Queue[ToolSample] = queue.Queue()
        self._receiver: threading.Thread | None = None
        self._failure: NdiError | None = None
        self._closed = threading.Event()
        self._send_lock = threading.Lock()

    @property
    def stats(self) -> TrackerStats:
        """The driver's counters, as of the child's latest batch."""
        return self._stats

    @property
    def pid(self) -> int | None:
        return None if self._process is None else self._process.pid

    def spawn(self) -> None:
        """Start the child now (a fresh interpreter importing the driver: a third of a second
        idle, seconds on a loaded machine), so that `connect()` later runs the device's flow
        alone: a simulated Aurora powered up after this sees its driver connect at once.
        `port` may be set until `connect()`. Idempotent; `close()` ends an unconnected child."""
        if self._process is None:
            self._process, self._conn = spawn_child("hw.ndi.driver_process")
            self.state = "spawned"

    def connect(self) -> None:
        """Start the child (unless `spawn` did) and connect the device (the whole
        `Tracker.connect` flow)."""
        if self.state not in ("closed", "spawned"):
            raise NdiUsageError(f"{self.port}: the tracker process is already started")
        self.spawn()
        assert self._conn is not None
        try:
            self._conn.send((self.port, self.config))
            message = self._receive(CONNECT_TIMEOUT_S, "connect")
            if message[0] == "error":
                raise _ERRORS.get(message[1], NdiConnectionError)(message[2])
            _, self.tools, self.firmware, self.priority = message
        except BaseException:
            self.close()
            raise
        self.state = "connected"

    def start(self) -> None:
        """Start tracking; samples then arrive through `get`."""
        if self.state != "connected":
            raise NdiUsageError(f"{self.port}: start() on a tracker that is {self.state}")
        self._send(("start",))
        self._receiver = threading.Thread(target=self._receive_loop, name="tracker-process",
                                          daemon=True)  # fmt: skip
        self._receiver.start()
        self.state = "tracking"

    def get(self, timeout: float | None = None) -> ToolSample | None:
        """The next sample, or None after `timeout` s; raises the driver's failure once every
        sample before it has been taken."""
        try:
            return self._queue.get(timeout=timeout) if timeout != 0 else self._queue.get_nowait()
        except queue.Empty:
            if self._failure is not None:
                raise self._failure from None
            return None

    def close(self) -> None:
        """Stop tracking, close the device (COMM back to 9600) and end the child; idempotent."""
        if self._process is None:
            return
        process, conn = self._process, self._conn
        assert conn is not None
        if self.state == "spawned":  # it waits for its port: end-of-file ends it
            conn.close()
        else:
            with contextlib.suppress(OSError):
                self._send(("close",))
            if self._receiver is not None:
                self._closed.wait(CLOSE_TIMEOUT_S)
                self._receiver.join(CLOSE_TIMEOUT_S)
            else:
                with contextlib.suppress(OSError, EOFError):
                    while conn.poll(CLOSE_TIMEOUT_S) and conn.recv()[0] != "closed":
                        pass
        reap(process, CLOSE_TIMEOUT_S)
        conn.close()
        self._process, self.state = None, "closed"

    def __enter__(self) -> TrackerProcess:
        self.connect()
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------------- internals

    def _send(self, message: tuple[Any, ...]) -> None:
        assert self._conn is not None
        with self._send_lock:
            self._conn.send(message)

    def _receive(self, timeout_s: float, request: str) -> tuple[Any, ...]:
        assert self._conn is not None and self._process is not None
        if not self._conn.poll(timeout_s):
            raise NdiTimeoutError(f"{self.port}: the tracker process did not {request} within "
                                  f"{timeout_s} s")  # fmt: skip
        try:
            return self._conn.recv()
        except EOFError as error:
            code = self._process.poll()
            raise NdiConnectionError(f"{self.port}: the tracker process died (exit code {code}) "
                                     f"during {request}") from error  # fmt: skip

    def _receive_loop(self) -> None:
        assert self._conn is not None
        try:
            while True:
                message = self._conn.recv()
                if message[0] == "samples":
                    for sample in message[1]:
                        self._queue.put(sample)
                    self._stats = message[2]
                elif message[0] == "error":
                    self._failure = _ERRORS.get(message[1], NdiConnectionError)(message[2])
                elif message[0] == "closed":
                    self._stats = message[1]
                    return
        except (EOFError, OSError):
            if self._failure is None and not self._closed.is_set():
                code = None if self._process is None else self._process.poll()
                self._failure = NdiConnectionError(
                    f"{self.port}: the tracker process ended unexpectedly (exit code {code})"
                )
        finally:
            self._closed.set()


if __name__ == "__main__":
    raise SystemExit(main())
