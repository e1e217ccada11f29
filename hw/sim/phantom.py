"""A synthetic knee joint in millimetres: labelled triangle meshes and procedural appearance.

The knee frame has its origin in the joint space between the femoral condyles and the tibial
plateau, x lateral, y anterior and z proximal (towards the hip). `knee_phantom()` builds:

- two femoral condyles (perturbed ellipsoids, ~15 × 26 × 21 mm semi-axes) and the trochlea
  above them, and the tibial plateau with its two shallow dishes and the tibial spines, all
  cartilage (class 1);
- the medial (C-shaped) and lateral (nearly O-shaped) menisci, wedge-section rings lying on the
  plateau under each condyle (class 2);
- the ACL, a tapered, flattened cylinder from the lateral condyle's inner wall to the front of
  the tibial spines (class 3);
- the PCL, Hoffa's fat pad, synovial folds and the joint capsule around everything (class 4).

A `Phantom` holds the parts in the world frame (``T_world_phantom`` places the knee) and knows
how its surfaces look in one of two looks: ``"printed"`` (a 3D-printed, painted phantom: rich
high-frequency texture, the out-of-distribution training domain) or ``"cadaver"`` (pale, smooth,
low-texture tissue, the in-distribution test domain). Albedo is a procedural function of the 3D
surface point, so no UV maps are involved and every view sees the same texture.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from hw.classes import ACL, CARTILAGE, MENISCUS, N_CLASSES, OTHER
from hw.sim.motion import SweepMotion, look_at, make_pose
from hw.sim.texture import TriplanarSampler, detail_tile, value_noise

Look = Literal["printed", "cadaver"]
LOOKS: tuple[Look, ...] = ("printed", "cadaver")


# The knee sits 250 mm in front of the tracker's field generator, where `SweepMotion` sweeps.
DEFAULT_T_WORLD_KNEE = make_pose(Rotation.identity(), np.array([0.0, 0.0, -250.0]))


@dataclass(frozen=True)
class Part:
    """One labelled surface: vertices (V, 3) mm and triangles (T, 3) vertex indices."""

    name: str
    label: int
    vertices: np.ndarray
    triangles: np.ndarray

    def transformed(self, T_b_a: np.ndarray) -> Part:
        """The same part with its vertices mapped from frame a to frame b."""
        vertices = self.vertices @ T_b_a[:3, :3].T + T_b_a[:3, 3]
        return Part(self.name, self.label, vertices, self.triangles)


@dataclass(frozen=True)
class Material:
    """How one class looks: linear albedo (BGR, 0–1), how strongly the look's texture modulates
    it (relative albedo change per unit of texture), and Blinn-Phong specular strength and
    shininess."""

    albedo_bgr: tuple[float, float, float]
    texture: float
    specular: float
    shininess: float


_BG = Material((0.0, 0.0, 0.0), 0.0, 0.0, 1.0)
MATERIALS: dict[Look, tuple[Material, ...]] = {
    "printed": (
        _BG,
        Material((0.62, 0.80, 0.86), 1.0, 0.35, 40.0),
        Material((0.70, 0.82, 0.92), 0.8, 0.35, 40.0),
        Material((0.48, 0.62, 0.88), 1.1, 0.30, 30.0),
        Material((0.36, 0.52, 0.92), 1.3, 0.25, 25.0),
    ),
    "cadaver": (
        _BG,
        Material((0.64, 0.75, 0.90), 1.0, 0.9, 160.0),
        Material((0.72, 0.80, 0.92), 1.0, 0.8, 120.0),
        Material((0.52, 0.62, 0.90), 1.0, 0.6, 80.0),
        Material((0.34, 0.42, 0.88), 1.2, 0.6, 60.0),
    ),
}
# Each look's texture: the BGR albedo modulation per unit of the tile's pattern channels
# (rows: grain, spots, fibres, blotches), before the per-class `Material.texture` strength.
TEXTURE_MIX: dict[Look, np.ndarray] = {
    "printed": np.array(
        [[0.10, 0.10, 0.10], [0.24, 0.20, 0.12], [0.09, 0.09, 0.09], [0.20, 0.10, 0.0]]
    ),
    "cadaver": np.array(
        [[0.015, 0.015, 0.015], [0.0, 0.0, 0.0], [0.012, 0.012, 0.012], [0.07, 0.05, 0.03]]
    ),
}


class Phantom:
    """Labelled meshes in the world frame plus their procedural appearance.

    ``parts`` are given in the phantom's own frame and placed with ``T_world_phantom``;
    ``viewpoints`` are (eye, target) pairs in the phantom frame (mm) that `suggested_views`
    turns into camera poses. ``seed`` fixes the texture tile.
    """

    def __init__(
        self,
        parts: Sequence[Part],
        look: Look = "printed",
        seed: int = 0,
        T_world_phantom: np.ndarray | None = None,
        viewpoints: Sequence[tuple[Sequence[float], Sequence[float]]] = (),
    ) -> None:
        if look not in LOOKS:
            raise ValueError(f"look must be one of {LOOKS}, got {look!r}")
        for part in parts:
            if not 1 <= part.label < N_CLASSES:
                raise ValueError(
                    f"part {part.name!r} has label {part.label}, not in 1..{N_CLASSES - 1}"
                )
        self.T_world_phantom = np.eye(4) if T_world_phantom is None else np.array(T_world_phantom)
        self.parts = tuple(p.transformed(self.T_world_phantom) for p in parts)
        self.look: Look = look
        self.seed = int(seed)
        self.viewpoints = tuple((np.array(e, float), np.array(t, float)) for e, t in viewpoints)
        self.materials = MATERIALS[look]
        tile = detail_tile(self.seed)
        colour_tile = tile.pixels @ TEXTURE_MIX[look].astype(np.float32)
        self._sampler = TriplanarSampler(colour_tile, tile.texel_mm)
        self.albedo_bgr = np.array([m.albedo_bgr for m in self.materials], dtype=np.float32)
        self._texture_bgr = self.albedo_bgr * np.array(
            [[m.texture] for m in self.materials], dtype=np.float32
        )
        self.specular = np.array([m.specular for m in self.materials], dtype=np.float32)
        self.shininess = np.array([m.shininess for m in self.materials], dtype=np.float32)

    @functools.cached_property
    def vertices(self) -> np.ndarray:
        """All parts' vertices, (V, 3) float64, world mm."""
        return np.concatenate([p.vertices for p in self.parts])

    @functools.cached_property
    def triangles(self) -> np.ndarray:
        """All parts' triangles indexing `vertices`, (T, 3) int32."""
        offsets = np.cumsum([0] + [len(p.vertices) for p in self.parts[:-1]])
        shifted = [p.triangles + o for p, o in zip(self.parts, offsets, strict=True)]
        return np.concatenate(shifted).astype(np.int32)

    @functools.cached_property
    def triangle_labels(self) -> np.ndarray:
        """The class of each triangle, (T,) uint8."""
        return np.concatenate(
            [np.full(len(p.triangles), p.label, dtype=np.uint8) for p in self.parts]
        )

    @functools.cached_property
    def vertex_normals(self) -> np.ndarray:
        """Area-weighted unit vertex normals, (V, 3) float64 (orientation per part arbitrary)."""
        return np.concatenate([_vertex_normals(p) for p in self.parts])

    @property
    def meshes(self) -> dict[int, o3d.geometry.TriangleMesh]:
        """One Open3D mesh per class present (label → mesh), world mm, e.g. for map scoring."""
        meshes: dict[int, o3d.geometry.TriangleMesh] = {}
        for label in sorted({p.label for p in self.parts}):
            mesh = o3d.geometry.TriangleMesh()
            for part in (p for p in self.parts if p.label == label):
                mesh += o3d.geometry.TriangleMesh(
                    o3d.utility.Vector3dVector(part.vertices),
                    o3d.utility.Vector3iVector(part.triangles.astype(np.int32)),
                )
            mesh.compute_vertex_normals()
            meshes[label] = mesh
        return meshes

    def albedo(
        self,
        points_mm: np.ndarray,
        normals: np.ndarray,
        labels: np.ndarray,
        origin_mm: np.ndarray | None = None,
    ) -> np.ndarray:
        """Linear BGR albedo (H, W, 3) float32 of surface points with unit normals, both given as
        component planes (3, H, W) in world mm, and classes (H, W); background gets 0.
        ``origin_mm`` (a point near them, e.g. the camera) only keeps the texture lookup exact
        far from the world origin (see `TriplanarSampler`)."""
        return np.moveaxis(self.albedo_planes(points_mm, normals, labels, origin_mm), 0, -1)

    def albedo_planes(
        self,
        points_mm: np.ndarray,
        normals: np.ndarray,
        labels: np.ndarray,
        origin_mm: np.ndarray | None = None,
    ) -> np.ndarray:
        """`albedo` as B, G, R planes (3, H, W) float32, contiguous (what the renderer uses)."""
        codes = cv2.split(self._sampler.sample_codes(points_mm, normals, origin_mm))
        row = np.take(self._albedo_lut_rows, labels, axis=1)  # (3, H, W): LUT row starts
        for channel in range(3):
            row[channel] += codes[channel]
        return np.take(self._albedo_lut, row)

    @functools.cached_property
    def _albedo_lut(self) -> np.ndarray:
        """max(albedo + texture strength · value, 0) for every (label, channel, 8-bit texture
        code), flattened; `_albedo_lut_base` holds each (label, channel)'s row start."""
        values = (np.arange(256, dtype=np.float64) - 128.0) * self._sampler.step
        lut = self.albedo_bgr[:, :, None] + self._texture_bgr[:, :, None] * values
        return np.maximum(lut, 0.0).astype(np.float32).reshape(-1)

    @functools.cached_property
    def _albedo_lut_rows(self) -> np.ndarray:
        rows = np.arange(3)[:, None] + 3 * np.arange(len(self.materials))  # (channel, label)
        return (256 * rows).astype(np.intp)  # take() would convert any other index type

    def suggested_views(self) -> list[np.ndarray]:
        """Camera poses `T_world_cam` (4×4, mm) that look into the joint from the portals."""
        return [self.T_world_phantom @ look_at(eye, target) for eye, target in self.viewpoints]

    def portal_motion(self, view: int = 0, amplitude_mm: float = 3.0) -> SweepMotion:
        """A slow sweep of the camera around suggested view ``view`` (a few mm, a few degrees),
        as an arthroscopist would make; a `Motion` giving `T_world_cam`."""
        T_world_cam = self.suggested_views()[view]
        return SweepMotion(
            centre_mm=tuple(T_world_cam[:3, 3]),
            amplitude_mm=(amplitude_mm, 0.6 * amplitude_mm, 0.5 * amplitude_mm),
            period_s=(7.0, 5.3, 9.1),
            phase_rad=(0.0, 0.9, 2.1),
            base_rotvec_rad=tuple(Rotation.from_matrix(T_world_cam[:3, :3]).as_rotvec()),
            rotation_amplitude_rad=(0.12, 0.18, 0.10),
            rotation_period_s=(6.1, 8.3, 11.0),
        )


