"""NDI Combined API framing, sans-I/O: CRC16, commands, and a streaming reply reader.

Nothing here touches a port, a thread or a clock. The driver feeds received bytes into a
`ReplyReader` and takes typed events out; the simulator feeds received bytes into a
`CommandReader` and takes `Command`s out. Typed reply bodies (BX, TX, PHSR, ...) are decoded
and encoded in `hw.ndi.replies`.

Wire facts (NDI's Aurora API Guide; the repository's summary is ``docs/ndi-protocol.md``):
- command, format 1: ``NAME:params`` + CRC16 (4 uppercase hex) + CR, the CRC covering
  everything before it, the colon included (``INIT:E3A5``); format 2: ``NAME params`` + CR, no
  CRC (typed by hand);
- text reply: body + CRC16 (4 hex) + CR, lines separated by LF inside, CR only at the end;
- binary reply (BX only): ``C4 A5`` | body length (u16 LE) | header CRC (u16 LE, over those
  four bytes) | body | body CRC (u16 LE), never terminated by CR (0x0D occurs inside floats),
  so a reply is told binary or text by its first two bytes; an error answer to BX is text;
- CRC16 is CRC-16/ARC: reflected polynomial 0xA001, initial value 0, no final XOR (the check
  value of ``123456789`` is 0xBB3D).
"""

from __future__ import annotations

import struct
import sys
from dataclasses import dataclass
from typing import Final

from hw.ndi.errors import NdiUsageError, error_meaning

BX_START: Final = b"\xc4\xa5"
BX_HEADER_SIZE: Final = 6  # start sequence, body length, header CRC
# The largest body a BX reply can carry: 255 handles of 42 bytes, count and system status.
BX_MAX_BODY: Final = 1 + 255 * 42 + 2
# The longest text reply we accept before calling the bytes garbage (VER is ~200 characters,
# TX ~70 per handle).
TEXT_MAX: Final = 32 * 1024
COMMAND_MAX: Final = 1024
# COMM's first parameter: the code of each baud rate the Aurora supports.
BAUD_CODES: Final = {9600: "0", 14400: "1", 19200: "2", 38400: "3", 57600: "4", 115200: "5",
                     921600: "6", 230400: "A"}  # fmt: skip


def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
        table.append(crc)
    return tuple(table)


_CRC_TABLE: Final = _crc_table()


def _crc_word_table() -> tuple[int, ...]:
    # The register after shifting in 16 bits at once: crc(w) = T[w] for a 16-bit register w.
    table = _CRC_TABLE
    return tuple(table[(table[w & 0xFF] ^ (w >> 8)) & 0xFF] ^ (table[w & 0xFF] >> 8)
                 for w in range(1 << 16))  # fmt: skip


_CRC_WORD_TABLE: Final = _crc_word_table()


