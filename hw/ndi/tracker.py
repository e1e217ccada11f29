"""The NDI Aurora driver: pyserial, the Combined API flow, a polling thread, recovery.

    with Tracker("/dev/ttyUSB0") as tracker:       # connect, configure, start tracking
        for sample in tracker.samples(seconds=5):  # ToolSample, one per tool and frame
            ...

Lifecycle (`Tracker.state`, transitions in `_TRANSITIONS`): closed → connected (`connect`:
probe at 9600 with a serial break if nothing answers, COMM to the session rate, port handles
freed / initialised / enabled) → tracking (`start`: TSTART and the reader thread) → connected
(`stop`: TSTOP) → closed (`close`: COMM back to 9600, port closed; also after Ctrl-C).

The reader thread polls BX (or TX) twice per tracker frame period (or as fast as the line
allows with ``rate_limited=False``), delivers each new frame
once per tool into a bounded queue (the oldest samples are dropped, and counted, if the
consumer falls behind) and counts frames lost from gaps in the frame numbers. Trouble is
handled in steps: a CRC error, garbage or a time-out → drain the line and poll again; several
in a row, or the port vanishing → reopen the port and resume tracking if the device is still
tracking, else reset it and run the whole flow again. What could not be recovered is raised
to the consumer by `get`.
"""

from __future__ import annotations

import collections
import contextlib
import os
import queue
import select
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import serial

from hw.ndi.errors import (
    NdiConnectionError,
    NdiCrcError,
    NdiDeviceError,
    NdiError,
    NdiProtocolError,
    NdiTimeoutError,
    NdiUsageError,
)
from hw.ndi.protocol import (
    BAUD_CODES,
    NEED_DATA,
    BinaryReply,
    ErrorReply,
    Garbage,
    Okay,
    Reply,
    ReplyReader,
    ResetReply,
    TextReply,
    encode_command,
)
from hw.ndi.replies import (
    HandleStatus,
    ToolInfo,
    TrackingReply,
    decode_apirev,
    decode_bx,
    decode_phinf,
    decode_phsr,
    decode_tx,
    decode_ver,
)
from hw.ndi.sample import ToolSample

serial.protocol_handler_packages.append("hw.ndi.urlhandlers")

_READ_SLICE_S = 0.05  # pyserial's read time-out, for transports without a file descriptor


@dataclass(frozen=True)
class TrackerConfig:
    """Every setting of the driver, with its default.

    `baud`: the session rate set with COMM (115200 works on every Aurora interface; 921600
    needs NDI's USB converter). `mode`: "bx" (binary) or "tx" (text) polling.
    `out_of_volume`: ask for transforms outside the volume (reply option 0800, flagged in the
    port status). `rom_files`: tool definitions for tools without an SROM, given in the order
    the device lists their handles. `reset_timeout_s`: how long to wait for RESET after a
    serial break (up to ~12 s on a field generator's first connection).
    """

    baud: int = 115200
    mode: str = "bx"
    out_of_volume: bool = True
    rate_limited: bool = True
    frame_period_ns: int = 25_000_000
    priority: str = "D"
    rom_files: tuple[Path, ...] = ()
    reply_timeout_s: float = 1.0
    poll_timeout_s: float | None = None  # default: 4× the wire time of a reply, at least 0.2 s
    pinit_timeout_s: float = 10.0
    reset_timeout_s: float = 15.0
    break_s: float = 0.3
    quiet_s: float = 0.01
    max_consecutive_failures: int = 5
    reconnect_timeout_s: float = 30.0
    queue_size: int = 4096

    def __post_init__(self) -> None:
        if self.baud not in BAUD_CODES:
            raise NdiUsageError(f"baud {self.baud} is not one the Aurora supports: "
                                f"{sorted(BAUD_CODES)}")  # fmt: skip
        if self.mode not in ("bx", "tx"):
            raise NdiUsageError(f"mode must be 'bx' or 'tx', got {self.mode!r}")
        if self.priority not in ("S", "D", "B"):
            raise NdiUsageError(f"priority must be S, D or B, got {self.priority!r}")