def _vertex_normals(part: Part) -> np.ndarray:
    v, t = part.vertices, part.triangles
    face = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    normals = np.zeros_like(v)
    for k in range(3):
        np.add.at(normals, t[:, k], face)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return normals / np.maximum(length, 1e-12)


# --- geometry builders (phantom frame, mm) -----------------------------------------------------


def grid_triangles(
    rows: int, cols: int, wrap_cols: bool = False, wrap_rows: bool = False
) -> np.ndarray:
    """Triangles (T, 3) of a rows × cols vertex grid (row-major), optionally closed around."""
    r = np.arange(rows if wrap_rows else rows - 1)
    c = np.arange(cols if wrap_cols else cols - 1)
    rr, cc = (a.reshape(-1) for a in np.meshgrid(r, c, indexing="ij"))
    a = rr * cols + cc
    b = rr * cols + (cc + 1) % cols
    d = ((rr + 1) % rows) * cols + cc
    e = ((rr + 1) % rows) * cols + (cc + 1) % cols
    return np.concatenate([np.stack([a, d, b], 1), np.stack([b, d, e], 1)]).astype(np.int32)


def ellipsoid(
    name: str,
    label: int,
    centre: Sequence[float],
    radii: Sequence[float],
    resolution: int,
    bump_mm: float = 0.0,
    bump_wavelength_mm: float = 8.0,
    seed: int = 0,
) -> Part:
    """An ellipsoid whose surface is pushed along its normals by smooth noise of ``bump_mm``."""
    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=resolution)
    unit = np.asarray(sphere.vertices)
    vertices = unit * np.asarray(radii) + np.asarray(centre)
    if bump_mm:
        normal = unit / np.asarray(radii)
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        vertices += bump_mm * value_noise(vertices, bump_wavelength_mm, seed)[:, None] * normal
    return Part(name, label, vertices, np.asarray(sphere.triangles, dtype=np.int32))


