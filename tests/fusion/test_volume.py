"""The semantic volume: fused true depth lands on the true surface, with the true labels;
label evidence votes (counts) and weighs (log-probabilities); the capacity is a hard bound."""

from __future__ import annotations

import numpy as np
import pytest

from inference.fusion.errors import FusionUsageError
from inference.fusion.evaluate import score_map, seen_surface
from inference.fusion.volume import SemanticVolume, VolumeConfig
from tests.fusion.support import (
    BALL_CENTRE,
    BALL_RADIUS_MM,
    SIZE,
    around,
    ball_truth,
    pinhole_K,
    plane_truth,
    view,
)


def fuse(volume: SemanticVolume, frame, prediction, probs=None) -> None:
    blocks = volume.blocks_for(prediction.depth_mm, frame.K, frame.T_world_cam)
    volume.integrate(blocks, prediction.depth_mm, frame.left, frame.K, frame.T_world_cam,
                     labels=prediction.labels, probs=probs)  # fmt: skip


def test_fused_views_of_a_ball_land_on_it_with_its_labels():
    truth = ball_truth()
    poses = around(BALL_CENTRE, 16.0, 4, spread_deg=35.0)
    volume = SemanticVolume(VolumeConfig(voxel_mm=0.25))
    views = [view(truth, T, i) for i, T in enumerate(poses)]
    for frame, prediction in views:
        fuse(volume, frame, prediction)
    mesh = volume.extract_mesh()
    radial = np.abs(np.linalg.norm(mesh.vertices - BALL_CENTRE, axis=1) - BALL_RADIUS_MM)
    assert len(mesh) > 2000 and np.mean(radial) < 0.03
    seen = seen_surface(truth, pinhole_K(), [p.depth_mm for _, p in views], poses, 60.0, stride=2)
    scores = score_map(mesh, truth, seen)
    assert scores.chamfer_mm < 0.05 and scores.fscore["0.5"] > 0.95
    assert scores.label_accuracy > 0.97
    # the image colour is fused too: the frames show the class colours
    assert np.mean(mesh.colours[mesh.labels == 2][:, 0] > 150) > 0.95  # red, but at the seam


def test_a_steep_plane_is_not_shifted_by_half_a_pixel():
    # 60° to the view, 0.25 mm a pixel at 20 mm: each voxel reads its nearest pixel's depth, a
    # staircase of ±0.5 px × 0.25 mm × tan 60° along z about the plane; taking the pixel half a
    # pixel off (truncating instead of rounding) biases it all by ~0.15 mm
    normal = np.array([np.sin(np.radians(60)), 0.0, -np.cos(np.radians(60))])
    point = np.array([0.0, 0.0, 20.0])
    truth = plane_truth(normal, point)
    frame, prediction = view(truth, np.eye(4))
    volume = SemanticVolume(VolumeConfig(voxel_mm=0.25))
    fuse(volume, frame, prediction)
    mesh = volume.extract_mesh()
    signed = (mesh.vertices - point) @ normal
    assert len(mesh) > 500 and abs(np.mean(signed)) < 0.04 and np.median(np.abs(signed)) < 0.07


def plane_views(labels_per_frame):
    truth = plane_truth(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 15.0]))
    for i, label in enumerate(labels_per_frame):
        frame, prediction = view(truth, np.eye(4), i, labels=np.full(SIZE[::-1], label, np.uint8))
        yield frame, prediction


def test_counts_the_majority_label_wins():
    volume = SemanticVolume(VolumeConfig(voxel_mm=0.5))
    for frame, prediction in plane_views([2, 3, 2]):
        fuse(volume, frame, prediction)
    mesh = volume.extract_mesh()
    assert len(mesh) and np.all(mesh.labels == 2)
    evidence = volume.evidence_view()  # a zero-copy view: what integrate wrote
    assert evidence[..., 2].sum() == 2 * evidence[..., 3].sum() > 0


def test_log_probabilities_let_a_confident_frame_beat_a_hesitant_majority():
    shape = (5, SIZE[1], SIZE[0])

    def probs(p2: float, p3: float) -> np.ndarray:
        p = np.full(shape, (1.0 - p2 - p3) / 3, np.float32)
        p[2], p[3] = p2, p3
        return p

    frames = list(plane_views([2, 2, 3]))
    given = [probs(0.40, 0.35), probs(0.40, 0.35), probs(0.02, 0.95)]
    volume = SemanticVolume(VolumeConfig(voxel_mm=0.5), evidence="log_probs")
    for (frame, prediction), p in zip(frames, given, strict=True):
        fuse(volume, frame, prediction, probs=p)
    assert np.all(volume.extract_mesh().labels == 3)  # 2 log .35 + log .95 > 2 log .4 + log .02
    counts = SemanticVolume(VolumeConfig(voxel_mm=0.5))
    for frame, prediction in frames:
        fuse(counts, frame, prediction)
    assert np.all(counts.extract_mesh().labels == 2)


