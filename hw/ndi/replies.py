"""Typed NDI reply bodies: decoders for the driver, encoders for the simulator.

Every decoder takes the body a `ReplyReader` returned (CRC already checked) and raises
`NdiProtocolError` naming the field and the value when the content is malformed. Every encoder
is the exact inverse, so `decode_x(encode_x(v)) == v`. Status words are unsigned, as on the
wire. Quaternions stay scalar-first here, as on the wire; the driver converts them.
"""

from __future__ import annotations

import enum
import re
import struct
from collections.abc import Sequence
from dataclasses import dataclass

from hw.ndi.errors import NdiProtocolError


class HandleStatus(enum.IntEnum):
    """Per-handle status byte of a BX reply (and the TX equivalents)."""

    VALID = 0x01
    MISSING = 0x02
    DISABLED = 0x04


class PortStatus(enum.IntFlag):
    """Port status word (u32) of BX/TX/PHINF replies."""

    OCCUPIED = 1 << 0
    GPIO1 = 1 << 1
    GPIO2 = 1 << 2
    GPIO3 = 1 << 3
    INITIALISED = 1 << 4
    ENABLED = 1 << 5
    OUT_OF_VOLUME = 1 << 6
    PARTIALLY_OUT_OF_VOLUME = 1 << 7
    BROKEN_SENSOR = 1 << 8
    SHORTED_SENSOR = 1 << 10
    SIGNAL_TOO_LARGE = 1 << 11
    PROCESSING_EXCEPTION = 1 << 12


class SystemStatus(enum.IntFlag):
    """System status word (u16) that ends BX/TX replies."""

    HARDWARE_CHANGE = 1 << 5
    PORT_OCCUPIED = 1 << 6
    PORT_UNOCCUPIED = 1 << 7
    DIAGNOSTIC_PENDING = 1 << 8
    CONFIGURATION_CHANGE = 1 << 10


@dataclass(frozen=True, slots=True)
class HandleRecord:
    """One handle of a BX/TX reply.

    `rotation_wxyz` (unit quaternion, scalar first), `translation_mm` and `error_mm` (the RMS
    fit error) are None unless `status` is VALID; `port_status` and `frame` are None when it is
    DISABLED.
    """

    handle: int
    status: HandleStatus
    rotation_wxyz: tuple[float, float, float, float] | None = None
    translation_mm: tuple[float, float, float] | None = None
    error_mm: float | None = None
    port_status: int | None = None
    frame: int | None = None


@dataclass(frozen=True, slots=True)
class TrackingReply:
    """A whole BX or TX reply: the handles in the order sent, then the system status."""

    handles: tuple[HandleRecord, ...]
    system_status: int


# ------------------------------------------------------------------------------------- BX

_VALID = struct.Struct("<BB8fII")
_MISSING = struct.Struct("<BBII")
_DISABLED = struct.Struct("<BB")


def encode_bx(reply: TrackingReply) -> bytes:
    """The body of a BX reply (pass it to `protocol.encode_binary_reply` for the frame)."""
    parts = [struct.pack("<B", len(reply.handles))]
    for record in reply.handles:
        if record.status is HandleStatus.VALID:
            assert record.rotation_wxyz and record.translation_mm and record.error_mm is not None
            parts.append(
                _VALID.pack(
                    record.handle,
                    record.status,
                    *record.rotation_wxyz,
                    *record.translation_mm,
                    record.error_mm,
                    record.port_status,
                    record.frame,
                )
            )
        elif record.status is HandleStatus.MISSING:
            parts.append(
                _MISSING.pack(record.handle, record.status, record.port_status, record.frame)
            )
        else:
            parts.append(_DISABLED.pack(record.handle, record.status))
    parts.append(struct.pack("<H", reply.system_status))
    return b"".join(parts)


