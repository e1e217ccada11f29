"""The OpenIGTLink endpoint's errors: one tree, as in `hw.ndi.errors`.

The *caller* asked for something that cannot be done (`IgtlUsageError`, also a `ValueError`:
a malformed ``[HOST:]PORT``, an option out of range), the *system* refused the address
(`IgtlAddressError`, also an `OSError`: in use, not an address of this host), or the server's
own thread failed while it ran (`IgtlServerError`, raised once by `IgtlServer.close`, chained
to what failed). Messages name the option or address and the value.
"""

from __future__ import annotations


class IgtlError(Exception):
    """Base of every error raised by `hw.igtl`."""


class IgtlUsageError(IgtlError, ValueError):
    """An address or an option of the server that cannot be used as given."""


class IgtlAddressError(IgtlError, OSError):
    """The server's address is in use or cannot be listened on."""


class IgtlServerError(IgtlError):
    """The server thread failed while the producer went on; raised by `IgtlServer.close`."""
