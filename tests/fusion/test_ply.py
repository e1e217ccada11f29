"""Our PLY files: a round trip keeps every vertex property (the label too), Open3D reads the
geometry and colours, and malformed files are refused with the file and the field named."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from inference.fusion.errors import FusionFormatError
from inference.fusion.ply import read_ply, write_ply
from inference.fusion.types import LabelledGeometry


def geometry(triangles: bool = True, normals: bool = True) -> LabelledGeometry:
    rng = np.random.default_rng(3)
    n = 50
    unit = rng.normal(size=(n, 3)).astype(np.float32)
    unit /= np.linalg.norm(unit, axis=1, keepdims=True)
    return LabelledGeometry(
        vertices=rng.uniform(-30, 30, (n, 3)).astype(np.float32),
        labels=rng.integers(0, 5, n).astype(np.uint8),
        colours=rng.integers(0, 256, (n, 3)).astype(np.uint8),
        normals=unit if normals else None,
        triangles=rng.integers(0, n, (70, 3)).astype(np.int32) if triangles else None,
    )  # fmt: skip


@pytest.mark.parametrize(("triangles", "normals"), [(True, True), (False, True), (True, False)])
def test_a_round_trip_keeps_everything(tmp_path, triangles, normals):
    original = geometry(triangles, normals)
    path = write_ply(tmp_path / "map.ply", original)
    back = read_ply(path)
    for name in ("vertices", "labels", "colours", "normals", "triangles"):
        a, b = getattr(original, name), getattr(back, name)
        assert (a is None) == (b is None), name
        if a is not None:
            np.testing.assert_array_equal(a, b, err_msg=name)
    assert not list(tmp_path.glob(".*"))  # no temporary file left


def test_open3d_reads_the_geometry_and_the_colours(tmp_path):
    original = geometry()
    rgb = np.tile(np.array([[0, 200, 0]], np.uint8), (len(original), 1))
    path = write_ply(tmp_path / "map.ply", original, rgb)
    mesh = o3d.io.read_triangle_mesh(str(path))
    np.testing.assert_allclose(np.asarray(mesh.vertices), original.vertices, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(mesh.triangles), original.triangles)
    np.testing.assert_allclose(np.asarray(mesh.vertex_colors), rgb / 255.0, atol=1e-6)
    assert np.array_equal(read_ply(path).labels, original.labels)
    cloud = o3d.io.read_point_cloud(str(write_ply(tmp_path / "points.ply",
                                                  geometry(triangles=False))))  # fmt: skip
    assert len(cloud.points) == len(original)


def test_malformed_files_are_refused_by_name(tmp_path):
    path = write_ply(tmp_path / "map.ply", geometry())
    data = path.read_bytes()
    cases = {
        "not a PLY": b"hello\n",
        "only binary_little_endian": data.replace(b"binary_little_endian", b"ascii", 1),
        "lacks label": data.replace(b"property uchar label\n", b""),
        "needs": data[: len(data) // 2],
    }
    for expected, content in cases.items():
        bad = tmp_path / "bad.ply"
        bad.write_bytes(content)
        with pytest.raises(FusionFormatError, match=expected) as caught:
            read_ply(bad)
        assert "bad.ply" in str(caught.value)
    with pytest.raises(FusionFormatError, match=r"missing\.ply: cannot be read"):
        read_ply(tmp_path / "missing.ply")
