"""Typed reply bodies: golden bytes, round trips, malformed input, unsigned statuses."""

from __future__ import annotations

import contextlib
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hw.ndi.errors import NdiProtocolError
from hw.ndi.protocol import encode_binary_reply
from hw.ndi.replies import (
    HandleRecord,
    HandleState,
    HandleStatus,
    PortStatus,
    ToolInfo,
    TrackingReply,
    decode_apirev,
    decode_bx,
    decode_phinf,
    decode_phsr,
    decode_tx,
    decode_ver,
    encode_bx,
    encode_phinf,
    encode_phsr,
    encode_tx,
    encode_ver,
)


def test_bx_golden_bytes_one_valid_tool() -> None:
    record = HandleRecord(
        0x0A, HandleStatus.VALID, (1.0, 0.0, 0.0, 0.0), (10.0, -20.0, -250.0), 0.125, 0x31, 0x1234
    )
    body = encode_bx(TrackingReply((record,), 0x0000))
    expected = (
        b"\x01\x0a\x01"
        + struct.pack("<8f", 1, 0, 0, 0, 10, -20, -250, 0.125)
        + struct.pack("<II", 0x31, 0x1234)
        + b"\x00\x00"
    )
    assert body == expected
    assert len(body) == 1 + 42 + 2
    wire = encode_binary_reply(body)
    assert wire[:4] == b"\xc4\xa5" + struct.pack("<H", len(body))


def test_bx_four_tools_over_128_bytes_and_unsigned_status() -> None:
    records = tuple(
        HandleRecord(
            0x0A + i,
            HandleStatus.VALID,
            (0.5, 0.5, 0.5, 0.5),
            (1.0, 2.0, 3.0),
            0.1,
            0xFFFFFFB1,
            0xFFFFFFFF - i,
        )
        for i in range(4)
    )
    body = encode_bx(TrackingReply(records, 0xFFFF))
    assert len(body) >= 128
    decoded = decode_bx(body)
    assert decoded.handles[0].port_status == 0xFFFFFFB1  # not sign-extended
    assert decoded.system_status == 0xFFFF
    assert decoded.handles[3].frame == 0xFFFFFFFC


def test_tx_golden_text() -> None:
    reply = TrackingReply(
        (
            HandleRecord(
                0x0A,
                HandleStatus.VALID,
                (1.0, 0.0, -0.5, 0.25),
                (12.34, -5.0, -250.5),
                0.0123,
                0x31,
                0x10,
            ),
            HandleRecord(0x0B, HandleStatus.MISSING, port_status=0x71, frame=0x10),
            HandleRecord(0x0C, HandleStatus.DISABLED),
        ),
        0x0000,
    )
    assert encode_tx(reply) == (
        "03"
        "0A+10000+00000-05000+02500+001234-000500-025050+001230000003100000010\n"
        "0BMISSING0000007100000010\n"
        "0CDISABLED\n"
        "0000"
    )
    assert decode_tx(encode_tx(reply)) == reply


def test_phsr_golden_and_phinf() -> None:
    assert decode_phsr("040A01F0B01F0C01F0D01F")[3] == HandleState(0x0D, 0x01F)
    assert encode_phsr([HandleState(0x0A, 0x001)]) == "010A001"
    assert decode_phsr("00") == ()
    assert decode_phinf("UNOCCUPIED") is None
    info = ToolInfo("0A000000", "NDI         ", "000", "3AC00001", 0x31)
    assert decode_phinf(encode_phinf(info)) == info


@pytest.mark.parametrize(
    ("decoder", "text"),
    [
        (decode_phsr, "02"),
        (decode_phsr, "zz"),
        (decode_phsr, "010AXYZ"),
        (decode_phinf, "short"),
        (decode_apirev, "Aurora"),
        (decode_tx, "01\n0000"),
        (decode_tx, "010A+1\n0000"),
        (decode_tx, ""),
    ],
)
def test_malformed_text_raises_protocol_error(decoder, text: str) -> None:
    with pytest.raises(NdiProtocolError):
        decoder(text)


