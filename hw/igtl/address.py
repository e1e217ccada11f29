"""``[HOST:]PORT`` as the commands' listener options take it (``--igtl``, ``--viewer
serve:``): a listener on 127.0.0.1 unless a host is given (`docs/conventions.md`). No I/O,
no pyigtl: cheap enough for a command's argument checks."""

from __future__ import annotations

from hw.igtl.errors import IgtlUsageError

LOCAL_HOST = "127.0.0.1"
DEFAULT_PORT = 18944  # OpenIGTLink's registered port, Slicer's default


def parse_address(text: str, option: str) -> tuple[str, int]:
    """``PORT`` or ``HOST:PORT`` (an IPv6 host in brackets: ``[::1]:PORT``) as (host, port);
    the host is `LOCAL_HOST` when none is given, the port 0 … 65535 (0: any free one).
    `option` names the option in the error (`IgtlUsageError`)."""
    if text.startswith("["):
        host, sep, port_text = text[1:].partition("]:")
    elif ":" in text:
        host, sep, port_text = text.rpartition(":")
        sep = "" if ":" in host else sep  # an IPv6 host needs its brackets
    else:
        host, sep, port_text = LOCAL_HOST, ":", text
    if not host or not sep:
        raise IgtlUsageError(f"{option} {text!r}: expected [HOST:]PORT")
    try:
        port = int(port_text)
    except ValueError:
        raise IgtlUsageError(f"{option} {text!r}: the port must be an integer") from None
    if not 0 <= port <= 65535:
        raise IgtlUsageError(f"{option} {text!r}: the port must be 0 … 65535, got {port}")
    return host, port


def format_address(host: str, port: int) -> str:
    """The inverse of `parse_address`: ``HOST:PORT`` (``[HOST]:PORT`` for IPv6)."""
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
