"""A semantic TSDF volume in millimetres: Open3D's tensor `VoxelBlockGrid` for the geometry and
the image colour (its C++ `integrate`), plus per-voxel class evidence updated with numpy.

Layout. The grid holds blocks of r³ voxels (r = `block_resolution`, 8) in one buffer of
`capacity_blocks` slots; each attribute is an array (capacity, r, r, r, channels) indexed by a
block's buffer index, its voxels in (z, y, x) order. Voxel (x, y, z) of the block with key
(bx, by, bz) sits at ``voxel_mm · (r·b + (x, y, z))`` in the world (its corner, as in Open3D).
Attributes: ``tsdf`` float32, ``weight`` uint16 (frames), ``color`` uint16 RGB 0–255 (the
running mean of the image colour), ``evidence`` C channels: uint16 label counts, or float32
sums of log-probabilities ``log max(p, 1e-4)`` when the frames come with softmax probabilities.
Bytes per voxel: 4 + 2 + 6 + 2C (counts) or 4C (log-probabilities), i.e. 11 KiB or 16 KiB per
8³ block with C = 5.

Image colour is optional (`VolumeConfig.image_colour`): a map shown in class colours needs
none, and Open3D's integrate with the colour attribute costs ~45–55 % more than without
(`bench/fusion.py`, 2 threads at load 5–6: 23.2 against 15.9 ms a frame). Without it the grid
has no ``color`` and a float32 ``weight`` (Open3D's depth-only integrate takes float weights
alone; the frame counts are exact in float32 far beyond `MAX_COUNTED_FRAMES`): bytes per voxel
4 + 4 + 2C or 4C. The tsdf and weights, and so the mesh and its labels, are the same with and
without it (`tests/fusion/test_volume.py`).

Capacity, and the memory bound. The grid never grows: `has_room` tells whether a frame's
blocks still fit, and the chunker closes the chunk when they do not, so a volume's memory is
``capacity_blocks × bytes per block`` (8192 blocks: 90 MiB with counts, 130 MiB with
log-probabilities) and Open3D never rehashes — so the buffer indices of the evidence never
move. (A 256² frame of the knee at 0.25 mm touches ~1300 blocks; a 200-frame sweep ~3300.)

Evidence update (`integrate`). Open3D integrates tsdf, weight and colour in C++; then every
voxel of the frame's blocks is projected with numpy on zero-copy views of the grid's buffers:
the projective coordinates of a voxel are those of its block's corner plus those of its offset
in the block (one broadcast add per coordinate), the depth under it is looked up with
`cv2.remap` (nearest pixel), and the voxels within the truncation band, ``|depth − z| <
trunc``, get one vote for the class of that pixel (or its log-probabilities), which is looked
up for those voxels alone (rounded as the remap rounds: a band holds ~1/3 of the voxels). That is
the set of voxels whose TSDF the frame moved, less the free space in front of the band.

Pixel centres: our pixel (u, v) has its centre at (u, v) (OpenCV); Open3D's integrate truncates
the projected coordinate, so it is handed the intrinsics with the principal point moved by half
a pixel, and both look up the nearest pixel. The block selection (`blocks_for`) is given the
same shifted intrinsics as `integrate` (`_open3d_intrinsics`, the one conversion), so that the
blocks a frame activates are those Open3D's own pipeline would.
"""

from __future__ import annotations

import itertools
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
import open3d as o3d

from hw.classes import N_CLASSES
from inference.fusion.errors import FusionUsageError
from inference.fusion.types import LabelledGeometry

Evidence = Literal["counts", "log_probs"]
EVIDENCE: tuple[Evidence, ...] = ("counts", "log_probs")
LOG_PROB_FLOOR = 1e-4
MAX_COUNTED_FRAMES = 65535  # uint16 counts and weights
_INVALID_DEPTH = np.float32(-1e9)  # far outside any truncation band
_CORNERS = np.array([(k & 1, (k >> 1) & 1, (k >> 2) & 1) for k in range(8)], np.int64)
_NEGLIGIBLE_WEIGHT = 1e-3
_MIN_BLOCKS_A_THREAD = 128  # fewer, and a thread costs more than it saves
_POOLS: dict[int, ThreadPoolExecutor] = {}


def _pool(workers: int) -> ThreadPoolExecutor:
    """A thread pool of `workers` threads, shared by every volume (numpy and OpenCV release the
    interpreter lock in the work they are given)."""
    if workers not in _POOLS:
        _POOLS[workers] = ThreadPoolExecutor(workers, thread_name_prefix="tsdf-evidence")
    return _POOLS[workers]


