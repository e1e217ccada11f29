"""RGB → 36 spectral reflectance bands (380–730 nm, 10 nm) by Otsu, Yamamoto and Hachisuka (2018).

The method (as colour-science's ``XYZ_to_sd_Otsu2018`` implements it): a decision tree on the CIE
1931 chromaticity ``(x, y)`` of a colour picks one of 8 clusters; each cluster has a mean
spectrum ``mu`` (36,) and three basis functions ``B`` (3, 36). The reflectance is
``r = B.T @ w + mu`` with the weights ``w`` solved so that ``r`` integrates (CIE 1931 2°
observer, illuminant D65) to the input XYZ::

    w = inv(M) @ (XYZ - XYZ(mu)),   M[:, i] = XYZ(B[i])

so for a fixed observer and illuminant each cluster is an affine map ``r = A_xyz @ XYZ + b``.
The sRGB input is decoded (IEC 61966-2-1) to linear RGB and ``XYZ = rgb_to_xyz @ rgb_lin``, so
the map folds to linear RGB: ``r = (A_xyz @ rgb_to_xyz) @ rgb_lin + b``. Finally ``r`` is
clipped to [0, 1], as colour-science does by default. The tree's tests ``xy[axis] <= t`` become
linear tests on linear RGB, ``(rgb_to_xyz[axis] - t * rgb_to_xyz.sum(0)) @ rgb_lin <= 0``,
valid wherever ``X + Y + Z > 0``.

The per-cluster maps are computed once from colour-science's data by
``scripts/make_spectral_maps.py`` and shipped as ``data/otsu2018_maps.npz``; this module owns
that file's format (:func:`load_maps`, :func:`write_maps`).

Dark pixels: black has no chromaticity and the method maps it to a non-zero spectrum, and below
a few 8-bit codes the chromaticity is mostly quantisation noise. Pixels whose relative luminance
``Y`` (linear, white = 1) is below ``min_luminance`` (default :data:`DEFAULT_MIN_LUMINANCE` =
0.005, about sRGB code 16 for a grey) are marked invalid and their bands set to 0.

Two implementations of the same maths: :func:`rgb_to_spectral` (numpy, an (H, W, 3) RGB image)
and :class:`SpectralFrontEnd` (torch, (B, 3, H, W), ONNX-exportable).
"""

from __future__ import annotations

import functools
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from inference.errors import InferenceDataError

FORMAT_VERSION = 1
N_BANDS = 36
DEFAULT_MIN_LUMINANCE = 0.005
DEFAULT_MAPS_PATH = Path(__file__).resolve().parent / "data" / "otsu2018_maps.npz"

# IEC 61966-2-1 sRGB decoding: v <= 0.04045 -> v / 12.92, else ((v + 0.055) / 1.055) ** 2.4
_SRGB_KNEE = 0.04045
_MAX_TREE_NODES = 15  # test outcomes and the darkness bit are packed into a uint16


class SpectralDataError(InferenceDataError, ValueError):
    """The spectral maps file is missing or malformed; names the file and the key."""

    def __init__(self, path: Path | str, key: str | None, problem: str) -> None:
        self.path = Path(path)
        self.key = key
        where = f"{self.path}" if key is None else f"{self.path}: key {key!r}"
        super().__init__(f"{where}: {problem}")