def decode_bx(body: bytes) -> TrackingReply:
    """Decode a BX body (reply option 0001, optionally with 0800) into a `TrackingReply`."""
    if len(body) < 3:
        raise NdiProtocolError(f"BX body of {len(body)} bytes is too short (at least 3)")
    count = body[0]
    offset = 1
    records = []
    for index in range(count):
        if offset + 2 > len(body) - 2:
            raise NdiProtocolError(f"BX body ends inside handle {index + 1} of {count}")
        handle, status = body[offset], body[offset + 1]
        if status == HandleStatus.VALID:
            layout = _VALID
        elif status == HandleStatus.MISSING:
            layout = _MISSING
        elif status == HandleStatus.DISABLED:
            layout = _DISABLED
        else:
            raise NdiProtocolError(f"BX handle {handle:02X}: unknown status byte 0x{status:02X}")
        if offset + layout.size > len(body) - 2:
            raise NdiProtocolError(f"BX body ends inside handle {handle:02X} ({index + 1}/{count})")
        fields = layout.unpack_from(body, offset)
        offset += layout.size
        if layout is _VALID:
            records.append(
                HandleRecord(
                    handle,
                    HandleStatus.VALID,
                    rotation_wxyz=fields[2:6],
                    translation_mm=fields[6:9],
                    error_mm=fields[9],
                    port_status=fields[10],
                    frame=fields[11],
                )
            )
        elif layout is _MISSING:
            records.append(
                HandleRecord(handle, HandleStatus.MISSING, port_status=fields[2], frame=fields[3])
            )
        else:
            records.append(HandleRecord(handle, HandleStatus.DISABLED))
    if offset != len(body) - 2:
        raise NdiProtocolError(
            f"BX body has {len(body) - 2 - offset} unexpected bytes after {count} handles"
        )
    (system_status,) = struct.unpack_from("<H", body, offset)
    return TrackingReply(tuple(records), system_status)


# ------------------------------------------------------------------------------------- TX
# Fixed-point text fields: quaternion components and the error as sign + 5 digits (X.XXXX),
# translations as sign + 6 digits (XXXX.XX mm), statuses and frames in hex.


def _fixed(value: float, digits: int, scale: int) -> str:
    scaled = round(value * scale)
    limit = 10**digits - 1
    scaled = max(-limit, min(limit, scaled))
    return f"{'-' if scaled < 0 else '+'}{abs(scaled):0{digits}d}"


def _parse_fixed(text: str, scale: int, field: str) -> float:
    if len(text) < 2 or text[0] not in "+-" or not text[1:].isdigit():
        raise NdiProtocolError(f"TX field {field}: {text!r} is not a signed fixed-point number")
    return int(text) / scale


def _parse_hex(text: str, field: str) -> int:
    try:
        return int(text, 16)
    except ValueError:
        raise NdiProtocolError(f"TX field {field}: {text!r} is not hexadecimal") from None


def encode_tx(reply: TrackingReply) -> str:
    """The body of a TX:0801 reply, fields rounded to the wire's fixed-point resolution."""
    lines = [f"{len(reply.handles):02X}"]
    for record in reply.handles:
        head = f"{record.handle:02X}"
        if record.status is HandleStatus.VALID:
            assert record.rotation_wxyz and record.translation_mm and record.error_mm is not None
            quaternion = "".join(_fixed(q, 5, 10_000) for q in record.rotation_wxyz)
            translation = "".join(_fixed(t, 6, 100) for t in record.translation_mm)
            lines.append(
                f"{head}{quaternion}{translation}{_fixed(record.error_mm, 5, 10_000)}"
                f"{record.port_status:08X}{record.frame:08X}\n"
            )
        elif record.status is HandleStatus.MISSING:
            lines.append(f"{head}MISSING{record.port_status:08X}{record.frame:08X}\n")
        else:
            lines.append(f"{head}DISABLED\n")
    lines.append(f"{reply.system_status:04X}")
    return "".join(lines)


_TX_VALID = 2 + 4 * 6 + 3 * 7 + 6 + 8 + 8


def decode_tx(text: str) -> TrackingReply:
    """Decode a TX:0801 body (count, a line per handle, system status)."""
    lines = text.split("\n")
    if len(lines[0]) < 2:
        raise NdiProtocolError(f"TX reply {text[:20]!r} does not start with a handle count")
    count = _parse_hex(lines[0][:2], "handle count")
    lines = [lines[0][2:], *lines[1:]]
    if len(lines) != count + 1:
        raise NdiProtocolError(f"TX reply announces {count} handles but has {len(lines) - 1}")
    records = []
    for line in lines[:-1]:
        handle = _parse_hex(line[:2], "handle")
        rest = line[2:]
        if rest.startswith("MISSING") and len(rest) == 7 + 16:
            records.append(
                HandleRecord(
                    handle,
                    HandleStatus.MISSING,
                    port_status=_parse_hex(rest[7:15], "port status"),
                    frame=_parse_hex(rest[15:23], "frame"),
                )
            )
        elif rest == "DISABLED":
            records.append(HandleRecord(handle, HandleStatus.DISABLED))
        elif len(line) == _TX_VALID:
            q = tuple(_parse_fixed(rest[i : i + 6], 10_000, "quaternion") for i in range(0, 24, 6))
            t = tuple(_parse_fixed(rest[i : i + 7], 100, "translation") for i in range(24, 45, 7))
            records.append(
                HandleRecord(
                    handle,
                    HandleStatus.VALID,
                    rotation_wxyz=q,  # type: ignore[arg-type]
                    translation_mm=t,  # type: ignore[arg-type]
                    error_mm=_parse_fixed(rest[45:51], 10_000, "error"),
                    port_status=_parse_hex(rest[51:59], "port status"),
                    frame=_parse_hex(rest[59:67], "frame"),
                )
            )
        else:
            raise NdiProtocolError(
                f"TX handle line {line!r} is neither valid, MISSING nor DISABLED"
            )
    if len(lines[-1]) != 4:
        raise NdiProtocolError(f"TX system status {lines[-1]!r} is not 4 hex digits")
    return TrackingReply(tuple(records), _parse_hex(lines[-1], "system status"))