@dataclass(frozen=True)
class VolumeConfig:
    """`voxel_mm` edge of a voxel; truncation `trunc_voxels` voxels; blocks of
    `block_resolution`³ voxels; `capacity_blocks` block slots (the memory bound, see the module
    docstring); depth beyond `depth_max_mm` is ignored; `n_classes` label classes (`hw.classes`:
    background, cartilage, meniscus, ACL, other); the class evidence of a frame is updated by
    `threads` threads, each on its own share of the frame's blocks (as Open3D's integrate uses
    its threads: give both the same number); `image_colour`: keep the running mean of the image
    colour (the meshes' vertex colours; without it they are black, see the module docstring)."""

    voxel_mm: float = 0.25
    trunc_voxels: float = 4.0
    block_resolution: int = 8
    capacity_blocks: int = 8192
    depth_max_mm: float = 60.0
    n_classes: int = N_CLASSES
    threads: int = 1
    image_colour: bool = True

    def __post_init__(self) -> None:
        def check(name: str, ok: bool, wanted: str) -> None:
            if not ok:
                raise FusionUsageError(f"VolumeConfig.{name} must be {wanted}, "
                                       f"got {getattr(self, name)!r}")  # fmt: skip

        check("voxel_mm", 0 < self.voxel_mm <= 10, "in (0, 10] mm")
        check("trunc_voxels", self.trunc_voxels >= 1, ">= 1")
        check(
            "block_resolution",
            self.block_resolution in (2, 4, 8, 16, 32),
            "a power of two in 2..32",
        )
        check("capacity_blocks", self.capacity_blocks >= 1, ">= 1")
        check("depth_max_mm", self.depth_max_mm > 0, "> 0")
        check("n_classes", 2 <= self.n_classes <= 255, "in 2..255")
        check("threads", 1 <= self.threads <= 64, "in 1..64")

    @property
    def trunc_mm(self) -> float:
        return self.voxel_mm * self.trunc_voxels

    @property
    def block_mm(self) -> float:
        return self.voxel_mm * self.block_resolution

    def bytes_per_block(self, evidence: Evidence = "counts") -> int:
        evidence_bytes = 2 if evidence == "counts" else 4
        weight_colour_bytes = 2 + 6 if self.image_colour else 4
        return self.block_resolution**3 * (
            4 + weight_colour_bytes + evidence_bytes * self.n_classes
        )