@pytest.mark.parametrize(
    "body",
    [
        b"",
        b"\x01\x0a",
        b"\x01\x0a\x09\x00\x00",
        b"\x01\x0a\x01" + b"\x00" * 10 + b"\x00\x00",
        b"\x00\x00\x00\x00",
    ],
)
def test_malformed_bx_raises_protocol_error(body: bytes) -> None:
    with pytest.raises(NdiProtocolError):
        decode_bx(body)


@given(st.binary(max_size=300))
def test_bx_decoder_on_any_bytes_raises_only_protocol_errors(body: bytes) -> None:
    with contextlib.suppress(NdiProtocolError):
        decode_bx(body)


@given(st.text(max_size=200))
def test_tx_decoder_on_any_text_raises_only_protocol_errors(text: str) -> None:
    with contextlib.suppress(NdiProtocolError):
        decode_tx(text)


# --------------------------------------------------------------------------- round trips

f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
u32 = st.integers(0, 0xFFFFFFFF)
handles = st.integers(0, 255)


def _records(rotation, translation, error):
    return st.one_of(
        st.builds(
            HandleRecord,
            handles,
            st.just(HandleStatus.VALID),
            st.tuples(rotation, rotation, rotation, rotation),
            st.tuples(translation, translation, translation),
            error,
            u32,
            u32,
        ),
        st.builds(HandleRecord, handles, st.just(HandleStatus.MISSING), port_status=u32, frame=u32),
        st.builds(HandleRecord, handles, st.just(HandleStatus.DISABLED)),
    )


@given(
    st.builds(
        TrackingReply,
        st.lists(_records(f32, f32, f32), max_size=8).map(tuple),
        st.integers(0, 0xFFFF),
    )
)
def test_bx_round_trip(reply: TrackingReply) -> None:
    assert decode_bx(encode_bx(reply)) == reply


# TX carries fixed point: values on its grid survive exactly.
tx_unit = st.integers(-99999, 99999).map(lambda n: n / 10_000)
tx_mm = st.integers(-999999, 999999).map(lambda n: n / 100)


@given(
    st.builds(
        TrackingReply,
        st.lists(_records(tx_unit, tx_mm, tx_unit), max_size=8).map(tuple),
        st.integers(0, 0xFFFF),
    )
)
def test_tx_round_trip(reply: TrackingReply) -> None:
    assert decode_tx(encode_tx(reply)) == reply


@settings(max_examples=50)
@given(st.lists(f32.filter(lambda v: abs(v) < 9000), min_size=3, max_size=3))
def test_tx_quantises_to_its_resolution(translation: list[float]) -> None:
    record = HandleRecord(
        0x0A, HandleStatus.VALID, (1.0, 0.0, 0.0, 0.0), tuple(translation), 0.0, 0x31, 1
    )
    decoded = decode_tx(encode_tx(TrackingReply((record,), 0))).handles[0]
    assert np.allclose(decoded.translation_mm, translation, atol=0.005 + 1e-9)


@given(st.lists(st.builds(HandleState, handles, st.integers(0, 0xFFF)), max_size=20))
def test_phsr_round_trip(entries: list[HandleState]) -> None:
    assert decode_phsr(encode_phsr(entries)) == tuple(entries)


hex8 = st.text("0123456789ABCDEF", min_size=8, max_size=8)
printable = st.characters(min_codepoint=0x20, max_codepoint=0x7E)


@given(
    st.builds(
        ToolInfo,
        st.text(printable, min_size=8, max_size=8),
        st.text(printable, min_size=12, max_size=12),
        st.text(printable, min_size=3, max_size=3),
        hex8,
        st.integers(0, 0xFF),
    )
)
def test_phinf_round_trip(info: ToolInfo) -> None:
    assert decode_phinf(encode_phinf(info)) == info


@given(st.lists(st.text(printable, min_size=1, max_size=40), min_size=1, max_size=8))
def test_ver_round_trip(lines: list[str]) -> None:
    assert decode_ver(encode_ver(lines)) == tuple(lines)


def test_apirev_and_status_flags() -> None:
    assert decode_apirev("D.001.008") == "D.001.008"
    status = PortStatus(0x71)
    assert PortStatus.OUT_OF_VOLUME in status and PortStatus.ENABLED in status
