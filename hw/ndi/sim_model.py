"""The simulated Aurora's brain: the Combined API as a state machine, with no I/O.

`AuroraModel.handle(command, now_ns)` returns the reply bytes for one command, plus what the
server must do around them (switch baud after sending, stay busy for a while). The pseudo-
terminal server in `hw.ndi.sim` owns the line, the clock and the faults.

Modes and which commands each accepts are one literal table, `ALLOWED_MODES`: a command outside
its modes gets ERROR0C while tracking and ERROR10 before INIT, as the real device answers.

Ground truth: tool poses come from `hw.sim.motion` sources, sampled at each frame's measurement
time; the reported pose adds Aurora-like noise drawn from a generator seeded by (seed, boot,
handle, frame), so the same frame always reports the same measurement and `truth()` can recompute
any frame after the fact without storing a log.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from hw.ndi import replies
from hw.ndi.protocol import BAUD_CODES, Command, encode_binary_reply, encode_text_reply
from hw.ndi.replies import HandleRecord, HandleState, HandleStatus, PortStatus, TrackingReply
from hw.sim.motion import Motion, SweepMotion

FRAME_PERIOD_NS = 25_000_000  # Aurora: 40 Hz
FAST_FRAME_PERIOD_NS = 15_151_515  # TSTART:40, ~66 Hz
BAUD_OF_CODE = {code: baud for baud, code in BAUD_CODES.items()}
FIRST_HANDLE = 0x0A


class Mode(enum.Enum):
    UNINITIALISED = "uninitialised"  # after power-up or reset, before INIT
    SETUP = "setup"
    TRACKING = "tracking"


_U, _S, _T = Mode.UNINITIALISED, Mode.SETUP, Mode.TRACKING
ALLOWED_MODES: dict[str, frozenset[Mode]] = {
    "INIT": frozenset({_U, _S}),
    "COMM": frozenset({_U, _S}),
    "RESET": frozenset({_U, _S, _T}),
    "VER": frozenset({_U, _S}),
    "APIREV": frozenset({_U, _S, _T}),
    "BEEP": frozenset({_U, _S, _T}),
    "ECHO": frozenset({_U, _S, _T}),
    "GETINFO": frozenset({_U, _S, _T}),
    "PHSR": frozenset({_S, _T}),
    "PHINF": frozenset({_S, _T}),
    "PHF": frozenset({_S}),
    "PINIT": frozenset({_S}),
    "PENA": frozenset({_S}),
    "PDIS": frozenset({_S}),
    "PVWR": frozenset({_S}),
    "TSTART": frozenset({_S}),
    "TSTOP": frozenset({_T}),
    "BX": frozenset({_T}),
    "TX": frozenset({_T}),
}

# PHSR status words (3 hex digits), as the guide's examples show them.
_OCCUPIED = 0x001
_INITIALISED = 0x01F
_ENABLED = 0x03F


@dataclass(frozen=True)
class SimTool:
    """A tool plugged into the simulated system control unit.

    `motion` gives `T_world_sensor`. `has_srom=False` makes PINIT answer ERROR13 until a tool
    definition is written with PVWR. `behind` (a tool index) models a dual-5DOF splitter
    channel: the handle appears only after that tool's handle is initialised.
    `missing_s`: windows (start, end) of motion time in seconds during which the tool is out of
    the field, reported MISSING (on top of `missing_probability`).
    """

    motion: Motion
    serial: str = "3AC00001"
    tool_type: str = "0A000000"
    part_number: str = "610029              "
    has_srom: bool = True
    behind: int | None = None
    missing_probability: float = 0.0
    missing_s: tuple[tuple[float, float], ...] = ()


def default_tools(count: int) -> tuple[SimTool, ...]:
    """`count` tools sweeping side by side through the middle of the field volume."""
    tools = []
    for index in range(count):
        motion = SweepMotion(
            centre_mm=(-60.0 + 40.0 * index, 20.0 * (index % 2), -250.0 - 10.0 * index),
            phase_rad=(0.5 * index, 0.7 + 0.3 * index, 1.9),
        )
        tools.append(SimTool(motion=motion, serial=f"3AC{0x10 + index:05X}"))
    return tuple(tools)


@dataclass(frozen=True)
class Volume:
    """The field generator's measurement volume, an axis-aligned box in mm (world frame)."""

    low_mm: tuple[float, float, float] = (-250.0, -250.0, -550.0)
    high_mm: tuple[float, float, float] = (250.0, 250.0, -50.0)

    def contains(self, point_mm: np.ndarray) -> bool:
        return bool(np.all(point_mm >= self.low_mm) and np.all(point_mm <= self.high_mm))


