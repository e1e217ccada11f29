"""The OpenIGTLink messages of a live run, built on pyigtl's message classes (its wire format,
header and CRC-64), with the device names a 3D Slicer user maps to nodes. TRANSFORM and IMAGE
are the lab endpoint's (`hw.igtl.messages`: `transform_message`, `image_message`, the tools'
`tool_device`); POLYDATA, which carries a `LabelledGeometry`, is this module's:

============================  =========  =====================================================
device                        type       content
============================  =========  =====================================================
``CameraToTracker``           TRANSFORM  the rectified left camera's pose used for fusion,
                                         ``T_world_cam`` (camera → tracker world), mm
``Tool0A`` (port handle hex)  TRANSFORM  each tracked tool, ``T_world_sensor``, mm
``LeftRectified``             IMAGE      the rectified left image, RGB uint8, 3 components
``Depth``                     IMAGE      the depth map, float32 mm along the optical axis,
                                         0 = invalid
``Labels``                    IMAGE      the class of each pixel, uint8 (0 background,
                                         1 cartilage, 2 meniscus, 3 ACL, 4 other)
``MapChunk<N>``               POLYDATA   chunk N's labelled mesh in world mm: points,
                                         triangles, and the point scalar ``Labels``
============================  =========  =====================================================

Each message carries the host time of its data (``time.monotonic_ns()``, the clock of the
session files' ``t_ns``) as its timestamp, in seconds: the frame's for the transform and the
images, the tool sample's for a tool, the last fused frame's for a map.

TRANSFORM is float32 on the wire (the protocol's), so a pose arrives as the float32 rounding
of the float64 one: exact to 1e-6 mm below 8 mm, to about 1e-5 mm at 100 mm.
``arthromap tracker --igtl`` sends the same ``Tool<handle>`` messages, without a live run.

POLYDATA follows the OpenIGTLink library's layout (``igtl_polydata.c``), which Slicer's
OpenIGTLinkIF decodes: the ten-field header, big-endian float32 points, polygons as
``(3, i, j, k)`` cells, then one attribute header (type byte 0x00 = point scalars, a
components byte, a uint32 count), its NUL-terminated name padded to an even length, and the
float32 values. pyigtl 0.3.4 cannot pack attributes and does not decode POLYDATA at all:
`LabelledPolyDataMessage` does both, and `register_polydata` makes pyigtl's own client decode
it.
"""

from __future__ import annotations

import struct

import numpy as np
import pyigtl
import pyigtl.messages

from hw.igtl.messages import igtl_seconds
from inference.fusion.types import LabelledGeometry

CAMERA_DEVICE = "CameraToTracker"
LEFT_DEVICE = "LeftRectified"
DEPTH_DEVICE = "Depth"
LABELS_DEVICE = "Labels"
CHUNK_PREFIX = "MapChunk"  # the chunk maps' devices: MapChunk<N>
LABELS_ATTRIBUTE = "Labels"
_POLY_HEADER = struct.Struct(">10I")
_ATTRIBUTE_HEADER = struct.Struct(">BBI")  # type, components, count
_POINT_SCALARS = 0x00


def chunk_device(index: int) -> str:
    """The device name of chunk map `index`: ``MapChunk3``."""
    return f"{CHUNK_PREFIX}{index}"


def mesh_message(device: str, mesh: LabelledGeometry, t_ns: int) -> LabelledPolyDataMessage:
    """POLYDATA `device`: `mesh`'s vertices (world mm), triangles and per-vertex labels, at
    host time `t_ns`."""
    triangles = mesh.triangles if mesh.triangles is not None else np.zeros((0, 3), np.int32)
    return LabelledPolyDataMessage(mesh.vertices, triangles, mesh.labels,
                                   timestamp=igtl_seconds(t_ns), device_name=device)  # fmt: skip


