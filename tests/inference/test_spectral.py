"""Otsu 2018 spectral recovery: the shipped maps, the numpy fast path and the torch front end
against colour-science (a development dependency: these tests skip, visibly, without it)."""

from __future__ import annotations

import importlib
import importlib.util
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from inference.nets.spectral import (
    DEFAULT_MAPS_PATH,
    DEFAULT_MIN_LUMINANCE,
    SpectralDataError,
    SpectralFrontEnd,
    default_maps,
    load_maps,
    rgb_to_spectral,
    srgb_to_linear,
    write_maps,
)

REPO = Path(__file__).resolve().parents[2]
TOLERANCE = 1e-6  # bands are reflectances in [0, 1]: absolute is relative to full scale


@pytest.fixture(scope="module")
def colour():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # colour warns that matplotlib is absent
        return importlib.import_module("colour")  # a dev dependency: missing is a failure


def colour_spectra(colour, rgb: np.ndarray) -> np.ndarray:
    """(N, 3) sRGB in [0, 1] → (N, 36), one colour at a time through colour's public API."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        xyz = colour.sRGB_to_XYZ(rgb)
        return np.stack([colour.XYZ_to_sd(v, method="Otsu 2018").values for v in xyz])


def luminance(rgb: np.ndarray) -> np.ndarray:
    """Relative luminance Y of sRGB colours (..., 3)."""
    return srgb_to_linear(rgb) @ default_maps().rgb_to_xyz[1]


def linear_to_srgb(lin: np.ndarray) -> np.ndarray:
    return np.where(lin <= 0.0031308, lin * 12.92, 1.055 * np.maximum(lin, 0) ** (1 / 2.4) - 0.055)


def test_wavelengths_are_colour_sciences(colour) -> None:
    from colour.recovery import SPECTRAL_SHAPE_OTSU2018

    np.testing.assert_array_equal(default_maps().wavelengths_nm, np.arange(380, 731, 10))
    np.testing.assert_array_equal(
        default_maps().wavelengths_nm, SPECTRAL_SHAPE_OTSU2018.wavelengths
    )


def test_shipped_maps_are_what_the_generator_computes(colour) -> None:
    spec = importlib.util.spec_from_file_location(
        "make_spectral_maps", REPO / "scripts" / "make_spectral_maps.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fresh = module.compute_maps()
    shipped = default_maps()
    for name in ("rgb_to_xyz", "tree_threshold", "cluster_matrix", "cluster_offset"):
        np.testing.assert_allclose(getattr(shipped, name), getattr(fresh, name), rtol=0, atol=1e-12)
    for name in ("wavelengths_nm", "tree_axis", "tree_child"):
        np.testing.assert_array_equal(getattr(shipped, name), getattr(fresh, name))


def test_float_rgb_matches_colour_science(colour) -> None:
    rgb = np.random.default_rng(0).uniform(0.0, 1.0, (200, 3))
    rgb = rgb[luminance(rgb) > 2 * DEFAULT_MIN_LUMINANCE]
    assert len(rgb) > 150
    bands, valid = rgb_to_spectral(rgb)
    assert bands.dtype == np.float32 and bands.shape == (len(rgb), 36)
    assert valid.all()
    error = np.abs(bands - colour_spectra(colour, rgb)).max()
    assert error < TOLERANCE, error


def test_uint8_rgb_matches_colour_science(colour) -> None:
    rgb8 = np.random.default_rng(1).integers(0, 256, (1, 200, 3), dtype=np.uint8)
    keep = luminance(rgb8[0] / 255.0) > 2 * DEFAULT_MIN_LUMINANCE
    bands, valid = rgb_to_spectral(rgb8)
    assert bands.shape == (1, 200, 36) and valid.shape == (1, 200)
    assert valid[0, keep].all()
    expected = colour_spectra(colour, rgb8[0, keep] / 255.0)
    error = np.abs(bands[0, keep] - expected).max()
    assert error < TOLERANCE, error


def boundary_pairs(maps, eps: float = 1e-5) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """For every tree node, two sRGB colours whose xy differ only in the node's coordinate, by
    ±eps around its threshold, both reaching that node: (node, rgb_at_or_below, rgb_above)."""
    rng = np.random.default_rng(2)
    xyz_to_rgb = np.linalg.inv(maps.rgb_to_xyz)

    def path(xy: np.ndarray) -> list[tuple[int, bool]]:
        node, steps = 0, []
        while node >= 0:
            holds = bool(xy[maps.tree_axis[node]] <= maps.tree_threshold[node])
            steps.append((node, holds))
            node = int(maps.tree_child[node, 0 if holds else 1])
        return steps

    def to_srgb(xy: np.ndarray, y_lum: float) -> np.ndarray | None:
        xyz = np.array([xy[0], xy[1], 1.0 - xy.sum()]) * (y_lum / xy[1])
        lin = xyz_to_rgb @ xyz
        return None if lin.min() < 0.0 or lin.max() > 1.0 else linear_to_srgb(lin)

    lin = rng.uniform(0.0, 1.0, (20000, 3))
    xyz = lin @ maps.rgb_to_xyz.T
    samples = xyz[:, :2] / xyz.sum(axis=1, keepdims=True)
    pairs = []
    for node in range(maps.n_nodes):
        axis, threshold = maps.tree_axis[node], maps.tree_threshold[node]
        for xy in samples:
            steps = path(xy)
            if node not in (n for n, _ in steps):
                continue
            ancestors = steps[: [n for n, _ in steps].index(node)]
            low, high = xy.copy(), xy.copy()
            low[axis], high[axis] = threshold - eps, threshold + eps
            if (
                path(low)[: len(ancestors)] != ancestors
                or path(high)[: len(ancestors)] != ancestors
            ):
                continue
            rgb_low, rgb_high = to_srgb(low, 0.2), to_srgb(high, 0.2)
            if rgb_low is not None and rgb_high is not None:
                pairs.append((node, rgb_low, rgb_high))
                break
    return pairs


def test_cluster_boundaries_fall_where_colour_science_puts_them(colour) -> None:
    maps = default_maps()
    pairs = boundary_pairs(maps)
    assert sorted(node for node, _, _ in pairs) == list(range(maps.n_nodes))
    rgb = np.array([c for _, low, high in pairs for c in (low, high)])
    expected = colour_spectra(colour, rgb)
    ours, valid = rgb_to_spectral(rgb)
    assert valid.all()
    np.testing.assert_allclose(ours, expected, rtol=0, atol=TOLERANCE)
    front = SpectralFrontEnd()
    with torch.no_grad():
        torch_bands = front(torch.from_numpy(rgb.T[None, :, :, None]).float())
    np.testing.assert_allclose(torch_bands[0, :, :, 0].T.numpy(), expected, rtol=0, atol=1e-5)
    # the two sides of each threshold are different clusters: the spectrum jumps
    jumps = np.abs(expected[0::2] - expected[1::2]).max(axis=1)
    assert (jumps > 1e-3).all(), jumps


def test_torch_front_end_matches_numpy() -> None:
    rng = np.random.default_rng(3)
    image = rng.uniform(0.0, 1.0, (2, 24, 32, 3)).astype(np.float32)
    image[:, :4] *= 0.05  # some dark rows
    with torch.no_grad():
        bands, valid = SpectralFrontEnd().bands_and_mask(
            torch.from_numpy(image).permute(0, 3, 1, 2)
        )
    assert bands.shape == (2, 36, 24, 32) and valid.shape == (2, 1, 24, 32)
    for i in range(2):
        expected, expected_valid = rgb_to_spectral(image[i])
        np.testing.assert_array_equal(valid[i, 0].numpy(), expected_valid)
        np.testing.assert_allclose(bands[i].permute(1, 2, 0).numpy(), expected, rtol=0, atol=5e-6)
    assert not valid.all() and valid.any()


def test_dark_pixels_are_masked() -> None:
    threshold = 0.01
    below, above = linear_to_srgb(np.array([0.9, 1.1]) * threshold)  # greys: Y = linear value
    rgb = np.array([[0.0, 0.0, 0.0], [below] * 3, [0.0, 0.0, 0.3], [above] * 3])
    assert luminance(rgb[2]) < threshold  # a dark blue
    bands, valid = rgb_to_spectral(rgb, min_luminance=threshold)
    np.testing.assert_array_equal(valid, [False, False, False, True])
    assert not bands[:3].any() and bands[3].any()
    front = SpectralFrontEnd(min_luminance=threshold)
    with torch.no_grad():
        torch_bands, torch_valid = front.bands_and_mask(
            torch.from_numpy(rgb.T[None, :, :, None]).float()
        )
    np.testing.assert_array_equal(torch_valid[0, 0, :, 0].numpy(), valid)
    assert not torch_bands[0, :, :3].any()
    # black with the default threshold too (colour-science would give it a non-zero spectrum)
    bands, valid = rgb_to_spectral(np.zeros((2, 2, 3), np.uint8))
    assert not valid.any() and not bands.any()


def test_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match=r"1\.5"):
        rgb_to_spectral(np.array([[0.2, 1.5, 0.3]]))
    with pytest.raises(ValueError, match="nan"):
        rgb_to_spectral(np.array([[0.2, np.nan, 0.3]]))
    with pytest.raises(ValueError, match=r"\(4, 4\)"):
        rgb_to_spectral(np.zeros((4, 4)))
    with pytest.raises(ValueError, match="int16"):
        rgb_to_spectral(np.zeros((4, 3), np.int16))


def rewrite(tmp_path: Path, **changes: np.ndarray | None) -> Path:
    """A copy of the shipped maps file with some keys replaced (None: removed)."""
    with np.load(DEFAULT_MAPS_PATH) as npz:
        arrays = {key: npz[key] for key in npz.files}
    for key, value in changes.items():
        if value is None:
            del arrays[key]
        else:
            arrays[key] = value
    path = tmp_path / "maps.npz"
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize(
    ("changes", "key", "words"),
    [
        ({"cluster_offset": None}, "cluster_offset", "missing"),
        ({"cluster_matrix": np.zeros((8, 36, 2))}, "cluster_matrix", "shape"),
        ({"cluster_matrix": np.zeros((8, 35, 3))}, "cluster_matrix", "shape"),
        ({"wavelengths_nm": np.full(36, np.nan)}, "wavelengths_nm", "NaN"),
        ({"tree_axis": np.full(7, 2)}, "tree_axis", "0 or 1"),
        ({"tree_child": np.zeros((7, 2), np.int64)}, "tree_child", "twice"),
        ({"tree_child": np.full((7, 2), -1, np.int64)}, "tree_child", "repeated"),
        ({"tree_threshold": np.zeros(7, np.int64)}, "tree_threshold", "dtype"),
        ({"format_version": np.int64(99)}, "format_version", "99"),
    ],
)
def test_malformed_maps_file_names_file_and_key(tmp_path, changes, key, words) -> None:
    path = rewrite(tmp_path, **changes)
    with pytest.raises(SpectralDataError, match=words) as info:
        load_maps(path)
    assert info.value.key == key and info.value.path == path
    assert str(path) in str(info.value) and repr(key) in str(info.value)
    assert isinstance(info.value, ValueError)


def test_missing_or_garbage_file(tmp_path) -> None:
    with pytest.raises(SpectralDataError, match="not found") as info:
        load_maps(tmp_path / "absent.npz")
    assert "absent.npz" in str(info.value)
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(SpectralDataError, match=r"garbage\.npz"):
        load_maps(garbage)


def test_write_then_load_round_trips(tmp_path) -> None:
    path = tmp_path / "copy.npz"
    write_maps(path, default_maps())
    copy = load_maps(path)
    np.testing.assert_array_equal(copy.cluster_matrix, default_maps().cluster_matrix)
    np.testing.assert_array_equal(copy.tree_child, default_maps().tree_child)
    assert copy.provenance == default_maps().provenance