@dataclass(frozen=True)
class ModelConfig:
    tools: tuple[SimTool, ...] = field(default_factory=lambda: default_tools(1))
    seed: int = 0
    position_noise_mm: float = 0.5  # RMS of the 3D position error
    rotation_noise_deg: float = 0.3  # RMS of the rotation error angle
    volume: Volume = field(default_factory=Volume)
    apirev: str = "D.001.008"
    version: tuple[str, ...] = (
        "Aurora Control Firmware",
        "NDI S/N: SIM00001",
        "Characterization Date: 12/13/26",
        "Freeze Tag: AURORA Rev 008",
        "Freeze Date: 12/13/26",
        "(C) Northern Digital Inc.",
    )
    pinit_s: float = 0.0  # time PINIT keeps the device busy (real: ~2 s)
    frame_start: int = 0  # frame counter at power-up (set near 2**32 to test wrap-around)


@dataclass
class Response:
    """What one command produces: bytes to send, then what the server does after sending."""

    data: bytes
    tracking: bool = False  # a BX/TX data reply (the target of data-reply faults)
    baud_after: int | None = None  # switch to this baud once the reply is out
    busy_s: float = 0.0  # the device stays busy (answers nothing) this long first


@dataclass
class _Handle:
    tool_index: int
    initialised: bool = False
    enabled: bool = False
    rom_loaded: bool = False

    @property
    def phsr_status(self) -> int:
        if self.enabled:
            return _ENABLED
        return _INITIALISED if self.initialised else _OCCUPIED


@dataclass(frozen=True)
class FrameTruth:
    """One tool's measurement at one frame: the true pose and what the device reported."""

    handle: int
    frame: int
    t_ns: int  # measurement time, on the simulator's clock
    T_world_sensor: np.ndarray  # ground truth, 4×4 mm
    record: HandleRecord  # as sent (float32 values for BX)


def _ok() -> Response:
    return Response(encode_text_reply("OKAY"))


def _error(code: int) -> Response:
    return Response(encode_text_reply(f"ERROR{code:02X}"))