class LabelledPolyDataMessage(pyigtl.MessageBase):
    """POLYDATA with triangles and one point scalar, ``Labels`` (see the module docstring).
    `points` (V, 3) float32 mm, `triangles` (T, 3) vertex indices, `labels` (V,) uint8."""

    def __init__(self, points: np.ndarray | None = None, triangles: np.ndarray | None = None,
                 labels: np.ndarray | None = None, timestamp: float | None = None,
                 device_name: str | None = None) -> None:  # fmt: skip
        super().__init__(timestamp=timestamp, device_name=device_name)
        self._message_type = "POLYDATA"
        self.points = np.zeros((0, 3), np.float32) if points is None else np.asarray(points)
        self.triangles = (np.zeros((0, 3), np.int64) if triangles is None
                          else np.asarray(triangles))  # fmt: skip
        self.labels = np.zeros(0, np.uint8) if labels is None else np.asarray(labels)
        if self.points.ndim != 2 or self.points.shape[1] != 3:
            raise ValueError(f"{device_name}: points must be (V, 3), got {self.points.shape}")
        if self.triangles.ndim != 2 or self.triangles.shape[1] != 3:
            raise ValueError(f"{device_name}: triangles must be (T, 3), got "
                             f"{self.triangles.shape}")  # fmt: skip
        if self.labels.shape != (len(self.points),):
            raise ValueError(f"{device_name}: labels must be ({len(self.points)},), got "
                             f"{self.labels.shape}")  # fmt: skip
        self._valid_message = True

    def content_asstring(self) -> str:
        return f"Points: {len(self.points)}\nTriangles: {len(self.triangles)}"

    def _pack_content(self) -> bytes:
        n_points, n_triangles = len(self.points), len(self.triangles)
        cells = np.empty((n_triangles, 4), ">u4")
        cells[:, 0] = 3
        cells[:, 1:] = self.triangles
        name = LABELS_ATTRIBUTE.encode("ascii") + b"\0"
        name += b"\0" * (len(name) % 2)
        header = _POLY_HEADER.pack(n_points, 0, 0, 0, 0, n_triangles, cells.nbytes, 0, 0, 1)
        return b"".join((
            header, np.ascontiguousarray(self.points, ">f4").tobytes(), cells.tobytes(),
            _ATTRIBUTE_HEADER.pack(_POINT_SCALARS, 1, n_points), name,
            np.ascontiguousarray(self.labels, ">f4").tobytes(),
        ))  # fmt: skip

    def _unpack_content(self, content: bytes) -> None:
        fields = _POLY_HEADER.unpack_from(content)
        n_points, size_vertices, size_lines = fields[0], fields[2], fields[4]
        n_polygons, size_polygons, size_strips, n_attributes = fields[5:7] + fields[8:10]
        at = _POLY_HEADER.size
        self.points = np.frombuffer(content, ">f4", n_points * 3, at).reshape(-1, 3)
        at += self.points.nbytes + size_vertices + size_lines
        cells = np.frombuffer(content, ">u4", size_polygons // 4, at)
        at += size_polygons + size_strips
        if n_polygons and (len(cells) != 4 * n_polygons or np.any(cells[::4] != 3)):
            raise ValueError(f"{self.device_name}: POLYDATA polygons are not all triangles")
        self.triangles = cells.reshape(-1, 4)[:, 1:].astype(np.int64)
        headers = [_ATTRIBUTE_HEADER.unpack_from(content, at + k * _ATTRIBUTE_HEADER.size)
                   for k in range(n_attributes)]  # fmt: skip
        at += n_attributes * _ATTRIBUTE_HEADER.size
        names = []
        start = at
        for _ in range(n_attributes):
            end = content.index(b"\0", at)
            names.append(content[at:end].decode("ascii"))
            at = end + 1
        at += (at - start) % 2
        self.labels = np.zeros(0, np.uint8)
        for name, (_kind, components, count) in zip(names, headers, strict=True):
            values = np.frombuffer(content, ">f4", components * count, at)
            at += values.nbytes
            if name == LABELS_ATTRIBUTE:
                self.labels = values.astype(np.uint8)
        self._valid_message = True


def register_polydata() -> None:
    """Make pyigtl's receivers (`pyigtl.OpenIGTLinkClient`, `pyigtl.OpenIGTLinkServer`)
    decode POLYDATA as `LabelledPolyDataMessage`: pyigtl 0.3.4 drops POLYDATA messages."""
    pyigtl.messages.message_type_to_class_constructor["POLYDATA"] = LabelledPolyDataMessage