@dataclass(frozen=True, eq=False)
class SpectralMaps:
    """The shipped Otsu 2018 maps: a decision tree on CIE xy and one affine map per cluster.

    Attributes:
        wavelengths_nm: (36,) float64, band centres, 380..730 nm.
        rgb_to_xyz: (3, 3) float64, linear sRGB → CIE XYZ (D65 white has Y = 1).
        tree_axis: (n_nodes,) int64, 0 = test x, 1 = test y.
        tree_threshold: (n_nodes,) float64, node k tests ``xy[tree_axis[k]] <= threshold[k]``.
        tree_child: (n_nodes, 2) int64, the child taken when the test holds ([:, 0]) or not
            ([:, 1]); ``v >= 0`` is node ``v``, ``v < 0`` a leaf of cluster ``-1 - v``. Node 0 is
            the root.
        cluster_matrix: (n_clusters, 36, 3) float64, reflectance per unit of linear RGB.
        cluster_offset: (n_clusters, 36) float64, reflectance at linear RGB 0.
        provenance: where the numbers came from (library, version, observer, illuminant).
    """

    wavelengths_nm: np.ndarray
    rgb_to_xyz: np.ndarray
    tree_axis: np.ndarray
    tree_threshold: np.ndarray
    tree_child: np.ndarray
    cluster_matrix: np.ndarray
    cluster_offset: np.ndarray
    provenance: str = ""

    @property
    def n_clusters(self) -> int:
        return int(self.cluster_matrix.shape[0])

    @property
    def n_nodes(self) -> int:
        return int(self.tree_axis.shape[0])

    def decision_matrix(self) -> np.ndarray:
        """(n_nodes, 3) float64 ``D``: node k's test holds iff ``(D @ rgb_lin)[k] <= 0``."""
        rows = self.rgb_to_xyz[self.tree_axis]
        return rows - self.tree_threshold[:, None] * self.rgb_to_xyz.sum(axis=0)[None, :]

    def leaf_paths(self) -> np.ndarray:
        """(n_clusters, n_nodes) int64: +1 where cluster c needs node k's test to hold, -1 where
        it needs it to fail, 0 where node k is not on its path."""
        return _leaf_paths(self.tree_child, self.n_clusters, Path("<maps>"))

    def pattern_to_cluster(self) -> np.ndarray:
        """(2**n_nodes,) uint8: the cluster for each pattern of test outcomes, bit k = node k."""
        paths = self.leaf_paths()
        bits = (np.arange(2**self.n_nodes)[:, None] >> np.arange(self.n_nodes)) & 1
        held = np.where(bits == 1, 1, -1)  # (patterns, nodes)
        match = np.all((paths[None] == 0) | (paths[None] == held[:, None, :]), axis=2)
        return np.argmax(match, axis=1).astype(np.uint8)


_KEYS: dict[str, tuple[str, ...]] = {
    "format_version": (),
    "wavelengths_nm": ("bands",),
    "rgb_to_xyz": ("3", "3"),
    "tree_axis": ("nodes",),
    "tree_threshold": ("nodes",),
    "tree_child": ("nodes", "2"),
    "cluster_matrix": ("clusters", "bands", "3"),
    "cluster_offset": ("clusters", "bands"),
    "provenance": (),
}


def write_maps(path: Path | str, maps: SpectralMaps) -> None:
    """Write ``maps`` to ``path`` (.npz, compressed) in the format :func:`load_maps` reads."""
    np.savez_compressed(
        path,
        format_version=np.int64(FORMAT_VERSION),
        wavelengths_nm=np.asarray(maps.wavelengths_nm, np.float64),
        rgb_to_xyz=np.asarray(maps.rgb_to_xyz, np.float64),
        tree_axis=np.asarray(maps.tree_axis, np.int64),
        tree_threshold=np.asarray(maps.tree_threshold, np.float64),
        tree_child=np.asarray(maps.tree_child, np.int64),
        cluster_matrix=np.asarray(maps.cluster_matrix, np.float64),
        cluster_offset=np.asarray(maps.cluster_offset, np.float64),
        provenance=np.str_(maps.provenance),
    )


