"""Compute the Otsu 2018 spectral maps from colour-science's data and write them as an .npz.

    python scripts/make_spectral_maps.py [--out PATH] [--force]

For each of the 8 clusters of colour-science's reference dataset (mean spectrum ``mu`` and basis
``B``, 380–730 nm at 10 nm) it integrates the basis functions and the mean with colour-science's
own ``sd_to_XYZ`` under the same defaults as ``XYZ_to_sd_Otsu2018`` (CIE 1931 2° observer,
illuminant D65, ASTM E308, both at the dataset's spectral shape), giving ``M`` (3×3, XYZ of
each basis function) and ``XYZ(mu)``. The recovery ``B.T @ inv(M) @ (XYZ - XYZ(mu)) + mu`` is
then the affine map ``A_xyz @ XYZ + b`` with ``A_xyz = B.T @ inv(M)``, ``b = mu - A_xyz @
XYZ(mu)``; folded through colour-science's sRGB matrix (linear sRGB → XYZ, D65, no chromatic
adaptation since sRGB's whitepoint is D65) it becomes ``A_rgb = A_xyz @ rgb_to_xyz``. The xy
decision tree is copied from the dataset's selector array into the encoding of
``inference.nets.spectral`` (which owns the file format).

Before writing, the maps are checked against ``colour.XYZ_to_sd(..., method="Otsu 2018")`` on
random colours, unclipped and clipped; the script fails if they differ by more than 1e-9.
colour-science is a development dependency: only this script and the tests import it.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path
from types import ModuleType

# run as a script, scripts/ is sys.path[0]: make the repository's packages importable
sys.path[0] = str(Path(__file__).resolve().parents[1])

import numpy as np  # noqa: E402

from inference.nets.spectral import (  # noqa: E402
    DEFAULT_MAPS_PATH,
    SpectralMaps,
    load_maps,
    srgb_to_linear,
    write_maps,
)

TOLERANCE = 1e-9


def _import_colour() -> ModuleType:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # colour warns that matplotlib is absent
        import colour

    return colour


def compute_maps() -> SpectralMaps:
    """The maps from colour-science's reference Otsu 2018 dataset (see the module docstring)."""
    colour = _import_colour()
    from colour.colorimetry import handle_spectral_arguments
    from colour.recovery.otsu2018 import DATASET_REFERENCE_OTSU2018 as dataset

    shape = dataset.shape
    wavelengths = np.asarray(shape.wavelengths, np.float64)
    cmfs, illuminant = handle_spectral_arguments(shape_default=shape)

    def integrate(values: np.ndarray) -> np.ndarray:
        sd = colour.SpectralDistribution(values, wavelengths)
        with colour.utilities.domain_range_scale("ignore"):
            return np.asarray(colour.sd_to_XYZ(sd, cmfs, illuminant), np.float64) / 100.0

    srgb = colour.RGB_COLOURSPACES["sRGB"]
    default_white = colour.CCS_ILLUMINANTS["CIE 1931 2 Degree Standard Observer"]["D65"]
    if not np.array_equal(srgb.whitepoint, default_white):
        raise RuntimeError("sRGB whitepoint is not sRGB_to_XYZ's default illuminant: a CAT applies")
    rgb_to_xyz = np.asarray(srgb.matrix_RGB_to_XYZ, np.float64)

    basis = np.asarray(dataset.basis_functions, np.float64)  # (clusters, 3, bands)
    means = np.asarray(dataset.means, np.float64)  # (clusters, bands)
    matrices, offsets = [], []
    for cluster_basis, mean in zip(basis, means, strict=True):
        basis_xyz = np.stack([integrate(row) for row in cluster_basis], axis=1)  # (3, 3)
        a_xyz = cluster_basis.T @ np.linalg.inv(basis_xyz)  # (bands, 3)
        offsets.append(mean - a_xyz @ integrate(mean))
        matrices.append(a_xyz @ rgb_to_xyz)

    selector = np.asarray(dataset.selector_array, np.float64)  # rows: origin, axis, <=, >

    def child(index: float) -> int:
        # colour: a negative index is the node -index, a non-negative one a cluster
        return -int(index) if index < 0 else -1 - int(index)

    return SpectralMaps(
        wavelengths_nm=wavelengths,
        rgb_to_xyz=rgb_to_xyz,
        tree_axis=selector[:, 1].astype(np.int64),
        tree_threshold=selector[:, 0].copy(),
        tree_child=np.array([[child(row[2]), child(row[3])] for row in selector], np.int64),
        cluster_matrix=np.stack(matrices),
        cluster_offset=np.stack(offsets),
        provenance=(
            f"colour-science {colour.__version__} DATASET_REFERENCE_OTSU2018; "
            "CIE 1931 2 Degree Standard Observer, illuminant D65, sd_to_XYZ ASTM E308; "
            "sRGB (IEC 61966-2-1) matrix, no chromatic adaptation"
        ),
    )


