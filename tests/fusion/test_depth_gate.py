"""The depth gate on depth maps whose answer is known: the range, a depth step's skirt and
the viewing angle, each dropped where its bound says and kept elsewhere; its use by the chunk
fuser (a frame gated to too little depth is skipped as such, and the maps keep only what enough
frames saw); its settings checked."""

from __future__ import annotations

import numpy as np
import pytest

from inference.fusion.chunks import ChunkFuser, ChunkPolicy
from inference.fusion.depth_gate import DepthGate, gated_volume, source_gate
from inference.fusion.errors import FusionUsageError
from inference.fusion.types import Prediction, RectifiedFrame
from inference.fusion.volume import VolumeConfig

SIZE = 64
K = np.array([[60.0, 0, 31.5], [0, 60.0, 31.5], [0, 0, 1]])
B = 2.0  # mm: f·B = 120 px·mm, so the gate's own range is 16 mm (7.5 px of disparity)


def tilted_plane(angle_deg: float, z0: float = 10.0) -> np.ndarray:
    """Depth (mm) of a plane through (0, 0, z0) whose normal is turned `angle_deg` about the
    camera's y axis from the optical axis: n·X = z0·cos(a) with n = (sin a, 0, cos a)."""
    a = np.radians(angle_deg)
    u = np.arange(SIZE, dtype=np.float64)
    x_over_z = (u - K[0, 2]) / K[0, 0]
    z = z0 * np.cos(a) / (np.sin(a) * x_over_z + np.cos(a))
    return np.broadcast_to(z, (SIZE, SIZE)).astype(np.float32)