def load_maps(path: Path | str | None = None) -> SpectralMaps:
    """Read and check a maps file (default: the shipped ``data/otsu2018_maps.npz``).

    Raises:
        SpectralDataError: the file is missing, not an .npz, or a key is absent or has the
            wrong shape, dtype or values (the message names the file and the key).
    """
    path = DEFAULT_MAPS_PATH if path is None else Path(path)
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {key: npz[key] for key in npz.files}
    except FileNotFoundError as exc:
        raise SpectralDataError(path, None, "file not found") from exc
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as exc:
        raise SpectralDataError(path, None, f"not a readable .npz file ({exc})") from exc
    for key in _KEYS:
        if key not in arrays:
            raise SpectralDataError(path, key, f"missing (keys present: {sorted(arrays)})")
    version = arrays["format_version"]
    if version.shape != () or version.dtype.kind not in "iu" or int(version) != FORMAT_VERSION:
        raise SpectralDataError(path, "format_version", f"{version!r}, expected {FORMAT_VERSION}")
    dims = {"bands": N_BANDS, "3": 3, "2": 2}
    for key, names in _KEYS.items():
        if key in ("format_version", "provenance"):
            continue
        arr = arrays[key]
        kind = "iu" if key in ("tree_axis", "tree_child") else "f"
        if arr.dtype.kind not in kind:
            raise SpectralDataError(path, key, f"dtype {arr.dtype}, expected {kind!r} kind")
        if arr.ndim != len(names):
            raise SpectralDataError(path, key, f"shape {arr.shape}, expected {names}")
        for size, name in zip(arr.shape, names, strict=True):
            if dims.setdefault(name, size) != size:
                raise SpectralDataError(
                    path, key, f"shape {arr.shape}: {name} = {size}, expected {dims[name]}"
                )
        if kind == "f" and not np.all(np.isfinite(arr)):
            raise SpectralDataError(path, key, "contains NaN or infinity")
    maps = SpectralMaps(
        wavelengths_nm=arrays["wavelengths_nm"].astype(np.float64),
        rgb_to_xyz=arrays["rgb_to_xyz"].astype(np.float64),
        tree_axis=arrays["tree_axis"].astype(np.int64),
        tree_threshold=arrays["tree_threshold"].astype(np.float64),
        tree_child=arrays["tree_child"].astype(np.int64),
        cluster_matrix=arrays["cluster_matrix"].astype(np.float64),
        cluster_offset=arrays["cluster_offset"].astype(np.float64),
        provenance=str(arrays["provenance"]),
    )
    if not np.all((maps.tree_axis == 0) | (maps.tree_axis == 1)):
        raise SpectralDataError(path, "tree_axis", f"{maps.tree_axis}: values must be 0 or 1")
    if maps.n_nodes > _MAX_TREE_NODES:
        raise SpectralDataError(path, "tree_axis", f"{maps.n_nodes} nodes > {_MAX_TREE_NODES}")
    _leaf_paths(maps.tree_child, maps.n_clusters, path)
    return maps


def _leaf_paths(tree_child: np.ndarray, n_clusters: int, path: Path) -> np.ndarray:
    """Walk the tree from node 0; check it is a tree whose leaves are each cluster once."""
    n_nodes = tree_child.shape[0]
    paths = np.zeros((n_clusters, n_nodes), np.int64)
    seen_nodes: set[int] = set()
    seen_clusters: set[int] = set()
    stack: list[tuple[int, np.ndarray]] = [(0, np.zeros(n_nodes, np.int64))]
    while stack:
        node, route = stack.pop()
        if node in seen_nodes:
            raise SpectralDataError(path, "tree_child", f"node {node} is reached twice")
        seen_nodes.add(node)
        for side, sign in ((0, 1), (1, -1)):
            child = int(tree_child[node, side])
            branch = route.copy()
            branch[node] = sign
            if child >= n_nodes:
                raise SpectralDataError(path, "tree_child", f"node {child} > {n_nodes - 1}")
            if child >= 0:
                stack.append((child, branch))
                continue
            cluster = -1 - child
            if cluster >= n_clusters or cluster in seen_clusters:
                raise SpectralDataError(
                    path, "tree_child", f"leaf cluster {cluster} is out of range or repeated"
                )
            seen_clusters.add(cluster)
            paths[cluster] = branch
    if len(seen_nodes) != n_nodes or len(seen_clusters) != n_clusters:
        raise SpectralDataError(
            path,
            "tree_child",
            f"reaches {len(seen_nodes)}/{n_nodes} nodes and {len(seen_clusters)}/{n_clusters} "
            "clusters from the root",
        )
    return paths


@functools.lru_cache(maxsize=1)
def default_maps() -> SpectralMaps:
    """The shipped maps, loaded once."""
    return load_maps(DEFAULT_MAPS_PATH)