@pytest.mark.parametrize("evidence", ["counts", "log_probs"])
def test_threads_share_the_blocks_and_give_the_same_evidence(evidence):
    truth = plane_truth(np.array([0.0, -1.0, 0.3]), np.zeros(3), label=2)
    size = (256, 256)
    rng = np.random.default_rng(0)
    volumes = [SemanticVolume(VolumeConfig(voxel_mm=0.25, threads=n), evidence) for n in (1, 3)]
    for i, T in enumerate(around(np.zeros(3), 20.0, 3, spread_deg=20.0)):
        frame, prediction = view(truth, T, i, K=pinhole_K(size, 100.0), size=size)
        labels = rng.integers(0, 5, size[::-1]).astype(np.uint8)  # votes differ voxel by voxel
        prediction = type(prediction)(depth_mm=prediction.depth_mm, labels=labels)
        probs = rng.dirichlet(np.ones(5), size[::-1]).transpose(2, 0, 1).astype(np.float32)
        for volume in volumes:
            fuse(volume, frame, prediction, probs=None if evidence == "counts" else probs)
    assert volumes[0].active_blocks > 3 * 128  # enough blocks that the three threads share them
    one, three = (v.evidence_view() for v in volumes)
    assert one.any() and np.array_equal(one, three)


def test_blocks_and_voxels_are_those_of_open3d_s_own_pipeline():
    # Open3D's builtin block selection and integrate, both given the intrinsics our integrate
    # gives Open3D (principal point moved by half a pixel): the same blocks, the same voxels
    # bit for bit. Before, blocks_for selected with the unshifted K: some blocks differed.
    import open3d as o3d

    from inference.fusion.volume import _open3d_intrinsics

    config = VolumeConfig(voxel_mm=0.25)
    plain = o3d.t.geometry.VoxelBlockGrid(
        ("tsdf", "weight", "color"), (o3d.core.float32, o3d.core.uint16, o3d.core.uint16),
        ((1), (1), (3)), config.voxel_mm, config.block_resolution, config.capacity_blocks,
        o3d.core.Device("CPU:0"),
    )  # fmt: skip
    volume = SemanticVolume(config)
    truth = ball_truth()
    for i, T in enumerate(around(BALL_CENTRE, 14.0, 3, spread_deg=30.0)):
        frame, prediction = view(truth, T, i)
        fuse(volume, frame, prediction)
        depth = o3d.t.geometry.Image(o3d.core.Tensor(prediction.depth_mm))
        colour = o3d.t.geometry.Image(o3d.core.Tensor(frame.left.astype(np.float32)))
        K, extrinsic = _open3d_intrinsics(frame.K), o3d.core.Tensor(np.linalg.inv(T))
        blocks = plain.compute_unique_block_coordinates(
            depth, K, extrinsic, 1.0, config.depth_max_mm, config.trunc_voxels
        )
        ours = volume.blocks_for(prediction.depth_mm, frame.K, T).numpy()
        assert {tuple(k) for k in ours} == {tuple(k) for k in blocks.numpy()}
        plain.integrate(blocks, depth, colour, K, extrinsic, 1.0, config.depth_max_mm,
                        config.trunc_voxels)  # fmt: skip

    def voxels(grid):
        keys = grid.hashmap().key_tensor()
        active = grid.hashmap().active_buf_indices()
        order = np.lexsort(keys[active].numpy().T)
        index = active.numpy()[order]
        return [grid.attribute(a).numpy()[index] for a in ("tsdf", "weight")]

    for ours, theirs in zip(voxels(volume._grid), voxels(plain), strict=True):
        assert ours.shape == theirs.shape and np.array_equal(ours, theirs)


