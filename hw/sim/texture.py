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


class TriplanarSampler:
    """Samples a multi-channel periodic tile (S, S, C) at 3D points, triplanarly.

    The tile is stored quantised to uint8 (256 levels over its range; sampling 8-bit texels is
    about twice as fast as float ones). Each plane uses the tile offset differently, so the
    three projections do not line up into visible repeats.
    """

    def __init__(self, tile: np.ndarray, texel_mm: float) -> None:
        if tile.ndim != 3 or tile.shape[0] != tile.shape[1] or tile.shape[2] > 4:
            raise ValueError(f"tile must be (S, S, C≤4), got {tile.shape}")
        self._step = max(float(np.abs(tile).max()), 1e-12) / 127.0
        self.tile = np.clip(np.round(tile / self._step) + 128, 0, 255).astype(np.uint8)
        self.texel_mm = float(texel_mm)
        self._offsets = ((0.0, 0.0), (317.0, 151.0), (611.0, 433.0))

    def sample(self, points_mm: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """Tile channels (H, W, C) at points and unit normals given as component planes
        (3, H, W): x, y, z in mm, and the normal's x, y, z."""
        if points_mm.ndim != 3 or points_mm.shape[0] != 3:
            raise ValueError(f"points_mm must be (3, H, W), got {points_mm.shape}")
        scale = np.float32(1.0 / self.texel_mm)
        weights = normals * normals
        weights *= weights  # blend weights ∝ n⁴: narrow transitions between the planes
        coords = points_mm * scale
        # plane ⟂ x uses (y, z), plane ⟂ y uses (z, x), plane ⟂ z uses (x, y)
        planes = [
            cv2.remap(
                self.tile,
                coords[a] + np.float32(self._offsets[axis][0]),
                coords[b] + np.float32(self._offsets[axis][1]),
                cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_WRAP,
            )
            for axis, (a, b) in enumerate(((1, 2), (2, 0), (0, 1)))
        ]
        xy = cv2.blendLinear(planes[0], planes[1], weights[0], weights[1])
        codes = cv2.blendLinear(xy, planes[2], weights[0] + weights[1], weights[2])
        values = codes.astype(np.float32)
        values -= np.float32(128.0)
        values *= np.float32(self._step)
        return values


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
