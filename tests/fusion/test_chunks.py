"""Chunking (by count, by motion, by capacity, at the end) and skipped frames by reason."""

from __future__ import annotations

import numpy as np
import pytest

from inference.fusion.chunks import ChunkFuser, ChunkPolicy
from inference.fusion.errors import FusionUsageError
from inference.fusion.types import Prediction
from inference.fusion.volume import VolumeConfig
from tests.fusion.support import SIZE, plane_truth, view

PLANE = plane_truth(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 15.0]), half_mm=200.0)
COARSE = VolumeConfig(voxel_mm=0.5)


def shifted(x_mm: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = x_mm
    return T


def run(fuser: ChunkFuser, poses, depth_scale=None):
    """Feed one frame per pose (None: no pose); the chunks, in order."""
    chunks = []
    for i, T in enumerate(poses):
        frame, prediction = view(PLANE, np.eye(4) if T is None else T, i)
        if depth_scale is not None and depth_scale[i] != 1:
            keep = np.zeros(SIZE[::-1], bool)
            keep[: int(SIZE[1] * depth_scale[i])] = True
            prediction = Prediction(np.where(keep, prediction.depth_mm, 0).astype(np.float32),
                                    prediction.labels)  # fmt: skip
        chunks += fuser.add(frame, prediction, T)
    last = fuser.finish()
    return chunks + ([last] if last is not None else [])


def test_chunks_close_by_count_and_at_the_end():
    fuser = ChunkFuser(COARSE, ChunkPolicy(max_frames=2))
    chunks = run(fuser, [shifted(0.1 * i) for i in range(5)])
    assert [c.frames for c in chunks] == [(0, 1), (2, 3), (4,)]
    assert [c.closed_by for c in chunks] == ["count", "count", "end"]
    assert [c.index for c in chunks] == [0, 1, 2]
    assert all(len(c.mesh) > 100 and np.all(c.mesh.labels == 1) for c in chunks)
    np.testing.assert_allclose(chunks[1].T_world_cam[1], shifted(0.3))
    assert chunks[0].t_ns.tolist() == [0, 40_000_000]
    assert fuser.fused == 5 and len(fuser.integrate_ms) == 5 and len(fuser.extract_s) == 3


def test_chunks_close_when_the_camera_moves_away():
    fuser = ChunkFuser(COARSE, ChunkPolicy(max_frames=100, max_travel_mm=3.0))
    chunks = run(fuser, [shifted(1.0 * i) for i in range(6)])  # 1 mm a frame
    assert [c.frames for c in chunks] == [(0, 1, 2, 3), (4, 5)]
    assert [c.closed_by for c in chunks] == ["motion", "end"]


def test_chunks_close_when_the_volume_is_full():
    # a frame touches 72 blocks: the second does not fit beside the first, the third does not
    # fit beside the second
    fuser = ChunkFuser(VolumeConfig(voxel_mm=0.5, capacity_blocks=100))
    chunks = run(fuser, [shifted(0.1 * i) for i in range(3)])
    assert [c.frames for c in chunks] == [(0,), (1,), (2,)]
    assert [c.closed_by for c in chunks] == ["capacity", "capacity", "end"]


def test_a_frame_touching_more_blocks_than_the_capacity_is_skipped_and_the_run_goes_on():
    # a whole frame touches 72 blocks, its top quarter under half of 60: the whole frames are
    # skipped (before, the first raised FusionUsageError and ended the run); the chunk open
    # then stays open
    fuser = ChunkFuser(VolumeConfig(voxel_mm=0.5, capacity_blocks=60),
                       ChunkPolicy(min_valid_depth=0.1))  # fmt: skip
    chunks = run(fuser, [shifted(0.1 * i) for i in range(4)], depth_scale=[1, 0.25, 1, 0.25])
    assert fuser.skipped["too_many_blocks"] == [0, 2]
    assert [c.frames for c in chunks] == [(1, 3)] and chunks[0].closed_by == "end"
    assert chunks[0].skipped == {"too_many_blocks": (0, 2)} and fuser.fused == 2


def test_frames_are_skipped_by_reason_and_reported_with_their_chunk():
    jump = shifted(50.0)
    poses = [shifted(0), None, shifted(0.1), jump, shifted(0.2), shifted(0.3), shifted(np.nan)]
    depth = [1, 1, 0.1, 1, 1, 1, 1]  # frame 2 has depth in its top tenth only
    fuser = ChunkFuser(COARSE, ChunkPolicy(max_frames=3))
    chunks = run(fuser, poses, depth)
    assert fuser.skipped == {
        "no_pose": [1, 6],
        "little_depth": [2],
        "pose_jump": [3],
        "too_many_blocks": [],
    }
    assert [c.frames for c in chunks] == [(0, 4, 5)]
    assert chunks[0].skipped == {"no_pose": (1,), "little_depth": (2,), "pose_jump": (3,)}


def test_a_pose_jump_is_accepted_once_enough_time_has_passed():
    # 20 mm away: more than 5 mm a frame period for 3 periods, less after 4
    fuser = ChunkFuser(COARSE, ChunkPolicy(max_frames=100, max_travel_mm=100.0))
    poses = [shifted(0), None, None, shifted(20.0), None, shifted(20.0)]
    chunks = run(fuser, poses)
    assert fuser.skipped["pose_jump"] == [3]
    assert chunks[0].frames == (0, 5)


def test_one_kind_of_evidence_per_chunk_and_matching_sizes():
    fuser = ChunkFuser(COARSE)
    frame, prediction = view(PLANE, np.eye(4), 0)
    fuser.add(frame, prediction, np.eye(4))
    probs = np.full((5, *SIZE[::-1]), 0.2, np.float32)
    with pytest.raises(FusionUsageError, match="log_probs evidence in a chunk of counts"):
        fuser.add(frame, Prediction(prediction.depth_mm, prediction.labels, probs), np.eye(4))
    small = Prediction(prediction.depth_mm[:10], prediction.labels[:10])
    with pytest.raises(FusionUsageError, match="differ in size"):
        fuser.add(frame, small, np.eye(4))
    with pytest.raises(FusionUsageError, match="max_frames"):
        ChunkPolicy(max_frames=0)
