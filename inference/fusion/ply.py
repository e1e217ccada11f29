"""Our labelled map files: binary little-endian PLY with the class as a vertex property.

The one module that writes and reads them. A file holds one `LabelledGeometry`::

    ply
    format binary_little_endian 1.0
    comment arthromap map, world mm; label: 0 background 1 cartilage 2 meniscus 3 ACL 4 other
    element vertex V
    property float x            property float y            property float z
    property float nx           property float ny           property float nz   (when normals)
    property uchar red          property uchar green        property uchar blue
    property uchar label
    element face T                                                            (meshes only)
    property list uchar int vertex_indices
    end_header

MeshLab, 3D Slicer and Open3D read the geometry and colours and ignore (MeshLab: keep as a
custom attribute) the `label` property; `read_ply` gives everything back. The colours are what
the caller asks for (the class colours, or the image colour).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from inference.atomic import write_bytes_atomic
from inference.fusion.errors import FusionFormatError
from inference.fusion.types import LabelledGeometry

COMMENT = "arthromap map, world mm; label: 0 background 1 cartilage 2 meniscus 3 ACL 4 other"
_PLY_TYPES = {"char": "i1", "uchar": "u1", "short": "<i2", "ushort": "<u2", "int": "<i4",
              "uint": "<u4", "float": "<f4", "double": "<f8", "int8": "i1", "uint8": "u1",
              "int16": "<i2", "uint16": "<u2", "int32": "<i4", "uint32": "<u4",
              "float32": "<f4", "float64": "<f8"}  # fmt: skip


def _vertex_dtype(normals: bool) -> np.dtype:
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    fields += [("red", "u1"), ("green", "u1"), ("blue", "u1"), ("label", "u1")]
    return np.dtype(fields)


_FACE_DTYPE = np.dtype([("n", "u1"), ("vertex_indices", "<i4", (3,))])


def write_ply(path: str | Path, geometry: LabelledGeometry, rgb: np.ndarray | None = None) -> Path:
    """Write `geometry` to `path` (atomically: a temporary file, then a rename) with vertex
    colours `rgb` (V, 3) uint8, by default the geometry's own (image) colours."""
    path = Path(path)
    colours = geometry.colours if rgb is None else np.asarray(rgb, np.uint8)
    if colours.shape != (len(geometry), 3):
        raise FusionFormatError(f"{path}: rgb must have shape ({len(geometry)}, 3), "
                                f"got {colours.shape}")  # fmt: skip
    dtype = _vertex_dtype(geometry.normals is not None)
    vertices = np.empty(len(geometry), dtype)
    for k, axis in enumerate("xyz"):
        vertices[axis] = geometry.vertices[:, k]
        if geometry.normals is not None:
            vertices[f"n{axis}"] = geometry.normals[:, k]
    for k, channel in enumerate(("red", "green", "blue")):
        vertices[channel] = colours[:, k]
    vertices["label"] = geometry.labels
    header = ["ply", "format binary_little_endian 1.0", f"comment {COMMENT}",
              f"element vertex {len(vertices)}"]  # fmt: skip
    header += [f"property {'uchar' if dtype[name] == np.uint8 else 'float'} {name}"
               for name in dtype.names or ()]  # fmt: skip
    faces = None
    if geometry.triangles is not None:
        faces = np.empty(len(geometry.triangles), _FACE_DTYPE)
        faces["n"] = 3
        faces["vertex_indices"] = geometry.triangles
        header += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    header.append("end_header")
    data = ("\n".join(header) + "\n").encode("ascii") + vertices.tobytes()
    return write_bytes_atomic(path, data if faces is None else data + faces.tobytes())


def read_ply(path: str | Path) -> LabelledGeometry:
    """Read a file `write_ply` wrote (or any binary little-endian PLY with float x, y, z,
    uchar red, green, blue and label vertex properties and triangle faces). The colours come
    back as the file holds them."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FusionFormatError(f"{path}: cannot be read ({exc.strerror})") from exc
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise FusionFormatError(f"{path}: not a PLY file (no ply/end_header lines)")
    elements = _parse_header(path, data[:end].decode("ascii", "replace").splitlines()[1:])
    offset = end + len(b"end_header\n")
    arrays: dict[str, np.ndarray] = {}
    for name, count, dtype in elements:
        size = count * dtype.itemsize
        if offset + size > len(data):
            raise FusionFormatError(f"{path}: element {name} needs {size} bytes, "
                                    f"{len(data) - offset} left")  # fmt: skip
        arrays[name] = np.frombuffer(data, dtype, count, offset)
        offset += size
    vertex = arrays.get("vertex")
    if vertex is None:
        raise FusionFormatError(f"{path}: no vertex element")
    names = vertex.dtype.names or ()
    missing = [n for n in ("x", "y", "z", "red", "green", "blue", "label") if n not in names]
    if missing:
        raise FusionFormatError(f"{path}: vertex element lacks {', '.join(missing)}")
    normals = None
    if all(n in names for n in ("nx", "ny", "nz")):
        normals = np.stack([vertex[n] for n in ("nx", "ny", "nz")], axis=1).astype(np.float32)
    triangles = None
    if "face" in arrays:
        face = arrays["face"]
        if not np.all(face["n"] == 3):
            raise FusionFormatError(f"{path}: faces must be triangles")
        triangles = np.ascontiguousarray(face["vertex_indices"], np.int32)
        if len(triangles) and (triangles.min() < 0 or triangles.max() >= len(vertex)):
            raise FusionFormatError(f"{path}: face indices outside 0..{len(vertex) - 1}")
    return LabelledGeometry(
        vertices=np.stack([vertex[n] for n in "xyz"], axis=1).astype(np.float32),
        labels=np.ascontiguousarray(vertex["label"], np.uint8),
        colours=np.stack([vertex[n] for n in ("red", "green", "blue")], 1).astype(np.uint8),
        normals=normals, triangles=triangles,
    )  # fmt: skip


def _parse_header(path: Path, lines: list[str]) -> list[tuple[str, int, np.dtype]]:
    """(element name, count, record dtype) in file order; faces as (uchar count, 3 indices)."""
    elements: list[tuple[str, int, list[tuple[str, str | tuple[str, tuple[int]]]]]] = []
    for number, line in enumerate(lines, start=2):
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        where = f"{path}: header line {number} {line!r}"
        if words[0] == "format":
            if words[1:] != ["binary_little_endian", "1.0"]:
                raise FusionFormatError(f"{where}: only binary_little_endian 1.0 is read")
        elif words[0] == "element" and len(words) == 3 and words[2].isdigit():
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property" and elements and len(words) == 3:
            if words[1] not in _PLY_TYPES:
                raise FusionFormatError(f"{where}: unknown type {words[1]}")
            elements[-1][2].append((words[2], _PLY_TYPES[words[1]]))
        elif words[0] == "property" and elements and len(words) == 5 and words[1] == "list":
            if _PLY_TYPES.get(words[2]) != "u1" or words[3] not in ("int", "uint", "int32"):
                raise FusionFormatError(f"{where}: only 'list uchar int' faces are read")
            elements[-1][2].extend([("n", "u1"), ("vertex_indices", (_PLY_TYPES[words[3]], (3,)))])
        else:
            raise FusionFormatError(f"{where}: not understood")
    return [(name, count, np.dtype(fields)) for name, count, fields in elements]