@dataclass(frozen=True)
class ToolDescription:
    """A configured tool: its port handle and what its SROM says."""

    handle: int
    info: ToolInfo | None


@dataclass
class TrackerStats:
    """Counters since `connect`, all exact. `lost` counts frames the device measured that never
    arrived (gaps in each tool's frame numbers); `lost_in_resets` estimates, from host time,
    the frames that fell in outages where the device itself was reset (its counter restarts,
    so no exact count exists)."""

    polls: int = 0
    samples: int = 0
    duplicates: int = 0
    lost: int = 0
    lost_in_resets: int = 0
    crc_errors: int = 0
    timeouts: int = 0
    garbage: int = 0
    device_errors: collections.Counter[str] = field(default_factory=collections.Counter)
    stray_replies: int = 0
    resyncs: int = 0
    resumes: int = 0  # came back at the session rate, the device still tracking
    reinitialised: int = 0  # the whole flow again, after the device lost its state
    resets: int = 0  # serial breaks that brought a RESET
    queue_dropped: int = 0

    def as_dict(self) -> dict[str, object]:
        values = asdict(self)
        values["device_errors"] = dict(self.device_errors)
        return values


_TRANSITIONS = {
    ("closed", "connect"): "connected",
    ("connected", "start"): "tracking",
    ("tracking", "stop"): "connected",
    ("connected", "close"): "closed",
    ("tracking", "close"): "closed",
    ("closed", "close"): "closed",
}