def test_the_range_keeps_depth_up_to_max_depth_only():
    depth = np.full((SIZE, SIZE), 10.0, np.float32)
    depth[:, SIZE // 2 :] = 30.0
    gated = DepthGate(max_depth_mm=25.0, min_cos=0.0).apply(depth, K, B)
    # the far half is gone; the near half stays whole: the edge test compares valid depth only,
    # and the far half is out of range
    assert np.all(gated[:, SIZE // 2 :] == 0)
    assert np.all(gated[:, : SIZE // 2] == 10.0)


def test_the_range_follows_the_cameras_disparity_unless_given():
    gate = DepthGate(min_cos=0.0)
    assert gate.for_camera(60.0, 2.0).max_depth_mm == pytest.approx(16.0)  # 120 / 7.5 px
    assert gate.for_camera(60.0, 4.0).max_depth_mm == pytest.approx(32.0)  # twice the baseline
    assert DepthGate(max_depth_mm=25.0).for_camera(60.0, 4.0).max_depth_mm == 25.0
    depth = np.full((SIZE, SIZE), 20.0, np.float32)
    assert not gate.apply(depth, K, 2.0).any() and gate.apply(depth, K, 4.0).all()
    with pytest.raises(FusionUsageError, match="range is not known yet"):
        gated_volume(VolumeConfig(), gate)
    with pytest.raises(FusionUsageError, match="focal_px and baseline_mm > 0"):
        gate.for_camera(60.0, 0.0)


def test_a_depth_step_loses_its_skirt_and_nothing_else():
    depth = np.full((SIZE, SIZE), 10.0, np.float32)
    depth[:, 32:] = 12.0  # a 20 % step between columns 31 and 32
    gated = DepthGate(min_cos=0.0).apply(depth, K, B)
    dropped = np.flatnonzero(gated[10] == 0)
    # a 5×5 window reaches 2 px: columns 30-33 see both sides of the step
    assert dropped.tolist() == [30, 31, 32, 33]
    assert np.all(gated[:, :30] == 10.0) and np.all(gated[:, 34:] == 12.0)
    # a step within the ratio (5 %) is surface, and stays
    depth[:, 32:] = 10.5
    assert np.all(DepthGate(min_cos=0.0).apply(depth, K, B) > 0)


@pytest.mark.parametrize("angle_deg", [0, 45, 60])  # steeper: the plane crosses z = 0 in view
def test_grazing_views_are_dropped_where_the_ray_meets_the_surface_beyond_the_angle(angle_deg):
    depth = tilted_plane(angle_deg)
    assert np.all(depth > 0)
    gate = DepthGate(max_depth_mm=1e3, edge_ratio=10.0, min_cos=0.3, normal_sigma_px=0)
    kept = gate.apply(depth, K, B) > 0
    # the true cosine between each pixel's ray (x/z, y/z, 1) and the plane's normal
    a = np.radians(angle_deg)
    y_over_z, x_over_z = np.mgrid[0:SIZE, 0:SIZE] - K[:2, 2, None, None]
    x_over_z, y_over_z = x_over_z / K[0, 0], y_over_z / K[1, 1]
    cos = np.abs(np.sin(a) * x_over_z + np.cos(a)) / np.sqrt(x_over_z**2 + y_over_z**2 + 1)
    assert np.all(kept[cos > 0.301]) and not np.any(kept[cos < 0.299])
    assert (cos > 0.301).all() == (angle_deg == 0)  # the tilted planes lose their far side


def test_smoothing_keeps_a_noisy_frontal_surface():
    rng = np.random.default_rng(0)
    depth = (10.0 + rng.normal(0, 0.05, (SIZE, SIZE))).astype(np.float32)
    gated = DepthGate().apply(depth, K, B)
    assert np.count_nonzero(gated) / gated.size > 0.9


def test_the_fuser_skips_a_frame_the_gate_leaves_without_depth():
    far = np.full((SIZE, SIZE), 40.0, np.float32)
    frame = RectifiedFrame(t_ns=0, index=0, left=np.zeros((SIZE, SIZE, 3), np.uint8), right=None,
                           K=K, baseline_mm=B)  # fmt: skip
    prediction = Prediction(depth_mm=far, labels=np.ones((SIZE, SIZE), np.uint8))
    gate = DepthGate(max_depth_mm=25.0)
    volume = gated_volume(VolumeConfig(voxel_mm=0.5), gate)
    assert volume.depth_max_mm == 25.0
    fuser = ChunkFuser(volume, ChunkPolicy(), gate)
    assert fuser.add(frame, prediction, np.eye(4)) == [] and fuser.skipped["little_depth"] == [0]
    ungated = ChunkFuser(VolumeConfig(voxel_mm=0.5))
    ungated.add(frame, prediction, np.eye(4))
    assert ungated.fused == 1 and ungated.finish() is not None


@pytest.mark.parametrize(("frames", "kept"), [(2, False), (3, True)])
def test_the_maps_of_gated_depth_keep_what_enough_frames_saw(frames, kept):
    near = np.full((SIZE, SIZE), 10.0, np.float32)
    prediction = Prediction(depth_mm=near, labels=np.ones((SIZE, SIZE), np.uint8))
    gate = DepthGate(min_observations=3)
    fuser = ChunkFuser(VolumeConfig(voxel_mm=0.5, image_colour=False), ChunkPolicy(), gate)
    assert fuser.min_observations == 3
    for i in range(frames):
        frame = RectifiedFrame(t_ns=i * 40_000_000, index=i,
                               left=np.zeros((SIZE, SIZE, 3), np.uint8), right=None, K=K,
                               baseline_mm=B)  # fmt: skip
        fuser.add(frame, prediction, np.eye(4))
    chunk = fuser.finish()
    assert chunk is not None and (len(chunk.mesh) > 300) == kept and fuser.fused == frames
    # the policy's count wins where it is the larger
    assert ChunkFuser(policy=ChunkPolicy(min_observations=5), gate=gate).min_observations == 5


def test_only_network_depth_is_gated_and_a_wider_volume_range_is_cut():
    gate = DepthGate(max_depth_mm=20.0)
    assert source_gate("network", gate) is gate and source_gate("gt", gate) is None
    assert gated_volume(VolumeConfig(depth_max_mm=60.0), gate).depth_max_mm == 20.0
    assert gated_volume(VolumeConfig(depth_max_mm=15.0), gate).depth_max_mm == 15.0
    assert gated_volume(VolumeConfig(depth_max_mm=60.0), None).depth_max_mm == 60.0


@pytest.mark.parametrize(
    ("field", "value"),
    [("max_depth_mm", 0.0), ("min_disparity_px", 0.0), ("edge_window_px", 4),
     ("edge_ratio", 1.0), ("min_cos", 1.0), ("normal_sigma_px", -1.0), ("min_observations", 0)],
)  # fmt: skip
def test_bad_settings_name_the_field(field, value):
    with pytest.raises(FusionUsageError, match=rf"DepthGate\.{field} must be"):
        DepthGate(**{field: value})
    with pytest.raises(FusionUsageError, match=r"depth must be \(H, W\)"):
        DepthGate().apply(np.zeros((2, 4, 4), np.float32), K, B)


def test_fuse_says_when_the_gate_left_frames_without_depth():
    from inference.fusion.cli import _figure_lines

    figures = {"config": {"depth": "network", "gate": {"max_depth_mm": 2.0}},
               "skipped": {"little_depth": 40, "no_pose": 0}}  # fmt: skip
    assert _figure_lines(figures) == [
        "40 frames had too little depth within the depth gate's 2.0 mm (--max-depth-mm)"
    ]
    figures["config"]["gate"] = None  # --no-depth-gate: the frames had too little depth anyway
    assert _figure_lines(figures) == []
