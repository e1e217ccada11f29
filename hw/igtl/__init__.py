"""OpenIGTLink endpoint: a server on the lab's network that 3D Slicer (OpenIGTLinkIF), PLUS or
any OpenIGTLink client connects to, as a device of its own beside the tracker and the camera.

`hw.igtl.server.IgtlServer` streams the newest message of each device to every client without
ever blocking its producer; `hw.igtl.messages` builds TRANSFORM and IMAGE messages (pyigtl);
`hw.igtl.address` reads ``[HOST:]PORT`` (127.0.0.1 unless a host is given). Importing this
package loads neither pyigtl nor a socket: only the error tree (`hw.igtl.errors`).
"""

from hw.igtl.errors import IgtlAddressError, IgtlError, IgtlServerError, IgtlUsageError

__all__ = ["IgtlAddressError", "IgtlError", "IgtlServerError", "IgtlUsageError"]