def tapered_cylinder(
    name: str,
    label: int,
    start: Sequence[float],
    end: Sequence[float],
    radius_start: float,
    radius_end: float,
    flatten: float = 1.0,
    segments: int = 48,
    rings: int = 60,
) -> Part:
    """A closed-ended tube from ``start`` to ``end`` whose radius tapers linearly; the cross
    section is an ellipse with axis ratio ``flatten``. The ends are rounded shut."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    axis = end - start
    length = np.linalg.norm(axis)
    z = axis / length
    x = np.cross(z, [0.0, 0.0, 1.0] if abs(z[2]) < 0.9 else [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    s = np.linspace(0.0, 1.0, rings)
    cap = np.sqrt(np.clip(np.minimum(s, 1.0 - s) * length / 1.5, 0.0, 1.0))  # rounded ends
    radius = (radius_start + (radius_end - radius_start) * s) * cap
    phi = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    ring = np.cos(phi)[:, None] * x + flatten * np.sin(phi)[:, None] * y  # (segments, 3)
    vertices = start + s[:, None, None] * axis + radius[:, None, None] * ring[None]
    return Part(name, label, vertices.reshape(-1, 3), grid_triangles(rings, segments, True))


def plateau_height(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Height (mm) of the tibial plateau's cartilage surface in the knee frame."""

    def bump(cx: float, cy: float, sx: float, sy: float) -> np.ndarray:
        return np.exp(-(((x - cx) / sx) ** 2) - ((y - cy) / sy) ** 2)

    rim = ((x / 47.0) ** 6 + (y / 32.0) ** 6) ** (1.0 / 6.0)
    edge = np.clip((rim - 0.8) / 0.2, 0.0, 1.0)
    return (
        -1.0
        - 2.2 * bump(-20.0, 0.0, 13.0, 17.0)
        - 1.4 * bump(20.0, 0.0, 12.0, 15.0)
        + 2.6 * bump(-3.0, -2.0, 2.5, 7.0)
        + 2.2 * bump(3.0, -3.0, 2.5, 6.0)
        - 22.0 * edge * edge * (3.0 - 2.0 * edge)
    )


