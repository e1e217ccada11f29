"""``[HOST:]PORT`` as the live outputs' options take it: a listener on 127.0.0.1 unless a host
is given (`docs/conventions.md`). The reading is the lab endpoint's (`hw.igtl.address`); this module
only gives its refusal as this package's `OutputUsageError`."""

from __future__ import annotations

from hw.igtl import address as _address
from hw.igtl.address import LOCAL_HOST, format_address
from hw.igtl.errors import IgtlUsageError
from inference.outputs.errors import OutputUsageError

__all__ = ["LOCAL_HOST", "format_address", "parse_address"]


def parse_address(text: str, option: str) -> tuple[str, int]:
    """``PORT`` or ``HOST:PORT`` (an IPv6 host in brackets: ``[::1]:PORT``) as (host, port)
    (`hw.igtl.address.parse_address`); `OutputUsageError`, naming `option` and `text`, when
    it is not one."""
    try:
        return _address.parse_address(text, option)
    except IgtlUsageError as exc:
        raise OutputUsageError(str(exc)) from exc