class Tracker:
    """An NDI Aurora on a serial port (a device path or a pyserial URL). No I/O until
    `connect()`; use it as a context manager to connect, start and always close."""

    def __init__(
        self,
        port: str,
        config: TrackerConfig | None = None,
        *,
        on_sample: Callable[[ToolSample], None] | None = None,
    ) -> None:
        self.port = port
        self.config = config or TrackerConfig()
        self.on_sample = on_sample
        self.state = "closed"
        self.stats = TrackerStats()
        self.tools: tuple[ToolDescription, ...] = ()
        self.firmware: tuple[str, ...] = ()
        self.api_revision = ""
        self._serial: serial.Serial | None = None
        self._reader = ReplyReader()
        self._rx_ns = 0
        self._queue: queue.Queue[ToolSample] = queue.Queue(self.config.queue_size)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._failure: BaseException | None = None
        self._last_frame: dict[int, int] = {}
        self._last_sample_ns = 0
        self._roms: list[bytes] = []
        self._wake: tuple[int, int] | None = None  # pipe that wakes the reader thread's select
        self._last_reply: Reply | None = None
        option = "0801" if self.config.out_of_volume else "0001"
        self._poll_command = encode_command("BX" if self.config.mode == "bx" else "TX", option)

    # ------------------------------------------------------------------------- lifecycle

    def _transition(self, event: str) -> None:
        target = _TRANSITIONS.get((self.state, event))
        if target is None:
            raise NdiUsageError(f"cannot {event} a tracker that is {self.state}")
        self.state = target

    def connect(self) -> None:
        """Open the port, bring the device to a known state at the session rate, and
        initialise and enable every tool."""
        roms = [self._read_rom(path) for path in self.config.rom_files]
        self._transition("connect")
        self._roms = roms
        try:
            self._connect_device()
            self._configure_tools()
        except BaseException:
            if self._serial is not None and self._serial.is_open:
                self._restore_9600()  # so that the next attempt needs no break
            self._close_port()
            self.state = "closed"
            raise

    def start(self) -> None:
        """TSTART, then the reader thread."""
        self._transition("start")
        self._expect_okay("TSTART")
        self._stop.clear()
        if self._wake is None:
            self._wake = os.pipe()
        self._thread = threading.Thread(target=self._run, name=f"ndi-reader {self.port}")
        self._thread.start()

    def stop(self) -> None:
        """Stop the reader thread and TSTOP (the device goes back to setup mode)."""
        self._stop_thread()
        self._transition("stop")
        self._try_command("TSTOP")

    def close(self) -> None:
        """Stop tracking, set the device back to 9600 baud and close the port. Idempotent,
        safe on a half-opened tracker."""
        self._stop_thread()
        if self._serial is not None and self._serial.is_open:
            if self.state == "tracking":
                self._try_command("TSTOP")
            self._restore_9600()
        self._close_port()
        if self._wake is not None:
            for fd in self._wake:
                os.close(fd)
            self._wake = None
        self.state = "closed"

    def __enter__(self) -> Tracker:
        self.connect()
        try:
            self.start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -------------------------------------------------------------------------- consumer

    def get(self, timeout: float | None = None) -> ToolSample | None:
        """The next sample, or None after `timeout` seconds without one. Raises the error
        that stopped the reader thread, if any (after the samples received before it)."""
        try:
            return self._queue.get(timeout=timeout) if timeout != 0 else self._queue.get_nowait()
        except queue.Empty:
            if self._failure is not None:
                raise self._failure from None
            return None

    def samples(self, seconds: float | None = None) -> Iterator[ToolSample]:
        """Samples as they arrive, for `seconds` (forever if None)."""
        end = None if seconds is None else time.monotonic() + seconds
        while end is None or time.monotonic() < end:
            wait = 0.1 if end is None else max(0.0, min(0.1, end - time.monotonic()))
            sample = self.get(timeout=wait)
            if sample is not None:
                yield sample

    # ------------------------------------------------------------------------- the line

    def _open(self, baud: int) -> None:
        self._close_port()
        try:
            self._serial = serial.serial_for_url(
                self.port, baudrate=baud, timeout=_READ_SLICE_S, write_timeout=1.0,
                exclusive=True,
            )  # fmt: skip
        except (serial.SerialException, OSError, ValueError) as error:
            raise NdiConnectionError(f"cannot open {self.port}: {error}") from error
        self._reader.clear()

    def _close_port(self) -> None:
        if self._serial is not None:
            with contextlib.suppress(serial.SerialException, OSError):
                self._serial.close()
            self._serial = None

    def _port(self) -> serial.Serial:
        if self._serial is None or not self._serial.is_open:
            raise NdiConnectionError(f"{self.port} is not open")
        return self._serial

    def _pending_bytes(self) -> int:
        try:
            return self._port().in_waiting
        except (serial.SerialException, OSError) as error:
            raise NdiConnectionError(f"{self.port} went away: {error}") from error

    def _read_some(self, timeout: float) -> bytes:
        """What the port has within `timeout` seconds (b"" if nothing). The one place the
        driver reads: one select and one read on a POSIX port, woken at once when the reader
        thread is being stopped; pyserial's own read for transports without a descriptor."""
        port = self._port()
        fd = getattr(port, "fd", None)
        try:
            if fd is None:
                return port.read(max(1, port.in_waiting))
            watched = [fd] if self._wake is None else [fd, self._wake[0]]
            if fd not in select.select(watched, [], [], max(0.0, timeout))[0]:
                return b""
            data = os.read(fd, 65536)
        except (serial.SerialException, OSError) as error:
            raise NdiConnectionError(f"reading {self.port} failed: {error}") from error
        if not data:
            raise NdiConnectionError(f"{self.port} hung up")
        return data

    def _send(self, name: str, params: str = "") -> None:
        self._write(name, encode_command(name, params))

    def _write(self, name: str, data: bytes) -> None:
        port = self._port()
        fd = getattr(port, "fd", None)
        try:
            if fd is not None and select.select([], [fd], [], 0)[1]:
                written = os.write(fd, data)  # a command fits the tty buffer whole
                if written == len(data):
                    return
                data = data[written:]
            port.write(data)
        except serial.SerialTimeoutException as error:
            raise NdiTimeoutError(f"writing {name} to {self.port} timed out") from error
        except (serial.SerialException, OSError) as error:
            raise NdiConnectionError(f"writing {name} to {self.port} failed: {error}") from error

    def _receive(self, command: str, timeout: float) -> Reply:
        """The next reply; raises NdiProtocolError on garbage, NdiTimeoutError after
        `timeout` seconds."""
        deadline = time.monotonic() + timeout
        while True:
            event = self._reader.next_event()
            if isinstance(event, Garbage):
                self.stats.garbage += 1
                error = NdiCrcError if event.crc_mismatch else NdiProtocolError
                raise error(
                    f"{self.port}: {event.reason} in the reply to {command}: {event.data[:24]!r}"
                )
            if event is not NEED_DATA:
                return event  # type: ignore[return-value]
            if time.monotonic() > deadline:
                raise NdiTimeoutError(f"no reply to {command} from {self.port} within {timeout} s")
            data = self._read_some(deadline - time.monotonic())
            if data:
                self._rx_ns = time.monotonic_ns()
                self._reader.feed(data)
            if self._stop.is_set() and self._thread is threading.current_thread():
                raise NdiTimeoutError("stopping")

    def _command(self, name: str, params: str = "", timeout: float | None = None) -> Reply:
        """Send one command and return its reply; ERRORxx is raised as NdiDeviceError."""
        self._send(name, params)
        reply = self._receive(name, self.config.reply_timeout_s if timeout is None else timeout)
        if isinstance(reply, ErrorReply):
            self.stats.device_errors[f"ERROR{reply.code:02X}"] += 1
            raise NdiDeviceError(reply.code, f"{name}:{params}")
        return reply

    def _expect_okay(self, name: str, params: str = "", timeout: float | None = None) -> None:
        reply = self._command(name, params, timeout)
        if not isinstance(reply, Okay):
            raise NdiProtocolError(f"{self.port}: {name} answered {reply!r}, expected OKAY")

    def _text(self, name: str, params: str = "") -> str:
        reply = self._command(name, params)
        if not isinstance(reply, TextReply):
            raise NdiProtocolError(f"{self.port}: {name} answered {reply!r}, expected text")
        return reply.text

    def _try_command(self, name: str, params: str = "") -> bool:
        try:
            self._command(name, params)
            return True
        except NdiError:
            return False

    def _drain(self) -> None:
        """Discard everything until the line has been quiet for `quiet_s`."""
        self.stats.resyncs += 1
        quiet_since = time.monotonic()
        give_up = quiet_since + 1.0
        while (quiet := time.monotonic() - quiet_since) < self.config.quiet_s:
            if self._read_some(self.config.quiet_s - quiet):
                quiet_since = time.monotonic()
            if time.monotonic() > give_up or self._stop.is_set():
                break
        self._reader.clear()

    # ----------------------------------------------------------------- connect and setup

    def _connect_device(self) -> None:
        self._open(9600)
        reply = self._probe_init()
        if reply is None:
            reply = self._reset_with_break()
        if isinstance(reply, TextReply) and reply.text.startswith("INIT"):
            raise NdiConnectionError(
                f"{self.port} echoed the INIT command back: a loopback or modem, not an NDI tracker"
            )
        if not isinstance(reply, Okay):
            raise NdiConnectionError(
                f"{self.port} answered INIT with {reply!r}, not OKAY: is this an NDI tracker?"
            )
        try:
            self.api_revision = decode_apirev(self._text("APIREV"))
        except NdiProtocolError as error:
            raise NdiConnectionError(f"{self.port}: not an NDI tracker ({error})") from error
        if not self.api_revision.startswith("D."):
            raise NdiConnectionError(
                f"{self.port}: API revision {self.api_revision} is not an Aurora's (D.nnn.nnn)"
            )
        self.firmware = decode_ver(self._text("VER", "0"))
        self._set_baud(self.config.baud)

    def _probe_init(self) -> Reply | None:
        """INIT at 9600; None when nothing intelligible answers."""
        for _ in range(2):
            try:
                self._send("INIT")
                reply = self._receive("INIT", self.config.reply_timeout_s)
            except (NdiProtocolError, NdiTimeoutError):
                self._drain()
                continue
            if isinstance(reply, ErrorReply) and reply.code == 0x0C:
                self._try_command("TSTOP")  # left tracking at 9600 by an earlier session
                continue
            return reply
        return None

    def _reset_with_break(self) -> Reply:
        """Serial break, wait for RESET, INIT again."""
        port = self._port()
        self._reader.clear()
        port.reset_input_buffer()
        try:
            port.send_break(self.config.break_s)
        except (serial.SerialException, OSError) as error:
            raise NdiConnectionError(f"cannot send a break on {self.port}: {error}") from error
        deadline = time.monotonic() + self.config.reset_timeout_s
        while True:
            try:
                reply = self._receive("a serial break", max(0.0, deadline - time.monotonic()))
            except NdiProtocolError:
                continue
            except NdiTimeoutError:
                raise NdiConnectionError(
                    f"no answer from {self.port}: INIT got no reply at 9600 baud and no RESET "
                    f"came within {self.config.reset_timeout_s} s of a serial break. Is the "
                    "tracker powered and is this its port?"
                ) from None
            if isinstance(reply, ResetReply):
                self.stats.resets += 1
                break
        self._send("INIT")
        return self._receive("INIT", self.config.reply_timeout_s)

    def _set_baud(self, baud: int) -> None:
        if self._port().baudrate == baud:
            return
        self._expect_okay("COMM", f"{BAUD_CODES[baud]}0000")
        time.sleep(0.1)  # the guide: wait before switching, the OKAY came at the old rate
        self._port().baudrate = baud
        self._reader.clear()
        try:
            decode_apirev(self._text("APIREV"))
        except NdiError as error:
            raise NdiConnectionError(
                f"{self.port}: no answer at {baud} baud after COMM ({error})"
            ) from error

    def _configure_tools(self) -> None:
        for entry in decode_phsr(self._text("PHSR", "01")):
            self._expect_okay("PHF", f"{entry.handle:02X}")
        roms = collections.deque(self._roms)
        for _ in range(64):  # split ports reveal their second channel after the first
            pending = decode_phsr(self._text("PHSR", "02"))
            if not pending:
                break
            for entry in pending:
                self._initialise(entry.handle, roms)
        for entry in decode_phsr(self._text("PHSR", "03")):
            self._expect_okay("PENA", f"{entry.handle:02X}{self.config.priority}")
        tools = []
        for entry in decode_phsr(self._text("PHSR", "04")):
            tools.append(ToolDescription(entry.handle, decode_phinf(
                self._text("PHINF", f"{entry.handle:02X}0001"))))  # fmt: skip
        self.tools = tuple(tools)

    def _initialise(self, handle: int, roms: collections.deque[bytes]) -> None:
        try:
            self._expect_okay("PINIT", f"{handle:02X}", timeout=self.config.pinit_timeout_s)
            return
        except NdiDeviceError as error:
            if error.code != 0x13 or not roms:
                raise NdiDeviceError(
                    error.code,
                    f"PINIT:{handle:02X} (handle {handle:02X}; a tool without an "
                    "SROM needs its .rom file: TrackerConfig.rom_files / --rom)",
                ) from error
        self._write_rom(handle, roms.popleft())
        self._expect_okay("PINIT", f"{handle:02X}", timeout=self.config.pinit_timeout_s)

    def _read_rom(self, path: Path) -> bytes:
        """A tool definition file, padded to whole 64-byte PVWR chunks."""
        try:
            data = Path(path).read_bytes()
        except OSError as error:
            raise NdiUsageError(f"cannot read tool definition {path}: {error}") from error
        if not data or len(data) > 1024:
            raise NdiUsageError(f"tool definition {path} has {len(data)} bytes, expected 1–1024")
        return data + b"\x00" * (-len(data) % 64)

    def _write_rom(self, handle: int, data: bytes) -> None:
        for address in range(0, len(data), 64):
            chunk = data[address : address + 64].hex().upper()
            self._expect_okay("PVWR", f"{handle:02X}{address:04X}{chunk}")

    def _restore_9600(self) -> None:
        try:
            if self._port().baudrate != 9600:
                self._expect_okay("COMM", "00000")
                time.sleep(0.1)
                self._port().baudrate = 9600
        except NdiError:
            pass  # the device is gone or confused; the next connect falls back to a break

    # --------------------------------------------------------------------- reader thread

    def _stop_thread(self) -> None:
        if self._thread is None:
            return
        self._stop.set()
        if self._wake is not None:
            os.write(self._wake[1], b"x")
        self._thread.join()
        self._thread = None
        if self._wake is not None:
            os.set_blocking(self._wake[0], False)
            with contextlib.suppress(BlockingIOError):
                os.read(self._wake[0], 64)
        self._reader.clear()

    def _run(self) -> None:
        period = self.config.frame_period_ns
        failures = 0
        next_poll_ns = time.monotonic_ns()
        try:
            while not self._stop.is_set():
                if self.config.rate_limited:
                    delay = (next_poll_ns - time.monotonic_ns()) / 1e9
                    if delay > 0 and self._stop.wait(delay):
                        break
                sent_ns = time.monotonic_ns()
                try:
                    self._poll()
                    failures = 0
                except NdiConnectionError:
                    self._recover("the port went away")
                    failures = 0
                    continue
                except (NdiProtocolError, NdiTimeoutError, NdiDeviceError) as error:
                    if self._stop.is_set():
                        break
                    if isinstance(error, NdiDeviceError) and error.code == 0x0C:
                        failures = self.config.max_consecutive_failures  # not tracking any more
                    failures += 1
                    self._count_failure(error)
                    try:
                        self._resynchronise(error)
                    except NdiConnectionError:
                        failures = self.config.max_consecutive_failures
                    if failures >= self.config.max_consecutive_failures:
                        self._recover(str(error))
                        failures = 0
                    next_poll_ns = time.monotonic_ns()
                    continue
                # Two polls per frame period: a frame is missed only if one poll is late by
                # more than half a period (a single poll per period tolerates no lateness).
                next_poll_ns = sent_ns + period // 2
        except BaseException as error:  # surfaced to the consumer by get()
            self._failure = error

    def _resynchronise(self, error: NdiError) -> None:
        """After a failed poll: a whole reply that failed its CRC leaves the line clean, so
        poll again at once (the frame is probably still current); anything else may have
        left bytes in flight, so wait for the line to go quiet."""
        if isinstance(error, NdiCrcError | NdiDeviceError) and not self._pending_bytes():
            self._reader.clear()
        else:
            self._drain()

    def _count_failure(self, error: NdiError) -> None:
        if isinstance(error, NdiTimeoutError):
            self.stats.timeouts += 1
        elif isinstance(error, NdiCrcError):
            self.stats.crc_errors += 1

    def _poll(self) -> None:
        """One BX/TX poll; new frames go to the consumer."""
        if self._reader.buffered or self._pending_bytes():
            self._take_strays()
        name = "BX" if self.config.mode == "bx" else "TX"
        self.stats.polls += 1
        self._write(name, self._poll_command)
        reply = self._receive(name, self._poll_timeout_s())
        if isinstance(reply, ErrorReply):
            self.stats.device_errors[f"ERROR{reply.code:02X}"] += 1
            raise NdiDeviceError(reply.code, self._poll_command.decode().strip())
        self._deliver(reply, self._rx_ns)
        # Replies concatenated after this one (a stale copy, a late answer) are data too.
        while (event := self._reader.next_event()) is not NEED_DATA:
            self.stats.stray_replies += 1
            if isinstance(event, BinaryReply | TextReply):
                self._deliver(event, self._rx_ns)

    def _poll_timeout_s(self) -> float:
        if self.config.poll_timeout_s is not None:
            return self.config.poll_timeout_s
        reply_bytes = 12 + 70 * max(1, len(self.tools))  # TX; a BX reply is smaller
        return max(0.2, 4 * reply_bytes * 10 / self._port().baudrate)

    def _take_strays(self) -> None:
        if self._pending_bytes():
            self._reader.feed(self._read_some(0.0))
            self._rx_ns = time.monotonic_ns()
        while (event := self._reader.next_event()) is not NEED_DATA:
            self.stats.stray_replies += 1
            if isinstance(event, Garbage):
                self.stats.garbage += 1
            elif isinstance(event, BinaryReply | TextReply):
                self._deliver(event, self._rx_ns)

    def _deliver(self, reply: Reply, t_ns: int) -> None:
        if isinstance(reply, BinaryReply | TextReply) and reply == self._last_reply:
            # The same measurement again (polls outpace frames): no need to decode it.
            self.stats.duplicates += len(self._last_frame)
            return
        self._last_reply = reply
        if isinstance(reply, BinaryReply):
            tracking = decode_bx(reply.body)
        elif isinstance(reply, TextReply):
            tracking = decode_tx(reply.text)
        else:
            raise NdiProtocolError(f"{self.port}: a poll answered {reply!r}")
        self._deliver_tracking(tracking, t_ns)

    def _deliver_tracking(self, reply: TrackingReply, t_ns: int) -> None:
        for record in reply.handles:
            if record.status is HandleStatus.DISABLED or record.frame is None:
                continue
            last = self._last_frame.get(record.handle)
            if last is not None:
                step = (record.frame - last) & 0xFFFFFFFF
                if step == 0 or step >= 1 << 31:  # the same frame again, or an older one
                    self.stats.duplicates += 1
                    continue
                self.stats.lost += step - 1
            self._last_frame[record.handle] = record.frame
            self._last_sample_ns = t_ns
            self._emit(ToolSample.from_record(record, t_ns, reply.system_status))

    def _emit(self, sample: ToolSample) -> None:
        self.stats.samples += 1
        if self.on_sample is not None:
            self.on_sample(sample)
        while True:
            try:
                self._queue.put_nowait(sample)
                return
            except queue.Full:
                try:
                    self._queue.get_nowait()
                    self.stats.queue_dropped += 1
                except queue.Empty:
                    pass

    # -------------------------------------------------------------------------- recovery

    def _recover(self, cause: str) -> None:
        """Reopen the port and get tracking again: resume if the device is still tracking at
        the session rate, else reset it and run the whole flow. Raises NdiConnectionError
        after `reconnect_timeout_s`."""
        deadline = time.monotonic() + self.config.reconnect_timeout_s
        last_error: Exception | None = None
        while not self._stop.is_set():
            try:
                self._open(self.config.baud)
                if self._resume():
                    self.stats.resumes += 1
                    return
                self._connect_device()
                self._configure_tools()
                self._expect_okay("TSTART")
                self.stats.reinitialised += 1
                self._count_reset_outage()
                return
            except (NdiError, serial.SerialException, OSError) as error:
                last_error = error
            if time.monotonic() > deadline:
                raise NdiConnectionError(
                    f"lost the tracker on {self.port} ({cause}) and could not get it back "
                    f"within {self.config.reconnect_timeout_s} s: {last_error}"
                ) from last_error
            self._stop.wait(0.2)

    def _resume(self) -> bool:
        """True if a poll at the session rate works (the device kept tracking)."""
        try:
            self._drain()
            self._poll()
            return True
        except NdiDeviceError as error:
            if error.code == 0x0C:  # in setup mode: TSTART again, handles are still set up
                self._drain()
                return self._try_command("TSTART") and self._resume_poll()
            return False
        except (NdiProtocolError, NdiTimeoutError):
            return False

    def _resume_poll(self) -> bool:
        try:
            self._poll()
            return True
        except NdiError:
            return False

    def _count_reset_outage(self) -> None:
        """The device restarted: its frame counter begins anew, so estimate the frames that
        fell in the outage from host time, and start each tool's count again."""
        self._last_reply = None
        if self._last_sample_ns:
            gap = time.monotonic_ns() - self._last_sample_ns
            self.stats.lost_in_resets += max(0, round(gap / self.config.frame_period_ns) - 1) * (
                len(self._last_frame)
            )
        self._last_frame.clear()


def list_tools(tools: Sequence[ToolDescription]) -> list[str]:
    """One human-readable line per tool: handle, type, serial number."""
    lines = []
    for tool in tools:
        if tool.info is None:
            lines.append(f"  handle {tool.handle:02X}: unoccupied")
        else:
            lines.append(f"  handle {tool.handle:02X}: type {tool.info.tool_type.strip()}  "
                         f"serial {tool.info.serial}  rev {tool.info.revision}")  # fmt: skip
    return lines
