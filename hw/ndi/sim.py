"""A simulated NDI Aurora serving the Combined API on a pseudo-terminal.

Clients open `SimulatedAurora.path` with pyserial (or any serial program) exactly as they would
open ``/dev/ttyUSB0``: the bytes cross the kernel's tty layer, termios and all. The line rate is
modelled: the simulator reads the baud the client set on its end (`tcgetattr`) and, when it
differs from the device's current rate, drops what the client sends and garbles what it sends
back, as two UARTs at different rates would.

A pty cannot carry a serial break, so the simulator has a control FIFO beside the device path:
writing ``break`` to it acts as a break. Our pyserial URL handler
``ndisim://PATH?control=FIFO`` (see `SimulatedAurora.url`) writes it when
`serial.send_break()` is called; everything else is the plain POSIX serial port.

Faults (`FaultRates` for random ones, `inject` for one-shot ones) apply to BX/TX data replies:
``crc`` (a corrupted CRC), ``drop`` (1–3 bytes lost), ``split`` (the reply in pieces, with
gaps), ``concat`` (the reply followed by a stale copy), ``stall`` (the device stops answering
for a while), ``error`` (ERRORxx instead of data). Device-level events are methods: `stall`,
`unplug`/`replug`, `reset` (power-cycle), `serial_break`.
"""

from __future__ import annotations

import collections
import contextlib
import os
import queue
import select
import shutil
import tempfile
import termios
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from hw.ndi.protocol import (
    BinaryReply,
    CommandReader,
    ReplyReader,
    TextReply,
    encode_text_reply,
)
from hw.ndi.replies import HandleStatus, TrackingReply, decode_bx, decode_tx
from hw.ndi.sim_model import AuroraModel, FrameTruth, ModelConfig, Response

FAULT_KINDS = ("crc", "drop", "split", "concat", "stall", "error")
_SPEEDS = {
    getattr(termios, f"B{rate}"): rate
    for rate in (9600, 14400, 19200, 38400, 57600, 115200, 230400, 460800, 921600)
    if hasattr(termios, f"B{rate}")
}


@dataclass(frozen=True)
class FaultRates:
    """Probability per BX/TX data reply of each fault, and the fault parameters."""

    crc: float = 0.0
    drop: float = 0.0
    split: float = 0.0
    concat: float = 0.0
    stall: float = 0.0
    error: float = 0.0
    stall_s: float = 0.2
    error_code: int = 0x05

    @classmethod
    def parse(cls, spec: str) -> FaultRates:
        """From ``"crc=0.01,split=0.1,stall_s=0.3"``; a bare kind means probability 0.01."""
        known = {f.name for f in fields(cls)}
        values: dict[str, float | int] = {}
        for item in filter(None, (part.strip() for part in spec.split(","))):
            name, _, value = item.partition("=")
            if name not in known:
                raise ValueError(f"unknown fault {name!r} in {spec!r}; known: {sorted(known)}")
            try:
                values[name] = int(value, 0) if name == "error_code" else float(value or 0.01)
            except ValueError:
                raise ValueError(f"fault {name}: {value!r} is not a number") from None
        return cls(**values)  # type: ignore[arg-type]


def _garble(data: bytes) -> bytes:
    """What a receiver at the wrong baud makes of `data`: fewer bytes, none of them ASCII."""
    return bytes(((b ^ 0x5A) | 0x80) for b in data[::2])