def srgb_to_linear(rgb: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB decoding of values in [0, 1] (any shape; same float dtype)."""
    return np.where(rgb <= _SRGB_KNEE, rgb / 12.92, ((rgb + 0.055) / 1.055) ** 2.4)


@functools.lru_cache(maxsize=1)
def _uint8_table() -> np.ndarray:
    return srgb_to_linear(np.arange(256, dtype=np.float64) / 255.0).astype(np.float32)


# Pixels per chunk of the fast path (its working set stays in cache), and the most rows of one
# per-cluster matmul (m × 4 @ 4 × 36): under OpenBLAS's threading threshold (m·n·k <= 65536·4),
# so the fast path never wakes BLAS threads to contend with onnxruntime's on a small machine.
_CHUNK_PIXELS = 8192
_MATMUL_ROWS = 1820


@dataclass(frozen=True)
class _Compiled:
    """float32 arrays for the numpy fast path."""

    tests: np.ndarray  # (n_nodes + 1, 3): the tree's tests, then the luminance row
    pattern_to_cluster: np.ndarray  # (2 * 2**n_nodes,) uint8; bit n_nodes set = dark → n_clusters
    affine: np.ndarray  # (n_clusters, 4, 36): per cluster, 3 matrix rows (transposed), offset


@functools.lru_cache(maxsize=4)
def _compile(maps: SpectralMaps) -> _Compiled:
    tests = np.vstack([maps.decision_matrix(), maps.rgb_to_xyz[1:2]])
    affine = np.concatenate([maps.cluster_matrix, maps.cluster_offset[:, :, None]], axis=2)
    table = maps.pattern_to_cluster()
    return _Compiled(
        tests=tests.astype(np.float32),
        pattern_to_cluster=np.concatenate([table, np.full_like(table, maps.n_clusters)]),
        affine=np.ascontiguousarray(affine.transpose(0, 2, 1), np.float32),
    )


def rgb_to_spectral(
    rgb: np.ndarray,
    maps: SpectralMaps | None = None,
    *,
    min_luminance: float = DEFAULT_MIN_LUMINANCE,
) -> tuple[np.ndarray, np.ndarray]:
    """Spectral reflectance bands of an sRGB image (numpy fast path).

    Args:
        rgb: (..., 3) sRGB in R, G, B order (convert a device's BGR first): uint8, or float in
            [0, 1]. Usually (H, W, 3).
        maps: the Otsu 2018 maps; default the shipped ones.
        min_luminance: pixels with relative luminance Y (linear, white = 1) below this are
            invalid.

    Returns:
        ``(bands, valid)``: bands (..., 36) float32 reflectance in [0, 1] at
        ``maps.wavelengths_nm`` (0 where invalid), valid (...) bool.

    Per chunk of pixels: the tree's tests are one (n_nodes + 1) × 3 matmul, their outcomes a
    bit pattern looked up in a table of clusters, then the pixels are sorted by cluster and each
    cluster's affine map is one small matmul. About 15–20 ms per 256×256 frame on 2 cores.

    Example:
        >>> bands, valid = rgb_to_spectral(np.full((2, 2, 3), 128, np.uint8))
        >>> bands.shape, bool(valid.all())
        ((2, 2, 36), True)
    """
    rgb = np.asarray(rgb)
    if rgb.ndim < 1 or rgb.shape[-1] != 3:
        raise ValueError(f"rgb must have shape (..., 3), got {rgb.shape}")
    if rgb.dtype.kind == "f":
        inside = (rgb >= 0.0) & (rgb <= 1.0)
        if not inside.all():
            raise ValueError(f"float rgb must lie in [0, 1], found {rgb[~inside].flat[0]}")
    elif rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be uint8 or float in [0, 1], got dtype {rgb.dtype}")
    compiled = _compile(default_maps() if maps is None else maps)
    lead = rgb.shape[:-1]
    pixels = rgb.reshape(-1, 3)
    n_pixels, n_nodes = pixels.shape[0], compiled.tests.shape[0] - 1
    n_clusters = compiled.affine.shape[0]
    bands = np.empty((n_pixels, compiled.affine.shape[2]), np.float32)
    valid = np.empty(n_pixels, bool)
    lin1 = np.ones((4, _CHUNK_PIXELS), np.float32)  # [rgb_lin; 1], sorted by cluster
    sorted_bands = np.empty((_CHUNK_PIXELS, bands.shape[1]), np.float32)
    for start in range(0, n_pixels, _CHUNK_PIXELS):
        stop = min(n_pixels, start + _CHUNK_PIXELS)
        planes = pixels[start:stop].T  # (3, n), a strided view
        if rgb.dtype == np.uint8:
            lin = _uint8_table()[planes]
        else:
            lin = srgb_to_linear(planes.astype(np.float64)).astype(np.float32)
        projections = compiled.tests @ lin  # (n_nodes + 1, n)
        dark = projections[n_nodes] < min_luminance
        valid[start:stop] = ~dark
        pattern = dark.astype(np.uint16) << n_nodes
        for node in range(n_nodes):
            pattern |= (projections[node] <= 0).astype(np.uint16) << node
        cluster = compiled.pattern_to_cluster[pattern]  # n_clusters where dark
        order = np.argsort(cluster, kind="stable")
        ends = np.cumsum(np.bincount(cluster, minlength=n_clusters + 1))
        np.take(lin, order, axis=1, out=lin1[:3, : stop - start])
        begin = 0
        for c in range(n_clusters):
            for first in range(begin, ends[c], _MATMUL_ROWS):
                rows = slice(first, min(ends[c], first + _MATMUL_ROWS))
                np.matmul(lin1[:, rows].T, compiled.affine[c], out=sorted_bands[rows])
            begin = ends[c]
        np.clip(sorted_bands[:begin], 0.0, 1.0, out=sorted_bands[:begin])
        sorted_bands[begin : stop - start] = 0.0  # the dark pixels
        bands[start:stop][order] = sorted_bands[: stop - start]
    return bands.reshape(*lead, -1), valid.reshape(lead)


class SpectralFrontEnd(nn.Module):
    """Torch version of :func:`rgb_to_spectral`, exportable to ONNX (opset 17).

    Input (B, 3, H, W) sRGB float in [0, 1] (values outside are clamped); output (B, 36, H, W)
    float reflectance in [0, 1], 0 at pixels darker than ``min_luminance``. All constants are
    buffers (they follow ``.to(device, dtype)``; nothing is trained). Tensor ops only, on
    (B, C, H*W) views: one matmul gives every node's test and the darkness test; a pixel is in
    cluster c iff all the tests on c's path (the darkness test is on every path) come out as the
    path needs, which a second matmul counts; one more matmul applies the per-pixel affine map
    to the inputs ``[rgb_lin, 1]`` gated by the cluster one-hot (32 channels) — cheaper than
    computing all 8 clusters' 36 bands and selecting (288 channels).

    Example:
        >>> front = SpectralFrontEnd()
        >>> front(torch.rand(1, 3, 8, 8)).shape
        torch.Size([1, 36, 8, 8])
    """

    def __init__(
        self, maps: SpectralMaps | None = None, *, min_luminance: float = DEFAULT_MIN_LUMINANCE
    ) -> None:
        super().__init__()
        maps = default_maps() if maps is None else maps
        # tests: the tree's nodes hold when <= 0; the last, "not dark", when -Y <= -min_luminance
        tests = np.vstack([maps.decision_matrix(), -maps.rgb_to_xyz[1:2]])
        limits = np.zeros((maps.n_nodes + 1, 1))
        limits[-1] = -min_luminance
        paths = np.hstack([maps.leaf_paths(), np.ones((maps.n_clusters, 1))])  # ±1 / 0
        # with held = 0/1: all on the path agree iff paths @ held == number of +1 on the path
        agree = (paths == 1).sum(axis=1, keepdims=True)
        affine = np.concatenate([maps.cluster_matrix, maps.cluster_offset[:, :, None]], axis=2)
        weights = affine.transpose(1, 0, 2).reshape(N_BANDS, maps.n_clusters * 4)

        def buffer(values: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(values, np.float32))

        self.register_buffer("tests", buffer(tests))
        self.register_buffer("limits", buffer(limits))
        self.register_buffer("paths", buffer(paths))
        self.register_buffer("agree", buffer(agree))
        self.register_buffer("weights", buffer(weights))
        self.register_buffer("wavelengths_nm", buffer(maps.wavelengths_nm))

    def bands_and_mask(self, rgb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 3, H, W) sRGB → bands (B, 36, H, W) and valid (B, 1, H, W) bool."""
        height, width = rgb.shape[-2:]
        x = rgb.clamp(0.0, 1.0).flatten(2)  # (B, 3, N)
        lin = torch.where(
            x <= _SRGB_KNEE, x * (1.0 / 12.92), (x * (1.0 / 1.055) + 0.055 / 1.055) ** 2.4
        )
        held = (self.tests @ lin <= self.limits).to(lin.dtype)  # (B, n_nodes + 1, N)
        # held is 0/1: +1 entries of a path count a held test, -1 entries a held test it forbids
        onehot = (self.paths @ held == self.agree).to(lin.dtype)  # (B, n_clusters, N)
        lin1 = torch.cat([lin, torch.ones_like(lin[:, :1])], dim=1)  # (B, 4, N)
        gated = (onehot.unsqueeze(2) * lin1.unsqueeze(1)).flatten(1, 2)  # (B, 4 n_clusters, N)
        bands = (self.weights @ gated).clamp(0.0, 1.0)
        valid = held[:, -1:] > 0
        return bands.unflatten(2, (height, width)), valid.unflatten(2, (height, width))

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) sRGB float in [0, 1] → (B, 36, H, W) reflectance, 0 where dark."""
        return self.bands_and_mask(rgb)[0]