@pytest.mark.parametrize("evidence", ["counts", "log_probs"])
def test_without_the_image_colour_the_map_is_the_same_and_smaller(evidence):
    # Open3D's depth-only integrate (float32 weights) moves tsdf and weight exactly as its
    # integrate with colour (uint16 weights): the same mesh, labels and evidence bit for bit
    truth = ball_truth()
    rng = np.random.default_rng(1)
    volumes = [SemanticVolume(VolumeConfig(voxel_mm=0.25, image_colour=image), evidence)
               for image in (True, False)]  # fmt: skip
    for i, T in enumerate(around(BALL_CENTRE, 14.0, 4, spread_deg=30.0)):
        frame, prediction = view(truth, T, i)
        probs = rng.dirichlet(np.ones(5), SIZE[::-1]).transpose(2, 0, 1).astype(np.float32)
        probs = None if evidence == "counts" else probs
        fuse(volumes[0], frame, prediction, probs)
        volumes[1].integrate(volumes[1].blocks_for(prediction.depth_mm, frame.K, T),
                             prediction.depth_mm, None, frame.K, T, labels=prediction.labels,
                             probs=probs)  # fmt: skip
    coloured, plain = (v.extract_mesh() for v in volumes)
    assert len(coloured) > 2000 and coloured.colours.any()
    for name in ("vertices", "labels", "normals", "triangles"):
        assert np.array_equal(getattr(coloured, name), getattr(plain, name)), name
    assert not plain.colours.any()  # no image colour kept: black
    assert np.array_equal(volumes[0].evidence_view(), volumes[1].evidence_view())
    with_colour, without = (v.config.bytes_per_block(evidence) for v in volumes)
    assert without == with_colour - 4 * 8**3  # weight 4 bytes instead of 2 + colour 6
    assert volumes[1].memory_bytes == volumes[1].capacity * without
    with pytest.raises(FusionUsageError, match="colour_rgb is None"):
        volumes[0].integrate(volumes[0].blocks_for(prediction.depth_mm, frame.K, T),
                             prediction.depth_mm, None, frame.K, T, labels=prediction.labels,
                             probs=probs)  # fmt: skip


def test_the_capacity_is_a_hard_bound():
    frame, prediction = next(plane_views([1]))
    volume = SemanticVolume(VolumeConfig(voxel_mm=0.5, capacity_blocks=64))
    blocks = volume.blocks_for(prediction.depth_mm, frame.K, frame.T_world_cam)
    assert len(blocks) > 64 and not volume.has_room(blocks)
    with pytest.raises(FusionUsageError, match="do not fit"):
        volume.integrate(blocks, prediction.depth_mm, frame.left, frame.K, frame.T_world_cam,
                         labels=prediction.labels)  # fmt: skip
    assert volume.active_blocks == 0 and volume.capacity == 64
    config = VolumeConfig(capacity_blocks=1000)
    assert SemanticVolume(config).memory_bytes == 1000 * config.bytes_per_block("counts")


def test_inputs_are_checked():
    with pytest.raises(FusionUsageError, match="voxel_mm"):
        VolumeConfig(voxel_mm=0)
    with pytest.raises(FusionUsageError, match="block_resolution"):
        VolumeConfig(block_resolution=6)
    with pytest.raises(FusionUsageError, match="evidence"):
        SemanticVolume(evidence="votes")  # type: ignore[arg-type]
    frame, prediction = next(plane_views([1]))
    volume = SemanticVolume(VolumeConfig(voxel_mm=0.5))
    blocks = volume.blocks_for(prediction.depth_mm, frame.K, frame.T_world_cam)
    with pytest.raises(FusionUsageError, match="labels go up to 7"):
        volume.integrate(blocks, prediction.depth_mm, frame.left, frame.K, frame.T_world_cam,
                         labels=np.full(SIZE[::-1], 7, np.uint8))  # fmt: skip
    with pytest.raises(FusionUsageError, match="probs is None"):
        SemanticVolume(VolumeConfig(voxel_mm=0.5), evidence="log_probs").integrate(
            blocks, prediction.depth_mm, frame.left, frame.K, frame.T_world_cam,
            labels=prediction.labels)  # fmt: skip


def test_a_frame_without_depth_fuses_nothing():
    frame, prediction = next(plane_views([1]))
    nothing = np.zeros_like(prediction.depth_mm)
    volume = SemanticVolume(VolumeConfig(voxel_mm=0.5))
    blocks = volume.blocks_for(nothing, frame.K, frame.T_world_cam)
    volume.integrate(blocks, nothing, frame.left, frame.K, frame.T_world_cam,
                     labels=prediction.labels)  # fmt: skip
    mesh = volume.extract_mesh()
    assert len(blocks) == 0 and volume.frames == 1 and len(mesh) == 0
    assert mesh.triangles is not None and mesh.triangles.shape == (0, 3)


def test_a_map_no_voxel_of_which_was_seen_often_enough_is_empty():
    """Open3D's meshing fails on a depth-only volume (no image colour, as live runs fuse)
    none of whose voxels passes the weight threshold; the map is then empty, as for a volume
    with nothing in it."""
    volume = SemanticVolume(VolumeConfig(voxel_mm=0.5, image_colour=False))
    K = np.array([[60.0, 0, 31.5], [0, 60.0, 31.5], [0, 0, 1]])
    depth = np.full((64, 64), 10.0, np.float32)
    blocks = volume.blocks_for(depth, K, np.eye(4))
    volume.integrate(blocks, depth, np.zeros((64, 64, 3), np.uint8), K, np.eye(4),
                     labels=np.ones((64, 64), np.uint8))  # fmt: skip
    assert len(volume.extract_mesh(1)) > 300  # a 10 mm square at 0.5 mm
    empty = volume.extract_mesh(2)  # one frame saw it
    assert len(empty) == 0 and empty.triangles.shape == (0, 3)