def crc16(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC-16/ARC as NDI uses it: reflected polynomial 0xA001, initial value 0, no final XOR.

    Two bytes per step through a 65536-entry table (twice as fast as the byte table).

    >>> f"{crc16(b'INIT:'):04X}"
    'E3A5'
    """
    view = memoryview(data).cast("B")
    even = len(view) & ~1
    table = _CRC_WORD_TABLE
    for word in view[:even].cast("H") if sys.byteorder == "little" else ():
        crc = table[crc ^ word]
    start = even if sys.byteorder == "little" else 0
    byte_table = _CRC_TABLE
    for byte in view[start:]:
        crc = (crc >> 8) ^ byte_table[(crc ^ byte) & 0xFF]
    return crc


def encode_command(name: str, params: str = "") -> bytes:
    """A format-1 command: ``NAME:params`` + CRC16 + CR, e.g. ``INIT:E3A5\\r``."""
    if not name.isalnum() or not name.isascii():
        raise NdiUsageError(f"command name must be ASCII letters/digits, got {name!r}")
    if not params.isascii() or "\r" in params or "\n" in params:
        raise NdiUsageError(f"command parameters must be one line of ASCII, got {params!r}")
    head = f"{name.upper()}:{params}".encode("ascii")
    return head + f"{crc16(head):04X}\r".encode("ascii")


def encode_text_reply(body: str) -> bytes:
    """A text reply on the wire: body + CRC16 (4 uppercase hex) + CR."""
    raw = body.encode("ascii")
    return raw + f"{crc16(raw):04X}\r".encode("ascii")


def encode_binary_reply(body: bytes) -> bytes:
    """A BX-style binary reply: start sequence, length and header CRC, body, body CRC."""
    if len(body) > 0xFFFF:
        raise NdiUsageError(f"binary reply body is {len(body)} bytes, at most 65535 fit")
    header = BX_START + struct.pack("<H", len(body))
    return header + struct.pack("<H", crc16(header)) + body + struct.pack("<H", crc16(body))


# ---------------------------------------------------------------------------------- replies


@dataclass(frozen=True, slots=True)
class Okay:
    """The reply ``OKAY``."""


@dataclass(frozen=True, slots=True)
class ErrorReply:
    """The reply ``ERRORxx``: the device refused the command."""

    code: int

    @property
    def meaning(self) -> str:
        return error_meaning(self.code)


@dataclass(frozen=True, slots=True)
class ResetReply:
    """``RESET``: sent by the device after power-up, a serial break or ``RESET 1``."""


@dataclass(frozen=True, slots=True)
class TextReply:
    """Any other text reply, CRC checked; its meaning depends on the command (see `replies`)."""

    text: str


@dataclass(frozen=True, slots=True)
class BinaryReply:
    """A binary (BX) reply body, both CRCs checked."""

    body: bytes


@dataclass(frozen=True, slots=True)
class Garbage:
    """Bytes that form no valid reply (noise, a corrupted or cut reply), and why."""

    data: bytes
    reason: str
    crc_mismatch: bool = False


class _NeedData:
    def __repr__(self) -> str:
        return "NEED_DATA"


NEED_DATA: Final = _NeedData()

Reply = Okay | ErrorReply | ResetReply | TextReply | BinaryReply
Event = Reply | Garbage


def classify_text(text: str) -> Okay | ErrorReply | ResetReply | TextReply:
    """Tell the replies that mean the same for every command from the command-specific ones."""
    if text == "OKAY":
        return Okay()
    if text == "RESET":
        return ResetReply()
    if len(text) == 7 and text.startswith("ERROR"):
        try:
            return ErrorReply(int(text[5:], 16))
        except ValueError:
            pass
    return TextReply(text)


def _is_text_byte(byte: int) -> bool:
    return byte == 0x0A or 0x20 <= byte <= 0x7E


def _is_hex_digit(byte: int) -> bool:
    return 0x30 <= byte <= 0x39 or 0x41 <= byte <= 0x46


_BX_RECORD_SIZES: Final = {0x01: 42, 0x02: 10, 0x04: 2}


def bx_layout_ok(body: bytes) -> bool:
    """Whether `body` is laid out as a BX body: a handle count, then per handle a handle byte,
    a status byte (01 valid, 02 missing, 04 disabled) and that status's fields, then a u16."""
    if len(body) < 3:
        return False
    offset = 1
    for _ in range(body[0]):
        if offset + 2 > len(body) - 2:
            return False
        size = _BX_RECORD_SIZES.get(body[offset + 1])
        if size is None:
            return False
        offset += size
    return offset == len(body) - 2


class ReplyReader:
    """Turns a byte stream from the device into replies, hunting through garbage.

    Feed bytes as they arrive with `feed`; call `next_event` until it returns `NEED_DATA`.
    A reply is binary when it starts with ``C4 A5`` (then the length field says where it ends,
    and CRs inside it mean nothing), text otherwise (it ends at CR). Bytes that cannot be part
    of a valid reply come out as `Garbage`, and the search resumes at the earliest byte where a
    valid reply could still start, so a good reply that follows garbage is never lost. The
    result does not depend on how the bytes were chunked.

    The reader never raises on any input. A bogus binary header that passes its CRC (a reply
    cut short, then another) makes the reader wait for the declared length; `resync` (called
    by the driver after a time-out) gives up on it and looks for replies in what follows.
    """

    def __init__(self) -> None:
        self._buffer = bytearray()

    def feed(self, data: bytes | bytearray | memoryview) -> None:
        self._buffer += data

    @property
    def buffered(self) -> int:
        """Bytes received and not yet returned as an event."""
        return len(self._buffer)

    def clear(self) -> None:
        """Forget everything buffered (after draining the line)."""
        self._buffer.clear()

    def resync(self) -> Garbage | None:
        """Give up on an incomplete reply at the front: drop its first byte as garbage, so that
        the next `next_event` looks for replies in the bytes after it."""
        if not self._buffer:
            return None
        return self._drop(1, "incomplete reply abandoned")

    def next_event(self) -> Event | _NeedData:
        buffer = self._buffer
        if not buffer:
            return NEED_DATA
        if buffer[0] == 0xC4 and (len(buffer) == 1 or buffer[1] == 0xA5):
            return self._next_binary()
        start = buffer.find(BX_START)
        end = buffer.find(b"\r")
        if start != -1 and (end == -1 or start < end):
            # No CR before a possible binary start: what precedes it can end no text reply.
            return self._drop(start, "bytes before a binary reply")
        if end == -1:
            if len(buffer) > TEXT_MAX:
                return self._drop(len(buffer) - 1, "text without CR longer than any reply")
            return NEED_DATA
        return self._next_text(end)

    def _next_binary(self) -> Event | _NeedData:
        buffer = self._buffer
        if len(buffer) < BX_HEADER_SIZE:
            return NEED_DATA
        length, header_crc = struct.unpack_from("<HH", buffer, 2)
        if crc16(buffer[:4]) != header_crc:
            return self._drop(1, "binary header CRC mismatch", crc_mismatch=True)
        if length > BX_MAX_BODY or length % 2 == 0:
            # A BX body is a count, 2/10/42 bytes per handle and a u16 status: odd, always.
            return self._drop(1, f"binary body length {length} is not a BX body's")
        total = BX_HEADER_SIZE + length + 2
        if len(buffer) < total:
            return NEED_DATA
        body = bytes(buffer[BX_HEADER_SIZE : BX_HEADER_SIZE + length])
        (body_crc,) = struct.unpack_from("<H", buffer, BX_HEADER_SIZE + length)
        if crc16(body) != body_crc:
            # Drop only the first byte: a valid reply may start inside what looked like a body.
            return self._drop(1, "binary body CRC mismatch", crc_mismatch=True)
        if not bx_layout_ok(body):
            # CRCs can pass by construction on a cut header followed by another reply (a CRC'd
            # block followed by zeros has a zero CRC): the layout tells such frames apart.
            return self._drop(1, "binary body is not laid out as a BX reply")
        del buffer[:total]
        return BinaryReply(body)

    def _next_text(self, end: int) -> Event:
        buffer = self._buffer
        # A text reply is printable ASCII and LF: it can start no earlier than the last byte
        # outside that set. Look for the earliest start whose CRC checks.
        first = end - 1
        while first >= 0 and _is_text_byte(buffer[first]):
            first -= 1
        first += 1
        crc_field = buffer[end - 4 : end]
        if end - first < 5 or not all(_is_hex_digit(b) for b in crc_field):
            return self._drop(end + 1, "text reply without a CRC")
        expected = int(crc_field, 16)
        for start in range(first, end - 4):
            if crc16(buffer[start : end - 4]) == expected:
                if start > 0:
                    return self._drop(start, "bytes before a text reply")
                text = buffer[: end - 4].decode("ascii")
                del buffer[: end + 1]
                return classify_text(text)
        return self._drop(end + 1, "text reply CRC mismatch", crc_mismatch=True)

    def _drop(self, count: int, reason: str, crc_mismatch: bool = False) -> Garbage:
        data = bytes(self._buffer[:count])
        del self._buffer[:count]
        return Garbage(data, reason, crc_mismatch)


# ---------------------------------------------------------------------------------- commands


@dataclass(frozen=True, slots=True)
class Command:
    """A command as the device receives it.

    `name` is upper-cased; `params` keep their case (ECHO returns them as sent; everything
    else compares them upper-cased). `crc_ok` is False for a format-1 command whose CRC does
    not match; `error` is set (an ERRORxx code) for a line that is not a command at all.
    """

    name: str
    params: str
    crc_ok: bool = True
    error: int | None = None


class CommandReader:
    """The device side of the line: splits received bytes into `Command`s at CR."""

    def __init__(self) -> None:
        self._buffer = bytearray()

    def feed(self, data: bytes | bytearray | memoryview) -> list[Command]:
        self._buffer += data
        commands = []
        while (end := self._buffer.find(b"\r")) != -1:
            line = bytes(self._buffer[:end])
            del self._buffer[: end + 1]
            command = parse_command(line)
            if command is not None:
                commands.append(command)
        if len(self._buffer) > COMMAND_MAX:
            self._buffer.clear()
            commands.append(Command("", "", error=0x02))
        return commands

    def clear(self) -> None:
        self._buffer.clear()


def parse_command(line: bytes) -> Command | None:
    """One command line without its CR, in format 1 or 2; None for an empty line."""
    line = line.strip(b"\n")
    if not line:
        return None
    if len(line) > COMMAND_MAX:
        return Command("", "", error=0x02)
    try:
        text = line.decode("ascii")
    except UnicodeDecodeError:
        return Command("", "", error=0x01)
    colon, space = text.find(":"), text.find(" ")
    if colon != -1 and (space == -1 or colon < space):
        name, rest = text[:colon], text[colon + 1 :]
        if len(rest) < 4:
            return Command(name.upper(), rest, error=0x03)
        crc_field = rest[-4:]
        try:
            crc_ok = int(crc_field, 16) == crc16(line[:-4])
        except ValueError:
            crc_ok = False
        return Command(name.upper(), rest[:-4], crc_ok=crc_ok)
    if space != -1:
        return Command(text[:space].upper(), text[space + 1 :])
    return Command(text.upper(), "")