class SimulatedAurora:
    """The simulated device. Constructing it does no I/O; `start()` (or ``with``) opens the pty
    and starts the service thread, `stop()` ends both and removes the device path.

    `clock` is the device's time base (ns, ticking in real time). `start_ns` is its power-up
    time on that clock (default: now), which is both the tools' motion time zero
    (`model.epoch_ns`) and the frame counter's origin: frame k is measured at
    ``start_ns + k·period`` until a reset or ``TSTART:80`` moves the origin.
    """

    def __init__(
        self,
        config: ModelConfig | None = None,
        faults: FaultRates | None = None,
        *,
        seed: int = 0,
        record_sent: bool = False,
        clock: Callable[[], int] = time.monotonic_ns,
        start_ns: int | None = None,
    ) -> None:
        self.config = config or ModelConfig()
        self.faults = faults or FaultRates()
        self._clock = clock
        self._rng = np.random.default_rng(seed)
        self.model = AuroraModel(self.config, clock() if start_ns is None else int(start_ns))
        self.stats: collections.Counter[str] = collections.Counter()
        # (boot, handle, frame) of every measurement sent in an intact data reply.
        self.sent: set[tuple[int, int, int]] | None = set() if record_sent else None
        self._one_shot: collections.deque[str] = collections.deque()
        self._actions: queue.SimpleQueue[tuple[Callable[[], None], threading.Event]] = (
            queue.SimpleQueue()
        )
        self._lock = threading.Lock()
        self._dir: Path | None = None
        self._master: int | None = None
        self._slave: int | None = None
        self._control: int | None = None
        self._wake: tuple[int, int] | None = None
        self._thread: threading.Thread | None = None
        self._stopping = False
        self._stalled_until = 0
        self._pending = bytearray()
        self._commands = CommandReader()
        self.device: str | None = None  # the /dev/pts/N currently behind `path`

    # ------------------------------------------------------------------------- lifecycle

    @property
    def path(self) -> str:
        """The serial device path clients open (a symlink to the current pty)."""
        if self._dir is None:
            raise RuntimeError("the simulator is not started")
        return str(self._dir / "tty")

    @property
    def control_path(self) -> str:
        if self._dir is None:
            raise RuntimeError("the simulator is not started")
        return str(self._dir / "control")

    @property
    def url(self) -> str:
        """A pyserial URL for `path` whose `send_break()` reaches the simulator."""
        return f"ndisim://{self.path}?control={self.control_path}"

    def start(self) -> SimulatedAurora:
        if self._thread is not None:
            raise RuntimeError("the simulator is already started")
        self._dir = Path(tempfile.mkdtemp(prefix="arthromap-aurora-"))
        os.mkfifo(self._dir / "control")
        # Read-write, so the FIFO always has a writer and never reads as end-of-file.
        self._control = os.open(self._dir / "control", os.O_RDWR | os.O_NONBLOCK)
        self._wake = os.pipe()
        self._plug()
        self._thread = threading.Thread(target=self._serve, name="aurora-sim")
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop serving and remove the device; safe to call twice or before `start`."""
        if self._thread is not None:
            self._stopping = True
            self._wake_up()
            self._thread.join()
            self._thread = None
        self._unplug()
        for fd in (self._control, *(self._wake or ())):
            if fd is not None:
                os.close(fd)
        self._control = self._wake = None
        if self._dir is not None:
            shutil.rmtree(self._dir, ignore_errors=True)
            self._dir = None

    def __enter__(self) -> SimulatedAurora:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ---------------------------------------------------------------------- control API

    def inject(self, kind: str, count: int = 1) -> None:
        """Apply fault `kind` (one of `FAULT_KINDS`) to the next `count` data replies."""
        if kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault {kind!r}; known: {', '.join(FAULT_KINDS)}")
        with self._lock:
            self._one_shot.extend([kind] * count)

    def stall(self, seconds: float) -> None:
        """Stop answering for `seconds`; commands received meanwhile are answered after."""
        self._run(lambda: self._stall(seconds))

    def unplug(self) -> None:
        """Pull the USB cable: the device path disappears, open ports see a hang-up. The device
        itself keeps its state (mode, rate, frame counter)."""
        self._run(self._unplug)
        self.stats["unplugs"] += 1

    def replug(self) -> None:
        """Plug the cable back: the same path serves a fresh pty."""
        self._run(self._plug)

    def reset(self) -> None:
        """Power-cycle the device: back to 9600 baud, uninitialised, ``RESET`` sent."""
        self._run(self._hard_reset)

    def serial_break(self) -> None:
        """What a serial break does: a hard reset."""
        self._run(self._hard_reset)

    def truth(self, handle: int, frame: int, boot: int = -1) -> FrameTruth:
        with self._lock:
            return self.model.truth(handle, frame, boot)

    @property
    def boot(self) -> int:
        """Index of the current power-up (0 until the first reset)."""
        return len(self.model.boots) - 1

    # ---------------------------------------------------------------------------- service

    def _run(self, action: Callable[[], None]) -> None:
        if self._thread is None:
            raise RuntimeError("the simulator is not started")
        done = threading.Event()
        self._actions.put((action, done))
        self._wake_up()
        if not done.wait(10):
            raise TimeoutError("the simulator's service thread did not respond")

    def _wake_up(self) -> None:
        if self._wake is not None:
            os.write(self._wake[1], b"x")

    def _plug(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line editing, before any client opens it
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self.device = os.ttyname(slave)
        assert self._dir is not None
        link = self._dir / "tty"
        temporary = self._dir / "tty.new"
        with contextlib.suppress(FileNotFoundError):
            temporary.unlink()
        temporary.symlink_to(self.device)
        temporary.replace(link)
        self._commands.clear()
        self._pending.clear()

    def _unplug(self) -> None:
        if self._dir is not None:
            with contextlib.suppress(FileNotFoundError):
                (self._dir / "tty").unlink()
        for fd in (self._master, self._slave):
            if fd is not None:
                os.close(fd)
        self._master = self._slave = None
        self.device = None

    def _stall(self, seconds: float) -> None:
        self._stalled_until = self._clock() + int(seconds * 1e9)

    def _hard_reset(self) -> None:
        with self._lock:
            self.model.power_up(self._clock())
        self._commands.clear()
        self._pending.clear()
        self.stats["resets"] += 1
        self._write(encode_text_reply("RESET"))

    def _serve(self) -> None:
        assert self._wake is not None and self._control is not None
        while not self._stopping:
            now = self._clock()
            timeout = max(0.0, (self._stalled_until - now) / 1e9) if self._pending else None
            watched = [self._wake[0], self._control]
            if self._master is not None:
                watched.append(self._master)
            readable, _, _ = select.select(watched, [], [], timeout)
            if self._wake[0] in readable:
                os.read(self._wake[0], 4096)
                while not self._actions.empty():
                    action, done = self._actions.get()
                    action()
                    done.set()
            if self._control in readable:
                for line in os.read(self._control, 4096).split(b"\n"):
                    if line.strip() == b"break":
                        self.stats["breaks"] += 1
                        self._hard_reset()
            if self._master is not None and self._master in readable:
                self._receive()
            if self._pending and self._clock() >= self._stalled_until:
                self._answer()

    def _host_baud(self) -> int:
        assert self._slave is not None
        return _SPEEDS.get(termios.tcgetattr(self._slave)[5], 0)

    def _receive(self) -> None:
        assert self._master is not None
        try:
            data = os.read(self._master, 65536)
        except (BlockingIOError, InterruptedError):
            return
        if self._host_baud() != self.model.baud:
            self.stats["bytes_lost_to_baud_mismatch"] += len(data)
            return
        self._pending += data

    def _answer(self) -> None:
        data = bytes(self._pending)
        self._pending.clear()
        for command in self._commands.feed(data):
            self.stats["commands"] += 1
            with self._lock:
                response = self.model.handle(command, self._clock())
            if response.busy_s:
                time.sleep(response.busy_s)
            if response.tracking:
                self._send_data_reply(response)
            else:
                self._write(response.data)
            if response.baud_after is not None:
                self.model.baud = response.baud_after

    def _next_fault(self) -> str | None:
        with self._lock:
            if self._one_shot:
                return self._one_shot.popleft()
        rates = self.faults
        for kind in FAULT_KINDS:
            probability = getattr(rates, kind)
            if probability and self._rng.random() < probability:
                return kind
        return None

    def _send_data_reply(self, response: Response) -> None:
        fault = self._next_fault()
        data = response.data
        if fault is not None:
            self.stats[f"fault_{fault}"] += 1
        intact = fault not in ("crc", "drop", "error")
        if fault == "crc":
            data = self._corrupt_crc(data)
        elif fault == "drop":
            keep = np.ones(len(data), bool)
            keep[self._rng.choice(len(data), size=int(self._rng.integers(1, 4)), replace=False)] = 0
            data = bytes(np.frombuffer(data, np.uint8)[keep])
        elif fault == "error":
            data = encode_text_reply(f"ERROR{self.faults.error_code:02X}")
        elif fault == "concat":
            data = data + data
        elif fault == "stall":
            time.sleep(self.faults.stall_s)
        if intact and self.sent is not None:
            self._log_sent(data)
        if fault == "split":
            cuts = sorted(self._rng.choice(np.arange(1, len(data)), size=min(3, len(data) - 1),
                                           replace=False))  # fmt: skip
            for start, end in zip([0, *cuts], [*cuts, len(data)], strict=True):
                self._write(data[start:end])
                time.sleep(0.002)
        else:
            self._write(data)

    def _log_sent(self, data: bytes) -> None:
        reply = self._decode_own(data)
        assert self.sent is not None
        for record in reply.handles:
            if record.status is not HandleStatus.DISABLED:
                self.sent.add((self.boot, record.handle, record.frame))

    @staticmethod
    def _decode_own(data: bytes) -> TrackingReply:
        reader = ReplyReader()
        reader.feed(data)
        event = reader.next_event()
        if isinstance(event, BinaryReply):
            return decode_bx(event.body)
        assert isinstance(event, TextReply)
        return decode_tx(event.text)

    def _corrupt_crc(self, data: bytes) -> bytes:
        corrupted = bytearray(data)
        if data[:2] == b"\xc4\xa5":
            corrupted[-1] ^= 0x01 << int(self._rng.integers(0, 8))
        else:  # the last hex digit of the CRC, replaced by another hex digit
            digit = chr(corrupted[-2])
            corrupted[-2] = ord("0" if digit != "0" else "1")
        return bytes(corrupted)

    def _write(self, data: bytes) -> None:
        if self._master is None:
            return
        if self._host_baud() != self.model.baud:
            data = _garble(data)
            self.stats["replies_garbled_by_baud_mismatch"] += 1
        try:
            os.write(self._master, data)
        except BlockingIOError:
            self.stats["output_overflow"] += 1