class AuroraModel:
    """The device's state and its answers to commands (see the module docstring)."""

    def __init__(self, config: ModelConfig, start_ns: int) -> None:
        self.config = config
        self.epoch_ns = start_ns  # motion time zero
        self.boots: list[int] = []  # power-up / reset times
        self.power_up(start_ns)

    # ----------------------------------------------------------------------------- state

    def power_up(self, now_ns: int) -> None:
        """Power-up or hard reset: 9600 baud, not initialised, every handle forgotten."""
        self.mode = Mode.UNINITIALISED
        self.baud = 9600
        self.data_bits = 8
        self.period_ns = FRAME_PERIOD_NS
        self.boots.append(now_ns)
        self.frame_origin_ns = now_ns
        self.frame_start = self.config.frame_start
        self.handles: dict[int, _Handle] = {}
        self._cache: tuple[object, bytes] | None = None

    def _visible_handles(self) -> list[int]:
        visible = []
        for number in sorted(self.handles):
            behind = self.config.tools[self.handles[number].tool_index].behind
            if behind is None or self.handles[FIRST_HANDLE + behind].initialised:
                visible.append(number)
        return visible

    def frame_index(self, now_ns: int) -> int:
        """Frames measured since the counter origin (not wrapped)."""
        return (now_ns - self.frame_origin_ns) // self.period_ns

    def frame_number(self, index: int) -> int:
        return (self.frame_start + index) & 0xFFFFFFFF

    # ------------------------------------------------------------------------------ truth

    def truth(self, handle: int, frame: int, boot: int = -1) -> FrameTruth:
        """The true and reported measurement of `handle` at device frame number `frame`.

        `boot` selects the power-up the frame number belongs to (the last one by default); the
        counter origin is that boot's unless TSTART:80 moved it since.
        """
        boot_index = range(len(self.boots))[boot]
        origin = self.frame_origin_ns if boot_index == len(self.boots) - 1 else self.boots[boot]
        start = self.frame_start if boot_index == len(self.boots) - 1 else self.config.frame_start
        index = (frame - start) & 0xFFFFFFFF
        if index >= 1 << 31:  # a frame from before TSTART re-anchored the counter
            index -= 1 << 32
        t_ns = origin + index * self.period_ns
        tool = self.config.tools[handle - FIRST_HANDLE]
        T_true = tool.motion.pose_at((t_ns - self.epoch_ns) / 1e9)
        rng = np.random.default_rng((self.config.seed, boot_index, handle, t_ns))
        port_status = PortStatus.OCCUPIED | PortStatus.INITIALISED | PortStatus.ENABLED
        if not self.config.volume.contains(T_true[:3, 3]):
            port_status |= PortStatus.OUT_OF_VOLUME
        t_s = (t_ns - self.epoch_ns) / 1e9
        out_of_field = any(start <= t_s < end for start, end in tool.missing_s)
        if rng.random() < tool.missing_probability or out_of_field:
            record = HandleRecord(handle, HandleStatus.MISSING, port_status=int(port_status),
                                  frame=frame)  # fmt: skip
            return FrameTruth(handle, frame, t_ns, T_true, record)
        position_sigma = self.config.position_noise_mm / np.sqrt(3)
        rotation_sigma = np.deg2rad(self.config.rotation_noise_deg) / np.sqrt(3)
        position = T_true[:3, 3] + rng.normal(0.0, position_sigma, 3)
        rotation = Rotation.from_matrix(T_true[:3, :3]) * Rotation.from_rotvec(
            rng.normal(0.0, rotation_sigma, 3)
        )
        x, y, z, w = rotation.as_quat()
        if w < 0:
            x, y, z, w = -x, -y, -z, -w
        as_f32 = np.float32
        record = HandleRecord(
            handle,
            HandleStatus.VALID,
            rotation_wxyz=tuple(float(as_f32(v)) for v in (w, x, y, z)),  # type: ignore[arg-type]
            translation_mm=tuple(float(as_f32(v)) for v in position),  # type: ignore[arg-type]
            error_mm=float(as_f32(0.05 + 0.1 * rng.random())),
            port_status=int(port_status),
            frame=frame,
        )
        return FrameTruth(handle, frame, t_ns, T_true, record)

    # --------------------------------------------------------------------------- commands

    def handle(self, command: Command, now_ns: int) -> Response:
        """The device's answer to one command received at `now_ns`."""
        if command.error is not None:
            return _error(command.error)
        if not command.crc_ok:
            return _error(0x04)
        allowed = ALLOWED_MODES.get(command.name)
        if allowed is None:
            return _error(0x01)
        if self.mode not in allowed:
            if self.mode is Mode.TRACKING or Mode.SETUP not in allowed:
                return _error(0x0C)
            return _error(0x10)
        handler = getattr(self, f"_cmd_{command.name.lower()}")
        return handler(command.params, now_ns)

    def _cmd_init(self, params: str, now_ns: int) -> Response:
        if self.mode is Mode.UNINITIALISED:
            self.handles = {FIRST_HANDLE + i: _Handle(i) for i in range(len(self.config.tools))}
        self.mode = Mode.SETUP
        return _ok()

    def _cmd_comm(self, params: str, now_ns: int) -> Response:
        if len(params) != 5:
            return _error(0x07)
        baud = BAUD_OF_CODE.get(params[0].upper())
        if baud is None or params[1] not in "01" or params[2] not in "012" or params[3] not in "01":
            return _error(0x06)
        self.data_bits = 8 if params[1] == "0" else 7
        return Response(encode_text_reply("OKAY"), baud_after=baud)

    def _cmd_reset(self, params: str, now_ns: int) -> Response:
        hard = params.strip() == "1"
        self.power_up(now_ns)
        # The reply comes at 9600, whatever the rate was.
        return Response(encode_text_reply("RESET" if hard else "OKAY"))

    def _cmd_ver(self, params: str, now_ns: int) -> Response:
        return Response(encode_text_reply(replies.encode_ver(self.config.version)))

    def _cmd_apirev(self, params: str, now_ns: int) -> Response:
        return Response(encode_text_reply(self.config.apirev))

    def _cmd_beep(self, params: str, now_ns: int) -> Response:
        if params not in tuple("123456789"):
            return _error(0x23)
        return Response(encode_text_reply("1"))

    def _cmd_echo(self, params: str, now_ns: int) -> Response:
        return Response(encode_text_reply(params))

    def _cmd_getinfo(self, params: str, now_ns: int) -> Response:
        return _error(0x34)  # firmware revision 008 predates GETINFO's user parameters

    def _handle_param(self, params: str) -> tuple[int, _Handle] | Response:
        try:
            number = int(params[:2], 16)
        except ValueError:
            return _error(0x08)
        if number not in self.handles or number not in self._visible_handles():
            return _error(0x08)
        return number, self.handles[number]

    def _cmd_phsr(self, params: str, now_ns: int) -> Response:
        option = params or "00"
        wanted = {
            "00": lambda h: True,
            "01": lambda h: False,
            "02": lambda h: not h.initialised,
            "03": lambda h: h.initialised and not h.enabled,
            "04": lambda h: h.enabled,
        }.get(option)
        if wanted is None:
            return _error(0x23)
        entries = [
            HandleState(number, self.handles[number].phsr_status)
            for number in self._visible_handles()
            if wanted(self.handles[number])
        ]
        return Response(encode_text_reply(replies.encode_phsr(entries)))

    def _cmd_phinf(self, params: str, now_ns: int) -> Response:
        found = self._handle_param(params)
        if isinstance(found, Response):
            return found
        _, state = found
        try:
            option = int(params[2:] or "0001", 16)
        except ValueError:
            return _error(0x23)
        tool = self.config.tools[state.tool_index]
        port_status = int(PortStatus.OCCUPIED)
        if state.initialised:
            port_status |= PortStatus.INITIALISED
        if state.enabled:
            port_status |= PortStatus.ENABLED
        info = replies.ToolInfo(tool.tool_type, "NDI         ", "000", tool.serial, port_status)
        fields = {
            0x0001: replies.encode_phinf(info),
            0x0002: "00000000",
            0x0004: f"{tool.part_number:<20.20}",
            0x0008: "00",
            0x0010: "00",
            0x0020: f"0000000000{state.tool_index + 1:02d}00",
            0x0040: "00",
        }
        if option & ~sum(fields) or option == 0:
            return _error(0x23)
        text = "".join(value for bit, value in fields.items() if option & bit)
        return Response(encode_text_reply(text))

    def _cmd_phf(self, params: str, now_ns: int) -> Response:
        found = self._handle_param(params)
        if isinstance(found, Response):
            return found
        state = found[1]
        state.initialised = state.enabled = False
        return _ok()

    def _cmd_pvwr(self, params: str, now_ns: int) -> Response:
        if len(params) != 2 + 4 + 128:
            return _error(0x07)
        found = self._handle_param(params)
        if isinstance(found, Response):
            return found
        try:
            address = int(params[2:6], 16)
            bytes.fromhex(params[6:])
        except ValueError:
            return _error(0x23)
        if address % 64 or address > 0x3C0:
            return _error(0x23)
        found[1].rom_loaded = True
        return _ok()

    def _cmd_pinit(self, params: str, now_ns: int) -> Response:
        found = self._handle_param(params)
        if isinstance(found, Response):
            return found
        state = found[1]
        if not self.config.tools[state.tool_index].has_srom and not state.rom_loaded:
            return _error(0x13)
        state.initialised = True
        return Response(encode_text_reply("OKAY"), busy_s=self.config.pinit_s)

    def _cmd_pena(self, params: str, now_ns: int) -> Response:
        found = self._handle_param(params)
        if isinstance(found, Response):
            return found
        if params[2:].upper() not in ("S", "D", "B"):
            return _error(0x07)
        if not found[1].initialised:
            return _error(0x0E)
        found[1].enabled = True
        return _ok()

    def _cmd_pdis(self, params: str, now_ns: int) -> Response:
        found = self._handle_param(params)
        if isinstance(found, Response):
            return found
        found[1].enabled = False
        return _ok()

    def _cmd_tstart(self, params: str, now_ns: int) -> Response:
        try:
            option = int(params or "00", 16)
        except ValueError:
            return _error(0x23)
        if option & ~0xC0:
            return _error(0x23)
        self.period_ns = FAST_FRAME_PERIOD_NS if option & 0x40 else FRAME_PERIOD_NS
        if option & 0x80:
            self.frame_origin_ns, self.frame_start = now_ns, 0
        else:  # keep the count, at the new period
            index = self.frame_index(now_ns)
            self.frame_start = self.frame_number(index)
            self.frame_origin_ns = now_ns - (now_ns - self.frame_origin_ns) % self.period_ns
        self.mode = Mode.TRACKING
        self._cache = None
        return _ok()

    def _cmd_tstop(self, params: str, now_ns: int) -> Response:
        self.mode = Mode.SETUP
        return _ok()

    def _tracking_option(self, params: str) -> int | Response:
        try:
            option = int(params or "0001", 16)
        except ValueError:
            return _error(0x23)
        if option & ~0x0801 or not option & 0x0001:
            return _error(0x33)  # only transformations (0001) and out-of-volume (0800)
        return option

    def tracking_reply(self, now_ns: int, option: int) -> TrackingReply:
        """The BX/TX content for the frame being measured at `now_ns`."""
        frame = self.frame_number(self.frame_index(now_ns))
        records = []
        for number in self._visible_handles():
            state = self.handles[number]
            if not state.initialised:
                continue
            if not state.enabled:
                records.append(HandleRecord(number, HandleStatus.DISABLED))
                continue
            record = self.truth(number, frame).record
            out = record.port_status & PortStatus.OUT_OF_VOLUME
            if record.status is HandleStatus.VALID and out and not option & 0x0800:
                record = HandleRecord(number, HandleStatus.MISSING,
                                      port_status=record.port_status, frame=frame)  # fmt: skip
            records.append(record)
        return TrackingReply(tuple(records), 0)

    def _tracking(self, params: str, now_ns: int, binary: bool) -> Response:
        option = self._tracking_option(params)
        if isinstance(option, Response):
            return option
        if binary and self.data_bits != 8:
            return _error(0xC5)
        key = (self.frame_index(now_ns), option, binary)
        if self._cache is None or self._cache[0] != key:
            reply = self.tracking_reply(now_ns, option)
            if binary:
                data = encode_binary_reply(replies.encode_bx(reply))
            else:
                data = encode_text_reply(replies.encode_tx(reply))
            self._cache = (key, data)
        return Response(self._cache[1], tracking=True)

    def _cmd_bx(self, params: str, now_ns: int) -> Response:
        return self._tracking(params, now_ns, binary=True)

    def _cmd_tx(self, params: str, now_ns: int) -> Response:
        return self._tracking(params, now_ns, binary=False)

    def enabled_handles(self) -> Sequence[int]:
        return [n for n in self._visible_handles() if self.handles[n].enabled]
