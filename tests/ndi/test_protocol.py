"""Framing: CRC16 vectors, command encoding and parsing, the streaming reply reader."""

from __future__ import annotations

import struct

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from hw.ndi.errors import NdiUsageError
from hw.ndi.protocol import (
    NEED_DATA,
    BinaryReply,
    Command,
    CommandReader,
    ErrorReply,
    Garbage,
    Okay,
    ReplyReader,
    ResetReply,
    TextReply,
    crc16,
    encode_binary_reply,
    encode_command,
    encode_text_reply,
    parse_command,
)

# The fact sheet's vectors (string -> CRC16).
CRC_VECTORS = {
    "123456789": 0xBB3D, "INIT:": 0xE3A5, "OKAY": 0xA896, "RESET": 0xBE6F, "VER:0": 0x65EE,
    "D.001.008": 0x55D4, "1": 0xD4C1, "Testing!": 0xA81C, "00": 0x1414, "010A001": 0xC1B5,
    "040A01F0B01F0C01F0D01F": 0x2DDB, "ERROR0C": 0x4E42, "ERROR01": 0x6BC2, "APIREV:": 0x443E,
    "PHSR:02": 0xE17E, "PINIT:0A": 0xD5EB, "PENA:0AD": 0xAD1E, "TSTART:": 0x5423,
    "TSTOP:": 0x2C14, "BX:0801": 0x00EC, "TX:0801": 0xC19B, "COMM:50000": 0x0048,
}  # fmt: skip


@pytest.mark.parametrize(("text", "expected"), CRC_VECTORS.items())
def test_crc16_matches_the_guide(text: str, expected: int) -> None:
    assert crc16(text.encode()) == expected


def test_crc16_is_incremental() -> None:
    assert crc16(b"6789", crc16(b"12345")) == 0xBB3D


@pytest.mark.parametrize(
    ("name", "params", "wire"),
    [("INIT", "", b"INIT:E3A5\r"), ("PENA", "0AD", b"PENA:0ADAD1E\r"),
     ("BX", "0801", b"BX:080100EC\r"), ("comm", "50000", b"COMM:500000048\r")],
)  # fmt: skip
def test_encode_command_golden_bytes(name: str, params: str, wire: bytes) -> None:
    assert encode_command(name, params) == wire


@pytest.mark.parametrize(("name", "params"), [("IN IT", ""), ("INIT", "a\rb"), ("PVWR", "é")])
def test_encode_command_rejects_what_cannot_go_on_the_wire(name: str, params: str) -> None:
    with pytest.raises(NdiUsageError):
        encode_command(name, params)


def test_parse_command_formats_and_crc() -> None:
    assert parse_command(b"INIT:E3A5") == Command("INIT", "")
    assert parse_command(b"pinit:0aD5EB") == Command(
        "PINIT", "0a", crc_ok=False
    )  # CRC of "pinit:0a"
    assert parse_command(b"PINIT:0AD5EB") == Command("PINIT", "0A")
    assert parse_command(b"BX:0801FFFF").crc_ok is False
    assert parse_command(b"BEEP 2") == Command("BEEP", "2")  # format 2: no CRC
    assert parse_command(b"INIT") == Command("INIT", "")
    assert parse_command(b"") is None
    assert parse_command(b"\xff\xfe").error == 0x01
    assert parse_command(b"BX:08").error == 0x03


def test_command_reader_splits_at_cr_in_any_chunking() -> None:
    stream = encode_command("INIT") + encode_command("PHSR", "02") + b"BEEP 1\r"
    for size in (1, 2, 5, len(stream)):
        reader = CommandReader()
        commands = []
        for i in range(0, len(stream), size):
            commands += reader.feed(stream[i : i + size])
        assert [c.name for c in commands] == ["INIT", "PHSR", "BEEP"]


def _events(reader: ReplyReader) -> list:
    events = []
    while (event := reader.next_event()) is not NEED_DATA:
        events.append(event)
    return events


def test_reader_classifies_text_replies() -> None:
    reader = ReplyReader()
    reader.feed(b"OKAYA896\rERROR0C4E42\rRESETBE6F\rD.001.00855D4\r")
    assert _events(reader) == [Okay(), ErrorReply(0x0C), ResetReply(), TextReply("D.001.008")]
    assert ErrorReply(0x0C).meaning.startswith("command is invalid")


def test_reader_binary_reply_with_cr_inside() -> None:
    body = (b"\x01\x0a\x01" + struct.pack("<8f", 1, 0, 0, 0, 13.0, 0.0, 0.0, 0.1)
            + struct.pack("<II", 0x0D0D, 13) + b"\r\x00")  # fmt: skip
    wire = encode_binary_reply(body)
    assert wire[:2] == b"\xc4\xa5" and b"\r" in wire
    reader = ReplyReader()
    reader.feed(wire + b"OKAYA896\r")
    assert _events(reader) == [BinaryReply(body), Okay()]