def reference_spectra(rgb: np.ndarray, *, clip: bool) -> np.ndarray:
    """(N, 3) sRGB in [0, 1] → (N, 36) by colour-science, one colour at a time."""
    colour = _import_colour()
    from colour.recovery import XYZ_to_sd_Otsu2018

    xyz = colour.sRGB_to_XYZ(rgb)
    return np.stack([XYZ_to_sd_Otsu2018(value, clip=clip).values for value in xyz])


def check_maps(maps: SpectralMaps, n_colours: int = 200, seed: int = 0) -> tuple[float, float]:
    """Largest |difference| to colour-science over random colours: (unclipped, clipped)."""
    rng = np.random.default_rng(seed)
    rgb = rng.uniform(0.05, 1.0, (n_colours, 3))
    lin = srgb_to_linear(rgb)
    xyz = lin @ maps.rgb_to_xyz.T
    xy = xyz[:, :2] / xyz.sum(axis=1, keepdims=True)
    ours = np.empty((n_colours, maps.wavelengths_nm.size))
    for i in range(n_colours):
        node = 0
        while node >= 0:
            holds = xy[i, maps.tree_axis[node]] <= maps.tree_threshold[node]
            node = int(maps.tree_child[node, 0 if holds else 1])
        cluster = -1 - node
        ours[i] = maps.cluster_matrix[cluster] @ lin[i] + maps.cluster_offset[cluster]
    unclipped = float(np.abs(ours - reference_spectra(rgb, clip=False)).max())
    clipped = float(np.abs(np.clip(ours, 0, 1) - reference_spectra(rgb, clip=True)).max())
    return unclipped, clipped


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_MAPS_PATH, help="the .npz to write")
    parser.add_argument("--force", action="store_true", help="replace an existing --out")
    args = parser.parse_args()
    if args.out.exists() and not args.force:
        print(f"error: {args.out} exists (use --force to replace it)", file=sys.stderr)
        return 2
    if not args.out.parent.is_dir():
        print(f"error: {args.out.parent} is not a directory", file=sys.stderr)
        return 2

    # colour-science reports, as warnings, each observer/illuminant alignment it makes
    _import_colour().utilities.filter_warnings(colour_runtime_warnings=True)
    maps = compute_maps()
    unclipped, clipped = check_maps(maps)
    print(f"max |ours - colour-science| on 200 colours: {unclipped:.3g} raw, {clipped:.3g} clipped")
    if max(unclipped, clipped) > TOLERANCE:
        print(
            f"error: the maps differ from colour-science by more than {TOLERANCE}", file=sys.stderr
        )
        return 1

    write_maps(args.out, maps)
    loaded = load_maps(args.out)
    print(f"wrote {args.out} ({args.out.stat().st_size} bytes): {loaded.provenance}")
    for name in (
        "wavelengths_nm",
        "rgb_to_xyz",
        "tree_axis",
        "tree_threshold",
        "tree_child",
        "cluster_matrix",
        "cluster_offset",
    ):
        value = getattr(loaded, name)
        print(f"  {name:15s} {value.dtype} {value.shape}")
    print(f"  wavelengths {loaded.wavelengths_nm[0]:g}..{loaded.wavelengths_nm[-1]:g} nm")
    for node in range(loaded.n_nodes):
        axis = "xy"[loaded.tree_axis[node]]
        lesser, greater = (
            f"node {v}" if v >= 0 else f"cluster {-1 - v}" for v in loaded.tree_child[node]
        )
        print(f"  node {node}: {axis} <= {loaded.tree_threshold[node]:.15g} ? {lesser} : {greater}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