def tibial_plateau(seed: int, step_mm: float = 0.5) -> Part:
    """The tibial plateau as a height field over ±52 × ±37 mm, dropping away at the rim."""
    xs = np.arange(-52.0, 52.0 + step_mm / 2, step_mm)
    ys = np.arange(-37.0, 37.0 + step_mm / 2, step_mm)
    xx, yy = np.meshgrid(xs, ys)
    zz = plateau_height(xx, yy)
    vertices = np.stack([xx, yy, zz], axis=-1).reshape(-1, 3)
    vertices[:, 2] += 0.25 * value_noise(vertices, 6.0, seed + 11)
    return Part("tibial plateau", CARTILAGE, vertices, grid_triangles(len(ys), len(xs)))


def meniscus(
    name: str,
    centre: Sequence[float],
    semi_axes: Sequence[float],
    gap_centre_rad: float,
    gap_rad: float,
    half_width_mm: float = 5.0,
    height_mm: float = 3.5,
    arc_samples: int = 240,
    section_samples: int = 20,
) -> Part:
    """A wedge-section ring lying on the plateau: thin at its inner edge, ``height_mm`` at its
    outer rim, open over ``gap_rad`` around ``gap_centre_rad`` and thinning into its horns."""
    theta = gap_centre_rad + gap_rad / 2 + np.linspace(0.0, 2 * np.pi - gap_rad, arc_samples)
    along = np.linspace(0.0, 1.0, arc_samples)
    taper = np.clip(np.sin(np.pi * along) * 3.0, 0.02, 1.0)  # horns
    s = np.linspace(-1.0, 1.0, section_samples)
    # closed loop around the section: bottom inner→outer, then top outer→inner
    s_loop = np.concatenate([s, s[::-1][1:-1]])
    top = np.concatenate([np.zeros(section_samples), np.ones(section_samples - 2)])
    width = half_width_mm * np.sqrt(taper)[:, None] * s_loop[None, :]
    rx = semi_axes[0] + width
    ry = semi_axes[1] + width
    x = centre[0] + rx * np.cos(theta)[:, None]
    y = centre[1] + ry * np.sin(theta)[:, None]
    profile = 0.2 + height_mm * ((s_loop + 1.0) / 2.0) ** 1.4
    z = plateau_height(x, y) + 0.1 + top[None, :] * taper[:, None] * profile[None, :]
    vertices = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    triangles = grid_triangles(arc_samples, len(s_loop), wrap_cols=True)
    return Part(name, MENISCUS, vertices, triangles)


