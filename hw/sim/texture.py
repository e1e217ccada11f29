"""Procedural surface texture without UV maps: periodic noise tiles sampled triplanarly.

A `DetailTile` is a square, seamlessly periodic image of four zero-mean, unit-variance pattern
channels, synthesised once from seeded white noise by spectral filtering (periodic by
construction, so it wraps without seams):

- 0 ``grain``: fine isotropic fractal noise (wavelengths ~0.15–2 mm);
- 1 ``spots``: scattered soft disks 0.2–1.2 mm across;
- 2 ``fibres``: fine noise stretched along the tile's first axis (collagen-like streaks);
- 3 ``blotches``: coarse, smooth colour-field noise (wavelengths ~3–15 mm).

`TriplanarSampler` evaluates such a tile (or a colour mix of its channels) at 3D surface points
(mm): it projects each point onto the three coordinate planes, samples each projection bilinearly
(`cv2.remap`, wrapping) and blends the three with weights from the surface normal. The texture
is therefore a fixed function of the 3D point, identical in every view and eye.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np


def _bandpass_noise(
    rng: np.random.Generator,
    size: int,
    texel_mm: float,
    min_wavelength_mm: float,
    max_wavelength_mm: float,
    slope: float = 1.0,
    stretch: float = 1.0,
) -> np.ndarray:
    """Periodic noise with power between two wavelengths, amplitude ∝ 1/f^slope."""
    freq = np.fft.fftfreq(size, d=texel_mm)  # cycles per mm
    fu, fv = np.meshgrid(freq, freq, indexing="xy")
    f = np.hypot(fu / stretch, fv)
    band = (f >= 1.0 / max_wavelength_mm) & (f <= 1.0 / min_wavelength_mm)
    amplitude = np.where(band, 1.0 / np.maximum(f, 1e-9) ** slope, 0.0)
    spectrum = np.fft.fft2(rng.standard_normal((size, size))) * amplitude
    return np.real(np.fft.ifft2(spectrum))


def _spots(rng: np.random.Generator, size: int, texel_mm: float) -> np.ndarray:
    """Soft disks of random size at random places, painted periodically (wrapping the edges)."""
    field = np.zeros((size, size))
    area_mm2 = (size * texel_mm) ** 2
    for _ in range(int(area_mm2 * 0.35)):
        radius = rng.uniform(0.1, 0.6) / texel_mm
        centre = rng.uniform(0, size, 2)
        strength = rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 1.0)
        r = int(np.ceil(radius * 1.5))
        ys = np.arange(int(centre[1]) - r, int(centre[1]) + r + 1)
        xs = np.arange(int(centre[0]) - r, int(centre[0]) + r + 1)
        d = np.hypot(xs[None, :] - centre[0], ys[:, None] - centre[1]) / radius
        disk = strength * np.clip(1.5 - d, 0.0, 1.0)
        field[np.ix_(ys % size, xs % size)] += disk
    return field


def _standardise(field: np.ndarray) -> np.ndarray:
    return (field - field.mean()) / max(float(field.std()), 1e-12)


class DetailTile:
    """A seamless (size × size × 4) float32 pattern tile, ``texel_mm`` millimetres per texel."""

    def __init__(self, seed: int, size: int = 1024, texel_mm: float = 0.04) -> None:
        if size < 16 or size & (size - 1):
            raise ValueError(f"tile size must be a power of two >= 16, got {size}")
        rng = np.random.default_rng(seed)
        grain = _bandpass_noise(rng, size, texel_mm, 0.15, 2.0, slope=0.6)
        spots = _spots(rng, size, texel_mm)
        fibres = _bandpass_noise(rng, size, texel_mm, 0.12, 3.0, slope=0.5, stretch=0.08)
        blotches = _bandpass_noise(rng, size, texel_mm, 3.0, 15.0, slope=1.0)
        channels = [_standardise(c) for c in (grain, spots, fibres, blotches)]
        self.pixels = np.stack(channels, axis=-1).astype(np.float32)
        self.texel_mm = float(texel_mm)


@functools.lru_cache(maxsize=4)
def detail_tile(seed: int, size: int = 1024, texel_mm: float = 0.04) -> DetailTile:
    """``DetailTile(seed, size, texel_mm)`` made once per process (about a second each; 16 MB
    at the default size), its pixels read-only: every phantom of one seed shares it."""
    tile = DetailTile(seed, size, texel_mm)
    tile.pixels.flags.writeable = False
    return tile


class TriplanarSampler:
    """Samples a multi-channel periodic tile (S, S, C) at 3D points, triplanarly.

    The tile is stored quantised to uint8 (256 levels over its range; sampling 8-bit texels is
    about twice as fast as float ones); `sample_codes` returns those 8-bit codes and
    ``(codes − 128) · step`` are the values (`sample`). Each plane uses the tile offset
    differently, so the three projections do not line up into visible repeats.

    Texture coordinates are converted once to OpenCV's fixed-point maps (1/32 texel) and wrapped
    onto the tile with a bit mask (S is a power of two), so every lookup falls inside the tile;
    ``origin_mm``, a point near the samples (the camera), keeps those int16 coordinates within
    ±32767 texels (±1.3 m at 0.04 mm texels) of it. It does not change the result: the
    reference is rounded to whole tile periods.
    """

    def __init__(self, tile: np.ndarray, texel_mm: float) -> None:
        if tile.ndim != 3 or tile.shape[0] != tile.shape[1] or tile.shape[2] > 4:
            raise ValueError(f"tile must be (S, S, C≤4), got {tile.shape}")
        size = tile.shape[0]
        if size < 2 or size & (size - 1) or size > 16384:
            raise ValueError(f"tile size must be a power of two in 2..16384, got {size}")
        self.step = max(float(np.abs(tile).max()), 1e-12) / 127.0
        self.tile = np.clip(np.round(tile / self.step) + 128, 0, 255).astype(np.uint8)
        self.texel_mm = float(texel_mm)
        # Fixed-point map entries are (x, y) int16 pairs, handled two at a time as one int32:
        # mask both to the tile, add both offsets (no carry: each stays below 2¹⁵), mask again.
        self._mask = np.int32((size - 1) | (size - 1) << 16)
        self._offsets = tuple(np.int32(a | b << 16) for a, b in ((0, 0), (317, 151), (611, 433)))

    def sample(
        self, points_mm: np.ndarray, normals: np.ndarray, origin_mm: np.ndarray | None = None
    ) -> np.ndarray:
        """Tile channels (H, W, C) float32 at points and unit normals given as component planes
        (3, H, W): x, y, z in mm, and the normal's x, y, z."""
        values = self.sample_codes(points_mm, normals, origin_mm).astype(np.float32)
        values -= np.float32(128.0)
        values *= np.float32(self.step)
        return values

    def sample_codes(
        self, points_mm: np.ndarray, normals: np.ndarray, origin_mm: np.ndarray | None = None
    ) -> np.ndarray:
        """The tile's 8-bit codes (H, W, C) uint8 at points and unit normals (3, H, W)."""
        if points_mm.ndim != 3 or points_mm.shape[0] != 3:
            raise ValueError(f"points_mm must be (3, H, W), got {points_mm.shape}")
        scale = np.float32(1.0 / self.texel_mm)
        period_mm = self.tile.shape[0] * self.texel_mm
        origin = np.zeros(3) if origin_mm is None else np.asarray(origin_mm, dtype=np.float64)
        shift = (np.round(origin / period_mm) * period_mm / self.texel_mm).astype(np.float32)
        coords = [points_mm[k] * scale - shift[k] for k in range(3)]
        # plane ⟂ x uses (y, z), plane ⟂ y uses (z, x), plane ⟂ z uses (x, y)
        planes = []
        for offset, (a, b) in zip(self._offsets, ((1, 2), (2, 0), (0, 1)), strict=True):
            whole, fraction = cv2.convertMaps(coords[a], coords[b], cv2.CV_16SC2)
            pairs = whole.view(np.int32)  # wrap onto the tile (two's complement: negatives too)
            pairs &= self._mask
            if offset:
                pairs += offset
                pairs &= self._mask
            planes.append(
                cv2.remap(self.tile, whole, fraction, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
            )
        weights = normals * normals
        weights *= weights  # blend weights ∝ n⁴: narrow transitions between the planes
        xy = cv2.blendLinear(planes[0], planes[1], weights[0], weights[1])
        return cv2.blendLinear(xy, planes[2], weights[0] + weights[1], weights[2])


def value_noise(
    points_mm: np.ndarray, wavelength_mm: float, seed: int, octaves: int = 3
) -> np.ndarray:
    """Smooth fractal value noise in [-1, 1] at 3D points (N, 3) mm; for baking into vertices."""
    rng = np.random.default_rng(seed)
    lattice = rng.uniform(-1.0, 1.0, (64, 64, 64))
    total = np.zeros(len(points_mm))
    norm = 0.0
    for octave in range(octaves):
        q = points_mm / (wavelength_mm / 2**octave) + rng.uniform(0, 64, 3)
        base = np.floor(q).astype(np.int64)
        frac = q - base
        smooth = frac * frac * (3.0 - 2.0 * frac)
        value = np.zeros(len(points_mm))
        for corner in range(8):
            offset = np.array([(corner >> k) & 1 for k in range(3)])
            idx = (base + offset) % 64
            weight = np.prod(np.where(offset, smooth, 1.0 - smooth), axis=1)
            value += weight * lattice[idx[:, 0], idx[:, 1], idx[:, 2]]
        amplitude = 0.5**octave
        total += amplitude * value
        norm += amplitude
    return total / norm