# ---------------------------------------------------------------------------- PHSR / PHINF


@dataclass(frozen=True, slots=True)
class HandleState:
    """One entry of a PHSR reply: a port handle and its 3-hex-digit status."""

    handle: int
    status: int


def encode_phsr(entries: Sequence[HandleState]) -> str:
    return f"{len(entries):02X}" + "".join(f"{e.handle:02X}{e.status:03X}" for e in entries)


def decode_phsr(text: str) -> tuple[HandleState, ...]:
    """Decode PHSR: a 2-hex count, then 5 characters (handle, status) per handle."""
    try:
        count = int(text[:2], 16)
    except ValueError:
        raise NdiProtocolError(f"PHSR reply {text!r} does not start with a hex count") from None
    if len(text) != 2 + 5 * count:
        raise NdiProtocolError(f"PHSR reply {text!r} announces {count} handles: wrong length")
    entries = []
    for i in range(count):
        chunk = text[2 + 5 * i : 7 + 5 * i]
        try:
            entries.append(HandleState(int(chunk[:2], 16), int(chunk[2:], 16)))
        except ValueError:
            raise NdiProtocolError(f"PHSR entry {chunk!r} is not hexadecimal") from None
    return tuple(entries)


@dataclass(frozen=True, slots=True)
class ToolInfo:
    """PHINF option 0001: what the tool's SROM says about it."""

    tool_type: str  # 8 characters
    manufacturer: str  # 12 characters
    revision: str  # 3 characters
    serial: str  # 8 hex characters
    port_status: int  # 2 hex characters

    def __post_init__(self) -> None:
        for name, width in (("tool_type", 8), ("manufacturer", 12), ("revision", 3)):
            if len(getattr(self, name)) != width:
                raise NdiProtocolError(f"PHINF {name} must be {width} characters")
        if len(self.serial) != 8:
            raise NdiProtocolError("PHINF serial must be 8 characters")


_PHINF_0001 = 8 + 12 + 3 + 8 + 2
UNOCCUPIED = "UNOCCUPIED"


def encode_phinf(info: ToolInfo) -> str:
    return f"{info.tool_type}{info.manufacturer}{info.revision}{info.serial}{info.port_status:02X}"


def decode_phinf(text: str) -> ToolInfo | None:
    """Decode PHINF option 0001; None when the port is UNOCCUPIED."""
    if text == UNOCCUPIED:
        return None
    if len(text) != _PHINF_0001:
        raise NdiProtocolError(
            f"PHINF 0001 reply {text!r} has {len(text)} characters, expected {_PHINF_0001}"
        )
    try:
        port_status = int(text[31:33], 16)
    except ValueError:
        raise NdiProtocolError(f"PHINF port status {text[31:33]!r} is not hexadecimal") from None
    return ToolInfo(text[:8], text[8:20], text[20:23], text[23:31], port_status)


# ------------------------------------------------------------------------------ VER / APIREV

_APIREV = re.compile(r"^[A-Z]\.\d{3}\.\d{3}$")


def encode_ver(lines: Sequence[str]) -> str:
    return "\n".join(lines)


def decode_ver(text: str) -> tuple[str, ...]:
    """VER: the firmware's description, one line per LF (trailing empty lines dropped)."""
    return tuple(text.rstrip("\n").split("\n"))


def decode_apirev(text: str) -> str:
    """APIREV, e.g. ``D.001.008``: the family letter (D = Aurora), major and minor revision."""
    if not _APIREV.match(text):
        raise NdiProtocolError(f"APIREV reply {text!r} is not of the form X.nnn.nnn")
    return text
