"""OpenIGTLink messages built on pyigtl's classes (its wire format, header and CRC-64): a pose
(TRANSFORM) or an image (IMAGE) of a named device, stamped with the host time of its data.

The timestamp is the host's ``time.monotonic_ns()`` (the clock of the session files' ``t_ns``
and of `hw.ndi.sample.ToolSample.t_ns`), in seconds; pyigtl carries it to the ns.

TRANSFORM is float32 on the wire (the protocol's), so a pose arrives as the float32 rounding
of the float64 one: exact to 1e-6 mm below 8 mm, to about 1e-5 mm at 100 mm, half a float32
ulp (2⁻²⁴ of the value) in general.

A tracked tool is the device ``Tool<handle>``, its NDI port handle in two hex digits
(``Tool0A``), `tool_device`.
"""

from __future__ import annotations

import numpy as np
import pyigtl


def tool_device(handle: int) -> str:
    """The device name of the tool on NDI port handle `handle`: ``Tool0A`` for 0x0A."""
    return f"Tool{handle:02X}"


def igtl_seconds(t_ns: int) -> float:
    """A host time in ns as an OpenIGTLink timestamp (seconds)."""
    return t_ns / 1e9


def transform_message(device: str, T: np.ndarray, t_ns: int) -> pyigtl.TransformMessage:
    """TRANSFORM `device`: the 4×4 `T` (mm) at host time `t_ns`."""
    return pyigtl.TransformMessage(np.asarray(T, np.float64), timestamp=igtl_seconds(t_ns),
                                   device_name=device)  # fmt: skip


def image_message(device: str, image: np.ndarray, t_ns: int) -> pyigtl.ImageMessage:
    """IMAGE `device`: a (H, W) scalar or (H, W, C) vector image, one slice, pixel spacing 1,
    at host time `t_ns`. The values are sent as they are (dtype and all)."""
    image = np.asarray(image)
    if image.ndim not in (2, 3):
        raise ValueError(f"{device}: an image must be (H, W) or (H, W, C), got {image.shape}")
    return pyigtl.ImageMessage(image[np.newaxis], timestamp=igtl_seconds(t_ns),
                               device_name=device)  # fmt: skip