class SemanticVolume:
    """One TSDF volume with class evidence (see the module docstring). `evidence` is "counts"
    (frames give labels) or "log_probs" (frames give softmax probabilities)."""

    def __init__(self, config: VolumeConfig | None = None, evidence: Evidence = "counts") -> None:
        if evidence not in EVIDENCE:
            raise FusionUsageError(f"evidence must be one of {EVIDENCE}, got {evidence!r}")
        self.config = c = config or VolumeConfig()
        self.evidence = evidence
        evidence_dtype = o3d.core.uint16 if evidence == "counts" else o3d.core.float32
        if c.image_colour:
            attributes = {"tsdf": (o3d.core.float32, 1), "weight": (o3d.core.uint16, 1),
                          "color": (o3d.core.uint16, 3)}  # fmt: skip
        else:  # Open3D's depth-only integrate takes float32 weights alone
            attributes = {"tsdf": (o3d.core.float32, 1), "weight": (o3d.core.float32, 1)}
        attributes["evidence"] = (evidence_dtype, c.n_classes)
        self._attributes = tuple(attributes)
        self._grid = o3d.t.geometry.VoxelBlockGrid(
            self._attributes, tuple(t for t, _ in attributes.values()),
            tuple(n for _, n in attributes.values()),
            c.voxel_mm, c.block_resolution, c.capacity_blocks, o3d.core.Device("CPU:0"),
        )  # fmt: skip
        r = c.block_resolution
        z, y, x = np.meshgrid(np.arange(r), np.arange(r), np.arange(r), indexing="ij")
        self._offsets_mm = np.stack([x.ravel(), y.ravel(), z.ravel()], 1) * c.voxel_mm
        self._voxels = r**3
        self._work: dict[tuple[str, int], np.ndarray] = {}
        self.frames = 0

    # ----------------------------------------------------------------------------- queries
    @property
    def capacity(self) -> int:
        """Block slots: the most blocks the volume will hold."""
        return int(self._grid.hashmap().capacity())

    @property
    def active_blocks(self) -> int:
        return int(self._grid.hashmap().size())

    @property
    def memory_bytes(self) -> int:
        """Bytes of the voxel buffers (allocated for every slot, whether used or not)."""
        return sum(self._grid.attribute(name).numpy().nbytes for name in self._attributes)

    def evidence_view(self) -> np.ndarray:
        """The evidence buffer, (capacity, r, r, r, C), a zero-copy view (fetched anew: Open3D
        may reallocate its buffers when blocks are activated)."""
        return self._grid.attribute("evidence").numpy()

    # ------------------------------------------------------------------------- integration
    def blocks_for(self, depth_mm: np.ndarray, K: np.ndarray,
                   T_world_cam: np.ndarray) -> o3d.core.Tensor:  # fmt: skip
        """Keys (M, 3) int32 of the blocks within the truncation band of the frame's depth."""
        c = self.config
        if not np.any((depth_mm > 0) & (depth_mm <= c.depth_max_mm)):  # Open3D would raise
            return o3d.core.Tensor(np.zeros((0, 3), np.int32))
        return self._grid.compute_unique_block_coordinates(
            _depth_image(depth_mm), _open3d_intrinsics(K), _extrinsic(T_world_cam), 1.0,
            c.depth_max_mm, c.trunc_voxels,
        )  # fmt: skip

    def has_room(self, blocks: o3d.core.Tensor) -> bool:
        """Whether `blocks` fit without growing the grid (counting them all as new)."""
        return self.active_blocks + len(blocks) <= self.capacity

    def integrate(
        self,
        blocks: o3d.core.Tensor,
        depth_mm: np.ndarray,
        colour_rgb: np.ndarray | None,
        K: np.ndarray,
        T_world_cam: np.ndarray,
        *,
        labels: np.ndarray | None = None,
        probs: np.ndarray | None = None,
    ) -> None:
        """Fuse one frame into `blocks` (from `blocks_for`, checked with `has_room`): depth
        (H, W) float32 mm (0 = invalid), colour (H, W, 3) uint8 RGB (read only with
        `VolumeConfig.image_colour`; None otherwise), the intrinsics `K` and the camera pose
        `T_world_cam`; `labels` (H, W) uint8 for counts, `probs` (C, H, W) float32 for
        log-probabilities."""
        if self.evidence == "counts" and labels is None:
            raise FusionUsageError("a counts volume integrates labels: labels is None")
        if self.evidence == "log_probs" and probs is None:
            raise FusionUsageError("a log_probs volume integrates probabilities: probs is None")
        if self.config.image_colour and colour_rgb is None:
            raise FusionUsageError("a volume with image colour integrates colour: colour_rgb is "
                                   "None")  # fmt: skip
        if probs is not None and probs.shape[0] != self.config.n_classes:
            raise FusionUsageError(f"probs has {probs.shape[0]} classes, the volume "
                                   f"{self.config.n_classes}")  # fmt: skip
        if labels is not None and labels.size and int(labels.max()) >= self.config.n_classes:
            raise FusionUsageError(f"labels go up to {int(labels.max())}, the volume has "
                                   f"{self.config.n_classes} classes")  # fmt: skip
        if not self.has_room(blocks):
            raise FusionUsageError(f"{len(blocks)} blocks do not fit: {self.active_blocks} of "
                                   f"{self.capacity} in use (check has_room first)")  # fmt: skip
        if self.frames >= MAX_COUNTED_FRAMES:
            raise FusionUsageError(f"a volume holds at most {MAX_COUNTED_FRAMES} frames (uint16 "
                                   "weights and counts): close the chunk before")  # fmt: skip
        self.frames += 1
        if not len(blocks):  # no valid depth: nothing to fuse
            return
        c = self.config
        depth, camera = _depth_image(depth_mm), (_open3d_intrinsics(K), _extrinsic(T_world_cam))
        if c.image_colour:
            colour = o3d.t.geometry.Image(o3d.core.Tensor(np.asarray(colour_rgb, np.float32)))
            self._grid.integrate(blocks, depth, colour, *camera, 1.0, c.depth_max_mm,
                                 c.trunc_voxels)  # fmt: skip
        else:
            self._grid.integrate(blocks, depth, *camera, 1.0, c.depth_max_mm, c.trunc_voxels)
        buffer_index, _ = self._grid.hashmap().find(blocks)
        keys, index = blocks.numpy(), buffer_index.numpy()
        evidence = self.evidence_view().reshape(-1, c.n_classes)
        counts = self.evidence == "counts"
        width = depth_mm.shape[1]
        if counts:
            source = np.ascontiguousarray(labels, np.uint8).reshape(-1)
        else:  # a row of C log-probabilities a pixel
            rows_c = np.ascontiguousarray(probs.reshape(c.n_classes, -1).T, np.float32)
            source = np.log(np.maximum(rows_c, LOG_PROB_FLOOR))

        valid = (depth_mm > 0) & (depth_mm <= c.depth_max_mm)
        depth_in_band = np.where(valid, depth_mm, _INVALID_DEPTH).astype(np.float32)

        def vote(part: int, rows: slice) -> None:
            voxel, selected, u, v = self._voxels_in_band(keys[rows], index[rows], depth_in_band,
                                                         K, T_world_cam, part)  # fmt: skip
            # the pixel under each selected voxel, rounded as cv2.remap's nearest rounds
            column = np.rint(u.reshape(-1)[selected]).astype(np.int64)
            pixel = np.rint(v.reshape(-1)[selected]).astype(np.int64) * width + column
            if counts:
                evidence.reshape(-1)[voxel * c.n_classes + source[pixel]] += 1
            else:
                _add_rows(evidence, voxel, source, pixel)

        parts = min(c.threads, len(keys) // _MIN_BLOCKS_A_THREAD) if c.threads > 1 else 1
        if parts <= 1:
            vote(0, slice(None))
            return
        bounds = np.linspace(0, len(keys), parts + 1).astype(int)
        rows = [slice(a, b) for a, b in itertools.pairwise(bounds)]
        list(_pool(parts).map(vote, range(parts), rows))  # disjoint blocks: disjoint voxels

    def _buffer(self, name: str, part: int, shape: tuple[int, int]) -> np.ndarray:
        array = self._work.get((name, part))
        if array is None or array.shape[0] < shape[0]:
            array = np.empty((max(shape[0], 2048), shape[1]), np.float32)
            self._work[(name, part)] = array
        return array[: shape[0]]

    def _voxels_in_band(self, keys: np.ndarray, buffer_index: np.ndarray,
                        depth_in_band: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray,
                        part: int = 0
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
        """The voxels of the blocks `keys` whose depth difference to the pixel under them is
        within the band: (their linear index in the grid's buffers, their flat index among the
        blocks' voxels), and the pixel coordinates (u, v) of all the blocks' voxels, (M, r³)
        float32 maps for `cv2.remap` (valid until the next frame; `part` names the work
        buffers, one set per thread). `depth_in_band`: the frame's depth (H, W) float32 mm,
        its invalid pixels (0, or beyond `depth_max_mm`) far outside any band (one map a frame,
        shared by the threads)."""
        c = self.config
        P = K @ np.linalg.inv(T_world_cam)[:3]  # world mm → (u z, v z, z)
        corner = (keys * c.block_mm) @ P[:, :3].T + P[:, 3]  # (M, 3)
        offset = (self._offsets_mm @ P[:, :3].T).astype(np.float32)  # (r³, 3)
        corner32 = corner.astype(np.float32)
        shape = (len(keys), self._voxels)
        z, inv_z = self._buffer("z", part, shape), self._buffer("inv_z", part, shape)
        u, v = self._buffer("u", part, shape), self._buffer("v", part, shape)
        np.add(corner32[:, 2:3], offset[:, 2], out=z)
        np.reciprocal(z, out=inv_z)
        np.add(corner32[:, 0:1], offset[:, 0], out=u)
        cv2.multiply(u, inv_z, dst=u)  # about twice numpy's speed here
        np.add(corner32[:, 1:2], offset[:, 1], out=v)
        cv2.multiply(v, inv_z, dst=v)
        behind = corner[:, 2] + offset[:, 2].min() <= 0  # blocks reaching behind the camera
        u[behind] = -1.0
        under = cv2.remap(depth_in_band, u, v, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=float(_INVALID_DEPTH))  # fmt: skip
        cv2.absdiff(under, z, dst=under)
        selected = np.flatnonzero(under < c.trunc_mm)
        shift = self._voxels.bit_length() - 1  # r³ voxels a block, a power of two
        first_voxel = buffer_index.astype(np.int64) << shift
        voxel = first_voxel[selected >> shift] + (selected & (self._voxels - 1))
        return voxel, selected, u, v

    # --------------------------------------------------------------------------- extraction
    def labels_at(self, points_mm: np.ndarray) -> np.ndarray:
        """The class (N,) uint8 at world points (N, 3): the argmax of the trilinearly weighted
        evidence of the voxels around each point (0 where none was observed). Corners of
        negligible weight are not looked up: a mesh vertex lies on a voxel edge and has two."""
        c = self.config
        r = c.block_resolution
        grid = np.asarray(points_mm, np.float64) / c.voxel_mm
        base = np.floor(grid)
        frac = grid - base
        corner_frac = np.where(_CORNERS[:, None, :] == 1, frac[None], 1.0 - frac[None])
        weight = np.prod(corner_frac, axis=2)  # (8, N)
        corner, point = np.nonzero(weight > _NEGLIGIBLE_WEIGHT)
        voxel = base.astype(np.int64)[point] + _CORNERS[corner]
        keys = np.floor_divide(voxel, r).astype(np.int32)
        local = np.mod(voxel, r)
        local = (local[:, 2] * r + local[:, 1]) * r + local[:, 0]
        buffer_index, found = self._grid.hashmap().find(o3d.core.Tensor(keys))
        found = found.numpy()
        rows = buffer_index.numpy()[found].astype(np.int64) * self._voxels + local[found]
        evidence = self.evidence_view().reshape(-1, c.n_classes)
        weighted = evidence[rows] * weight[corner[found], point[found], None]
        score = np.stack([np.bincount(point[found], weighted[:, k], minlength=len(grid))
                          for k in range(c.n_classes)], axis=1)  # fmt: skip
        return np.argmax(score, axis=1).astype(np.uint8)

    def _seen_by_more_than(self, weight: float) -> bool:
        """Whether a voxel of the active blocks has a weight (frames) above `weight`."""
        if not self.active_blocks:
            return False
        active = self._grid.hashmap().active_buf_indices().numpy()
        return bool((self._grid.attribute("weight").numpy()[active] > weight).any())

    def extract_mesh(self, min_observations: int = 1) -> LabelledGeometry:
        """The mesh of the zero crossing among voxels seen by at least `min_observations`
        frames (marching cubes: its vertices lie on voxel edges), with labels (`labels_at`),
        image colours (black without `VolumeConfig.image_colour`) and normals."""
        if min_observations < 1:
            raise FusionUsageError(f"min_observations must be >= 1, got {min_observations}")
        threshold = min_observations - 0.5  # Open3D keeps weights strictly above it
        mesh = None
        if self._seen_by_more_than(threshold):  # else Open3D fails on its empty colour tensor
            mesh = self._grid.extract_triangle_mesh(threshold, -1)
        if mesh is None or "positions" not in mesh.vertex:  # nothing to extract
            empty = np.zeros((0, 3), np.float32)
            return LabelledGeometry(empty, np.zeros(0, np.uint8), np.zeros((0, 3), np.uint8),
                                    empty, np.zeros((0, 3), np.int32))  # fmt: skip
        vertices = mesh.vertex.positions.numpy().astype(np.float32)
        if self.config.image_colour:
            colours = np.clip(np.rint(mesh.vertex.colors.numpy()), 0, 255).astype(np.uint8)
        else:
            colours = np.zeros((len(vertices), 3), np.uint8)
        return LabelledGeometry(
            vertices, self.labels_at(vertices), colours,
            mesh.vertex.normals.numpy().astype(np.float32),
            mesh.triangle.indices.numpy().astype(np.int32),
        )  # fmt: skip


def _add_rows(table: np.ndarray, at: np.ndarray, values: np.ndarray, of: np.ndarray) -> None:
    """``table[at] += values[of]`` for distinct indices `at` (a frame's voxels are), with
    C-contiguous (N, C) float32 `table` and `values`: each row moved as one opaque record
    (`np.take` on a void view), about 2× the speed of numpy's fancy row indexing on the
    log-probability evidence here, with the same sums bit for bit."""
    record = np.dtype((np.void, table.shape[1] * table.itemsize))
    rows = table.view(record).reshape(-1)
    summed = np.take(rows, at).view(table.dtype).reshape(-1, table.shape[1])
    summed += np.take(values.view(record).reshape(-1), of).view(values.dtype).reshape(summed.shape)
    rows[at] = summed.view(record).reshape(-1)


def _depth_image(depth_mm: np.ndarray) -> o3d.t.geometry.Image:
    return o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(depth_mm, np.float32)))


def _open3d_intrinsics(K: np.ndarray) -> o3d.core.Tensor:
    """`K` with the principal point moved by half a pixel: Open3D truncates where we round."""
    shifted = np.array(K, np.float64)
    shifted[:2, 2] += 0.5
    return o3d.core.Tensor(shifted)


def _extrinsic(T_world_cam: np.ndarray) -> o3d.core.Tensor:
    return o3d.core.Tensor(np.linalg.inv(np.asarray(T_world_cam, np.float64)))