@functools.lru_cache(maxsize=8)
def knee_parts(seed: int = 0) -> tuple[Part, ...]:
    """The knee's labelled parts in the knee frame (mm); ``seed`` perturbs the shapes. Made once
    per process and seed (half a second), their arrays read-only."""
    rng = np.random.default_rng(seed + 1000)
    parts = [
        ellipsoid("medial condyle", CARTILAGE, (-20, -2, 21), (15, 26, 21), 100, 0.5, 9, seed),
        ellipsoid("lateral condyle", CARTILAGE, (20, -3, 21), (14, 25, 21), 100, 0.5, 9, seed + 1),
        ellipsoid("trochlea", CARTILAGE, (0, 8, 41), (38, 22, 20), 80, 0.8, 12, seed + 2),
        tibial_plateau(seed),
        meniscus("medial meniscus", (-21, 0), (14.0, 16.0), gap_centre_rad=0.0, gap_rad=1.0),
        meniscus("lateral meniscus", (21, -1), (11.5, 13.0), gap_centre_rad=np.pi, gap_rad=0.45),
        tapered_cylinder("ACL", ACL, (8.5, -13.0, 13.5), (-2.0, 7.5, -1.5), 4.5, 5.5, 0.6),
        tapered_cylinder("PCL", OTHER, (-8.5, -9.0, 14.0), (0.0, -27.0, -6.0), 4.5, 4.0, 0.8),
        ellipsoid("fat pad", OTHER, (0, 34, -7), (30, 11, 9), 60, 1.2, 6, seed + 3),
        ellipsoid("capsule", OTHER, (0, -2, 8), (64, 47, 47), 90, 2.0, 10, seed + 4),
    ]
    for k in range(8):  # synovial folds along the gutters and the rim of the plateau
        angle = rng.uniform(0, 2 * np.pi)
        centre = (50 * np.cos(angle), 33 * np.sin(angle), rng.uniform(-6, 4))
        radii = rng.uniform(4, 9, 3)
        parts.append(
            ellipsoid(f"synovial fold {k}", OTHER, centre, radii, 30, 0.6, 4, seed + 5 + k)
        )
    for part in parts:
        part.vertices.flags.writeable = part.triangles.flags.writeable = False
    return tuple(parts)


# Portal views in the knee frame: (eye, target), mm.
KNEE_VIEWPOINTS = (
    ((-8.0, 24.0, 10.0), (-23.0, -2.0, 0.0)),  # medial compartment, anteromedial portal
    ((8.0, 24.0, 10.0), (22.0, -3.0, 0.0)),  # lateral compartment, anterolateral portal
    ((1.0, 22.0, 9.0), (1.0, -8.0, 5.0)),  # the notch and the ACL
    ((-6.0, 14.0, 8.0), (-26.0, 6.0, -1.0)),  # close to the medial meniscus' anterior horn
    ((3.0, 14.0, 7.0), (1.0, -4.0, 5.0)),  # close to the ACL
    ((14.0, 26.0, 10.0), (8.0, -10.0, 3.0)),  # lateral condyle and notch, oblique
)


def knee_phantom(
    look: Look = "printed", seed: int = 0, T_world_knee: np.ndarray = DEFAULT_T_WORLD_KNEE
) -> Phantom:
    """The synthetic knee placed at ``T_world_knee``; same ``seed`` ⇒ same shape in both looks."""
    return Phantom(knee_parts(seed), look, seed, T_world_knee, KNEE_VIEWPOINTS)
