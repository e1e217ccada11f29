"""The CSV row of a `ToolSample`: the one definition of the tracker log's columns, written by
`arthromap tracker --csv` and by the session recorder (a recorded session's ``tracker.csv``,
which `capture.layout` names and reads whole), and read back here row by row.

Columns (`COLUMNS`), one sample a row, in arrival order:

    handle         port handle, 2 hex digits (``0A``)
    t_ns           host `time.monotonic_ns()` at receipt of the reply, ns
    frame          the device's frame counter (40 Hz on an Aurora)
    status         VALID, MISSING or DISABLED (`HandleStatus`)
    port_status    8 hex digits;  system_status: 4 hex digits
    qx qy qz qw    rotation of ``T_world_sensor``, unit quaternion, scalar last
    tx_mm ty_mm tz_mm   its translation, mm
    error_mm       the tool's RMS fit error, mm

The pose fields and error_mm are empty unless status is VALID (error_mm may be empty then too).
Numbers are written as Python's shortest round-trip text, so that `parse_row` gives back the
sample that `format_row` wrote.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from hw.ndi.replies import HandleStatus
from hw.ndi.sample import ToolSample

COLUMNS = ("handle", "t_ns", "frame", "status", "port_status", "system_status",
           "qx", "qy", "qz", "qw", "tx_mm", "ty_mm", "tz_mm", "error_mm")  # fmt: skip
HEADER = ",".join(COLUMNS) + "\n"
_POSE = COLUMNS[6:]
_STATUS = {status.name: status for status in HandleStatus}


def format_row(sample: ToolSample) -> str:
    """The row of `sample`, with its newline."""
    pose = ("",) * len(_POSE)
    if sample.rotation_xyzw is not None and sample.translation_mm is not None:
        error = "" if sample.error_mm is None else repr(float(sample.error_mm))
        numbers = (*sample.rotation_xyzw, *sample.translation_mm)
        pose = (*(repr(float(v)) for v in numbers), error)
    fields = (f"{sample.handle:02X}", str(int(sample.t_ns)), str(int(sample.frame)),
              sample.status.name, f"{sample.port_status:08X}", f"{sample.system_status:04X}",
              *pose)  # fmt: skip
    return ",".join(fields) + "\n"


def _integer(name: str, text: str, base: int = 10) -> int:
    try:
        value = int(text, base)
    except ValueError:
        kind = "a hexadecimal" if base == 16 else "an"
        raise ValueError(f"field {name}: {text!r} is not {kind} integer") from None
    if value < 0:
        raise ValueError(f"field {name}: {text!r} is negative")
    return value


def _number(name: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"field {name}: {text!r} is not a number") from None
    if not math.isfinite(value):
        raise ValueError(f"field {name}: {text!r} is not finite")
    return value


def parse_row(fields: Sequence[str]) -> ToolSample:
    """The sample of one row's `fields` (split by the caller, which knows the file and line);
    a `ValueError` naming the field and its value when the row is not one `format_row` could
    have written: a wrong field count, a bad number, an unknown status, a VALID row without a
    unit quaternion, or a pose on a row that is not VALID."""
    if len(fields) != len(COLUMNS):
        raise ValueError(f"{len(fields)} fields, expected {len(COLUMNS)}")
    status = _STATUS.get(fields[3])
    if status is None:
        raise ValueError(f"field status: {fields[3]!r} is not one of {', '.join(_STATUS)}")
    rotation = translation = error = None
    if status is HandleStatus.VALID:
        values = [_number(name, text) for name, text in zip(_POSE[:7], fields[6:13], strict=True)]
        norm = math.sqrt(sum(v * v for v in values[:4]))
        if not 0.99 < norm < 1.01:
            raise ValueError(f"fields qx..qw: quaternion norm {norm:.4f} is not 1")
        rotation = (values[0], values[1], values[2], values[3])
        translation = (values[4], values[5], values[6])
        error = None if fields[13] == "" else _number("error_mm", fields[13])
    elif any(fields[6:]):
        raise ValueError(f"a {status.name} row carries pose fields: {','.join(fields[6:])}")
    return ToolSample(
        handle=_integer("handle", fields[0], 16),
        t_ns=_integer("t_ns", fields[1]),
        frame=_integer("frame", fields[2]),
        status=status,
        port_status=_integer("port_status", fields[4], 16),
        system_status=_integer("system_status", fields[5], 16),
        rotation_xyzw=rotation,
        translation_mm=translation,
        error_mm=error,
    )