def test_reader_waits_for_more_and_reports_garbage() -> None:
    reader = ReplyReader()
    reader.feed(b"OKAYA8")
    assert reader.next_event() is NEED_DATA
    reader.feed(b"96\r")
    assert reader.next_event() == Okay()
    reader.feed(b"OKAYA897\r")  # wrong CRC
    event = reader.next_event()
    assert isinstance(event, Garbage) and event.crc_mismatch


def test_reader_finds_a_reply_after_garbage_without_cr() -> None:
    reader = ReplyReader()
    reader.feed(b"\x00\x93zzOKAYA896\r")
    events = _events(reader)
    assert isinstance(events[0], Garbage) and events[-1] == Okay()


def test_resync_frees_a_reply_trapped_behind_a_cut_binary_reply() -> None:
    cut = encode_binary_reply(b"\x04" + b"\x0a\x04" * 4 + b"\x00\x00")[:8]  # header + 2 bytes
    reader = ReplyReader()
    reader.feed(cut + b"OKAYA896\r")
    assert reader.next_event() is NEED_DATA  # waiting for the announced body
    assert isinstance(reader.resync(), Garbage)
    assert Okay() in _events(reader)


# ------------------------------------------------------------------------ properties

text_bodies = st.text(
    alphabet=st.characters(min_codepoint=0x20, max_codepoint=0x7E) | st.just("\n"),
    min_size=1,
    max_size=80,
)
_record = st.sampled_from([(0x01, 40), (0x02, 8), (0x04, 0)]).flatmap(
    lambda kind: st.binary(min_size=kind[1], max_size=kind[1]).map(
        lambda payload: bytes([0x0A, kind[0]]) + payload
    )
)
# Well-formed BX bodies with arbitrary field bytes (CRs, C4 A5 and all).
bx_bodies = st.lists(_record, max_size=5).flatmap(
    lambda records: st.binary(min_size=2, max_size=2).map(
        lambda status: bytes([len(records)]) + b"".join(records) + status
    )
)
valid_replies = st.one_of(
    text_bodies.map(encode_text_reply),
    bx_bodies.map(encode_binary_reply),
)
garbage = st.one_of(
    st.binary(max_size=40),
    valid_replies.flatmap(lambda r: st.integers(1, len(r) - 1).map(lambda n: r[:n])),  # cut
)
segments = st.lists(st.tuples(garbage, valid_replies), max_size=6)


def _read_all(stream: bytes, chunks: list[int]) -> list:
    reader = ReplyReader()
    events, position = [], 0
    for size in chunks:
        reader.feed(stream[position : position + size])
        position += size
        events += _events(reader)
    reader.feed(stream[position:])
    events += _events(reader)
    while reader.buffered:  # end of input: give up on whatever is incomplete
        reader.resync()
        events += _events(reader)
    return events


def _as_reply(wire: bytes):
    reader = ReplyReader()
    reader.feed(wire)
    return reader.next_event()


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400), st.lists(st.integers(1, 50), max_size=20))
def test_reader_never_raises_on_arbitrary_bytes(data: bytes, chunks: list[int]) -> None:
    for event in _read_all(data, chunks):
        assert isinstance(event, Garbage | Okay | ErrorReply | ResetReply | TextReply | BinaryReply)


@settings(max_examples=300, deadline=None)
@given(segments, st.lists(st.integers(1, 64), max_size=30))
@example([(b"", encode_text_reply("OKAY"))], [1] * 9)
@example([(b"\xc4", encode_binary_reply(b"\x00\x00\x00"))], [])
@example([(b"OKAYA89", encode_text_reply("OKAY"))], [3])
@example([(b"\xc4\xa5\x04\x00/\xd3", encode_binary_reply(b"\x00\x00\x00"))], [])
@example([(b"\xc4\xa5\x07\x00/#", encode_binary_reply(b"\x00\x00\x00"))], [])
def test_no_valid_reply_after_garbage_is_lost(segments: list, chunks: list[int]) -> None:
    stream = b"".join(g + r for g, r in segments)
    expected = [_as_reply(reply) for _, reply in segments]
    got = [e for e in _read_all(stream, chunks) if not isinstance(e, Garbage)]
    # Every reply comes out, in order; garbage may (with a 2^-16 CRC chance) add one, never
    # remove one.
    it = iter(got)
    assert all(any(e == g for g in it) for e in expected)


@settings(max_examples=200, deadline=None)
@given(st.lists(valid_replies, min_size=1, max_size=8))
def test_whole_split_and_byte_at_a_time_agree(replies: list[bytes]) -> None:
    stream = b"".join(replies)
    whole = _read_all(stream, [])
    assert whole == [_as_reply(r) for r in replies]
    assert _read_all(stream, [1] * len(stream)) == whole
    assert _read_all(stream, [len(stream) // 2]) == whole
