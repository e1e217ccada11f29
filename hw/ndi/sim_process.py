"""The simulated Aurora in a process of its own, as a real device runs on its own firmware.

In one Python process the simulator's service thread, the driver's reader thread and anything
else holding the GIL (a ray caster) starve each other, and the simulated device misses frames
no real Aurora would miss. `AuroraProcess` runs `hw.ndi.sim.SimulatedAurora` in a child
``python -m hw.ndi.sim_process FD`` (a fresh interpreter, so unlike ``multiprocessing``'s
spawn it never re-imports the parent's main script) and talks to it over a socket pair wrapped
in a `multiprocessing.connection.Connection` (pickled requests and replies). It gives the
parent the same surface the rig uses: `path` / `url` / `control_path` to open, `truth` for
scoring, the device events (`inject`, `stall`, `unplug`, `replug`, `reset`, `serial_break`)
forwarded to the child, and `stats`.

Same measurements. The child gets the `ModelConfig` (pickled: tools and their motions are
plain dataclasses), the faults, the seed and the power-up time `start_ns`; the device clock is
`time.monotonic_ns` on both sides (system-wide on Linux), so the child measures frame k at
``start_ns + k·period`` exactly as an in-process simulator would. The parent keeps its own
`AuroraModel` of the same config and `start_ns` and answers `truth` itself: `AuroraModel.truth`
is a pure function of config, seed and the frame counter's timebase, and the parent copies that
timebase (power-ups, counter origin and start, period) from the child first, so a reset in the
child (a serial break) is accounted for.

Lifecycle: constructing does no I/O; `start()` spawns the child and waits for its pty path;
`stop()` asks it to stop, then terminates and finally kills it (idempotent). No orphans: the
child exits when its control socket reaches end-of-file (the parent died, even by SIGKILL), a
finaliser stops it when the parent object is collected or the interpreter exits, and the child
runs in its own session and ignores SIGINT, so that Ctrl-C reaches only the parent, which then
closes the driver cleanly while the device is still there.
"""

from __future__ import annotations

import contextlib
import signal
import subprocess
import sys
import threading
import time
import weakref
from multiprocessing.connection import Connection
from typing import Any

from hw.ndi.child import reap, spawn_child
from hw.ndi.errors import NdiError
from hw.ndi.sim import FaultRates, SimulatedAurora
from hw.ndi.sim_model import AuroraModel, FrameTruth, ModelConfig

START_TIMEOUT_S = 30.0  # the child imports numpy and scipy: seconds on a loaded machine
REPLY_TIMEOUT_S = 15.0
FORWARDED = ("inject", "stall", "unplug", "replug", "reset", "serial_break")


class AuroraProcessError(NdiError, RuntimeError):
    """The simulator process did not start, did not answer, or died."""


