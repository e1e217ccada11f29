"""A recorded session read for fusion: raw, distorted frames rectified, ground-truth depth and
labels remapped, poses turned into the rectified camera — fused, they land on the phantom."""

from __future__ import annotations

import numpy as np
import pytest

from capture.calib_files import RemapRectifier
from capture.dataset import Session
from inference.fusion.chunks import ChunkFuser
from inference.fusion.evaluate import TruthSurface, score_map, seen_surface
from inference.fusion.offline import rectified_frames
from inference.fusion.sources import TrueDepth
from tests.fusion.support import ball_phantom


def fuse(frames, pose):
    """The mesh of `frames` fused with their true depth and labels at `pose(frame)`."""
    fuser = ChunkFuser()
    for frame in frames:
        fuser.add(frame, TrueDepth().predict(frame), pose(frame))
    return fuser.finish().mesh


def test_rectified_truth_fused_in_the_rectified_camera_lands_on_the_phantom(ball_session):
    session = Session(ball_session)
    rectifier = RemapRectifier(session.calibration())
    frames = list(rectified_frames(session, rectifier))
    assert [f.index for f in frames] == [0, 1, 2, 3]
    first = frames[0]
    assert first.left.shape == (256, 256, 3) and first.depth_mm.shape == (256, 256)
    assert frames[2].T_world_cam is None and frames[2].T_world_cam_true is not None
    # tracker and true poses agree here (exact tracker), both in the rectified camera
    np.testing.assert_allclose(first.T_world_cam, first.T_world_cam_true)
    R1 = np.eye(4)
    R1[:3, :3] = rectifier.R1
    np.testing.assert_allclose(first.T_world_cam_true, session.T_world_cam_gt[0] @ R1.T)

    truth = TruthSurface.from_meshes(ball_phantom().meshes)
    poses = [f.T_world_cam_true for f in frames]
    seen = seen_surface(truth, rectifier.K, [f.depth_mm for f in frames], poses, 60.0)
    scores = score_map(fuse(frames, lambda f: f.T_world_cam_true), truth, seen)
    assert scores.chamfer_mm < 0.05 and scores.label_accuracy > 0.97
    # the raw camera's pose (the rectifier's rotation, ~0.5°, left out) lands beside it
    raw = score_map(fuse(frames, lambda f: f.T_world_cam_true @ R1), truth, seen)
    assert raw.accuracy_mm > 2 * scores.accuracy_mm


def test_class_coloured_maps_are_the_same_without_the_image_colour(ball_session, tmp_path):
    """A class-coloured run keeps no image colour in its volume; its maps are those of an
    image-coloured run (which integrates the colour) but for the vertex colours."""
    from inference.fusion.offline import FuseConfig, fuse_session
    from inference.fusion.ply import read_ply
    from inference.fusion.render import class_rgb
    from inference.fusion.volume import VolumeConfig

    maps = {}
    for colour in ("class", "image"):
        config = FuseConfig(depth="gt", pose="tracker", colour=colour, evaluate=False,
                            volume=VolumeConfig(image_colour=colour == "class"))  # fmt: skip
        assert config.volume.image_colour is (colour == "image")  # set by the colour, always
        fuse_session(ball_session, tmp_path / colour, config)
        maps[colour] = {p.name: read_ply(p) for p in sorted((tmp_path / colour).glob("*.ply"))}
    assert len(maps["class"]) == 2 and maps["class"].keys() == maps["image"].keys()
    for name, ours in maps["class"].items():
        theirs = maps["image"][name]
        assert len(ours) > 1000, name
        for field in ("vertices", "labels", "triangles"):
            assert np.array_equal(getattr(ours, field), getattr(theirs, field)), (name, field)
        assert np.array_equal(ours.colours, class_rgb(ours.labels))
        assert theirs.colours.any() and not np.array_equal(theirs.colours, ours.colours)


def test_the_right_eye_is_read_only_for_the_frames_the_stereo_agreement_compares(ball_session):
    from inference.fusion.errors import FusionUsageError
    from inference.fusion.stereo_agreement import StereoAgreement

    session = Session(ball_session)
    rectifier = RemapRectifier(session.calibration())
    every = list(rectified_frames(session, rectifier))
    thinned = list(rectified_frames(session, rectifier, right_every=3))
    assert [f.right is not None for f in thinned] == [True, False, False, True]
    for full, thin in zip(every, thinned, strict=True):
        assert np.array_equal(full.left, thin.left) and full.left.flags.c_contiguous
        assert thin.right is None or np.array_equal(full.right, thin.right)
    agreement = StereoAgreement(every=3)
    for frame in thinned:  # compares rows 0 and 3: the frames with their right eye
        agreement.add(frame, TrueDepth().predict(frame))
    assert agreement.frames == [0, 3] and agreement.result()["pixels_compared"] > 1000
    with pytest.raises(FusionUsageError, match="frame 1 was read without its right eye"):
        StereoAgreement(every=1).add(thinned[1], TrueDepth().predict(thinned[1]))
    with pytest.raises(FusionUsageError, match="right_every must be >= 1, got 0"):
        next(rectified_frames(session, rectifier, right_every=0))
