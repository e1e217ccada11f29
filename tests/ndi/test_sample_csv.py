"""The tool-sample row (`hw.ndi.sample_csv`), the one format of `arthromap tracker --csv` and of
a session's tracker.csv: every sample the driver can deliver round-trips exactly, and a row that
`format_row` could not have written is refused naming the field and its value."""

from __future__ import annotations

import math

import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from hw.ndi.replies import HandleStatus
from hw.ndi.sample import ToolSample
from hw.ndi.sample_csv import COLUMNS, HEADER, format_row, parse_row

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
unit_quaternion = (
    st.tuples(finite, finite, finite, finite)
    .filter(lambda q: 1e-3 < math.sqrt(sum(v * v for v in q)) < 1e150)
    .map(lambda q: tuple(v / math.sqrt(sum(w * w for w in q)) for v in q))
)


@st.composite
def samples(draw: st.DrawFn) -> ToolSample:
    status = draw(st.sampled_from(list(HandleStatus)))
    valid = status is HandleStatus.VALID
    return ToolSample(
        handle=draw(st.integers(1, 0xFF)),
        t_ns=draw(st.integers(0, 2**63 - 1)),
        frame=draw(st.integers(0, 2**32 - 1)),
        status=status,
        port_status=draw(st.integers(0, 2**32 - 1)),
        system_status=draw(st.integers(0, 2**16 - 1)),
        rotation_xyzw=draw(unit_quaternion) if valid else None,
        translation_mm=draw(st.tuples(finite, finite, finite)) if valid else None,
        error_mm=draw(st.one_of(st.none(), finite)) if valid else None,
    )


def fields(row: str) -> list[str]:
    assert row.endswith("\n") and row.count("\n") == 1
    return row[:-1].split(",")


@given(samples())
@example(ToolSample(0x0A, 10**12, 41, HandleStatus.VALID, 0x31, 0, (0.0, 0.0, 0.0, 1.0),
                    (1.0, -2.5, -250.125), 0.1))  # fmt: skip
@example(ToolSample(0x0B, 10**12, 42, HandleStatus.MISSING, 0x11, 0, None, None, None))
def test_every_sample_round_trips(sample: ToolSample) -> None:
    row = format_row(sample)
    assert len(fields(row)) == len(COLUMNS) == len(HEADER[:-1].split(","))
    assert parse_row(fields(row)) == sample


@pytest.mark.parametrize(("row", "message"), [
    ("0A,12,3,VALID,00000031,0000,0,0,0,1,1,2,3", "13 fields, expected 14"),
    ("0A,12,3,LOST,00000031,0000,,,,,,,,", "field status: 'LOST' is not one of VALID"),
    ("0G,12,3,VALID,00000031,0000,0,0,0,1,1,2,3,0.1", "field handle: '0G' is not a hexadecimal"),
    ("0A,-12,3,VALID,00000031,0000,0,0,0,1,1,2,3,0.1", "field t_ns: '-12' is negative"),
    ("0A,12,3,VALID,00000031,0000,0,0,0,1,1,x,3,0.1", "field ty_mm: 'x' is not a number"),
    ("0A,12,3,VALID,00000031,0000,0,0,0,1,1,2,inf,0.1", "field tz_mm: 'inf' is not finite"),
    ("0A,12,3,VALID,00000031,0000,0,0,0,0,1,2,3,0.1", "quaternion norm 0.0000 is not 1"),
    ("0A,12,3,VALID,00000031,0000,,,,,,,,", "field qx: '' is not a number"),
    ("0A,12,3,MISSING,00000031,0000,0,0,0,1,,,,", "a MISSING row carries pose fields"),
])  # fmt: skip
def test_a_row_format_row_could_not_have_written_is_refused(row: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_row(row.split(","))