def main(argv: list[str] | None = None) -> int:
    """The child's entry point: ``python -m hw.ndi.sim_process FD``, FD its control socket."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle

    def on_term(signum: int, frame: object) -> None:
        raise SystemExit(0)

    signal.signal(signal.SIGTERM, on_term)  # so that `finally` removes the device path
    (fd,) = sys.argv[1:] if argv is None else argv
    conn = Connection(int(fd))
    try:
        conn.send(("booted", None))  # imports done: the parent may fix the power-up time now
        name, args = conn.recv()
    except (EOFError, ConnectionError):  # the parent is gone (a reset or broken socket if killed)
        return 0
    if name != "serve":
        raise SystemExit(f"hw.ndi.sim_process: expected 'serve' first, got {name!r}")
    _serve(conn, *args)
    return 0


def _serve(conn: Connection, config: ModelConfig, faults: FaultRates, seed: int,
           start_ns: int) -> None:  # fmt: skip
    """Serve the device until told to stop or until the parent goes away."""
    aurora = SimulatedAurora(config, faults, seed=seed, start_ns=start_ns)
    try:
        aurora.start()
        conn.send(("ready", (aurora.path, aurora.control_path)))
        while True:
            name, args = conn.recv()
            if name == "stop":
                return
            try:
                reply = ("ok", _answer(aurora, name, args))
            except Exception as error:  # the caller's mistake, raised on its side
                reply = ("error", error)
            conn.send(reply)
    except (EOFError, ConnectionError):
        # The parent is gone: end of file, or a reset socket when it died with a reply unread.
        return
    finally:
        aurora.stop()


def _answer(aurora: SimulatedAurora, name: str, args: tuple[Any, ...]) -> Any:
    if name == "timebase":
        return _timebase(aurora.model)
    if name == "stats":
        return dict(aurora.stats)
    if name in FORWARDED:
        return getattr(aurora, name)(*args)
    raise ValueError(f"AuroraProcess: unknown request {name!r}")


def _timebase(model: AuroraModel) -> tuple[list[int], int, int, int]:
    """The state `AuroraModel.truth` depends on beyond config and seed."""
    return list(model.boots), model.frame_origin_ns, model.frame_start, model.period_ns


def _shutdown(process: subprocess.Popen[bytes], conn: Connection, timeout_s: float = 5.0) -> None:
    """Stop the child: ask, then SIGTERM, then SIGKILL; reap it. Safe to call twice."""
    if process.poll() is None:
        with contextlib.suppress(OSError, ValueError):
            conn.send(("stop", ()))
        reap(process, timeout_s)
    conn.close()


class AuroraProcess:
    """`SimulatedAurora` in a child process; see the module docstring. The arguments are those
    of `SimulatedAurora`, except that the clock is always `time.monotonic_ns`; `start_ns`
    None powers the device up once the child has booted (its interpreter takes a while to
    start), and `start_ns` then says when."""

    def __init__(
        self,
        config: ModelConfig | None = None,
        faults: FaultRates | None = None,
        *,
        seed: int = 0,
        start_ns: int | None = None,
    ) -> None:
        self.config = config or ModelConfig()
        self.faults = faults or FaultRates()
        self.seed = seed
        self.start_ns = None if start_ns is None else int(start_ns)
        self._model: AuroraModel | None = None  # the parent's copy, for truth
        self._process: subprocess.Popen[bytes] | None = None
        self._conn: Connection | None = None
        self._paths: tuple[str, str] | None = None
        self._finalizer: weakref.finalize | None = None
        self._lock = threading.Lock()  # one request and its reply at a time

    # ------------------------------------------------------------------------- lifecycle

    def start(self) -> AuroraProcess:
        if self._process is not None:
            raise RuntimeError("the simulator process is already started")
        process, conn = spawn_child("hw.ndi.sim_process")
        self._process, self._conn = process, conn
        self._finalizer = weakref.finalize(self, _shutdown, process, conn)
        try:
            kind, value = self._reply(START_TIMEOUT_S, "start")
            if kind == "booted":
                if self.start_ns is None:
                    self.start_ns = time.monotonic_ns()
                self._model = AuroraModel(self.config, self.start_ns)
                conn.send(("serve", (self.config, self.faults, self.seed, self.start_ns)))
                kind, value = self._reply(START_TIMEOUT_S, "start")
        except BaseException:
            self.stop()
            raise
        if kind != "ready":  # pragma: no cover - the child sends ready or dies
            self.stop()
            raise AuroraProcessError(f"the simulator process answered {kind!r} to start")
        self._paths = value
        return self

    def stop(self) -> None:
        """Stop the child and remove its device; safe to call twice or before `start`. The
        truth stays available (from the child's last timebase)."""
        if self._paths is not None and self.running:
            with contextlib.suppress(AuroraProcessError):
                self._sync_timebase()
        if self._finalizer is not None:
            self._finalizer()  # runs `_shutdown` once, and detaches it from exit
        self._paths = None

    def __enter__(self) -> AuroraProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def model(self) -> AuroraModel:
        """This process's copy of the device model (config, power-ups, frame counter)."""
        if self._model is None:
            raise RuntimeError("the simulator process is not started")
        return self._model

    @property
    def pid(self) -> int | None:
        return None if self._process is None else self._process.pid

    @property
    def running(self) -> bool:
        return self._process is not None and self._process.poll() is None

    # --------------------------------------------------------------- SimulatedAurora's API

    @property
    def path(self) -> str:
        """The serial device path clients open (a symlink to the child's pty)."""
        return self._started()[0]

    @property
    def control_path(self) -> str:
        return self._started()[1]

    @property
    def url(self) -> str:
        """A pyserial URL for `path` whose `send_break()` reaches the simulator."""
        return f"ndisim://{self.path}?control={self.control_path}"

    def truth(self, handle: int, frame: int, boot: int = -1) -> FrameTruth:
        """`SimulatedAurora.truth`, computed here from the child's frame-counter timebase
        (fetched now while the child runs, else the last one it had)."""
        if self._paths is not None:
            self._sync_timebase()
        return self.model.truth(handle, frame, boot)

    @property
    def boot(self) -> int:
        """Index of the current power-up (0 until the first reset)."""
        if self._paths is not None:
            self._sync_timebase()
        return len(self.model.boots) - 1

    @property
    def stats(self) -> dict[str, int]:
        """The child's event counters (faults applied, resets, breaks, ...)."""
        return self._call("stats")

    def inject(self, kind: str, count: int = 1) -> None:
        self._call("inject", kind, count)

    def stall(self, seconds: float) -> None:
        self._call("stall", seconds)

    def unplug(self) -> None:
        self._call("unplug")

    def replug(self) -> None:
        self._call("replug")

    def reset(self) -> None:
        self._call("reset")

    def serial_break(self) -> None:
        self._call("serial_break")

    # ------------------------------------------------------------------------- internals

    def _sync_timebase(self) -> None:
        boots, origin_ns, frame_start, period_ns = self._call("timebase")
        model = self.model
        model.boots, model.frame_origin_ns = boots, origin_ns
        model.frame_start, model.period_ns = frame_start, period_ns

    def _started(self) -> tuple[str, str]:
        if self._paths is None:
            raise RuntimeError("the simulator process is not started")
        return self._paths

    def _call(self, name: str, *args: Any) -> Any:
        self._started()
        assert self._conn is not None
        with self._lock:
            try:
                self._conn.send((name, args))
            except OSError as error:
                raise AuroraProcessError(f"the simulator process is gone ({error})") from error
            kind, value = self._reply(REPLY_TIMEOUT_S, name)
        if kind == "error":
            raise value
        return value

    def _reply(self, timeout_s: float, request: str) -> tuple[str, Any]:
        assert self._conn is not None and self._process is not None
        if not self._conn.poll(timeout_s):
            code = self._process.poll()
            alive = "running" if code is None else f"exited with code {code}"
            raise AuroraProcessError(
                f"the simulator process ({alive}) did not answer {request!r} in {timeout_s} s"
            )
        try:
            return self._conn.recv()
        except EOFError as error:
            raise AuroraProcessError(
                f"the simulator process died (exit code {self._process.poll()}) "
                f"before answering {request!r}"
            ) from error


__all__ = ["AuroraProcess", "AuroraProcessError"]


if __name__ == "__main__":
    raise SystemExit(main())
