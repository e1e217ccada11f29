"""The render cache (`hw.sim.render_cache`): frames rendered once, served by the simulated camera
with its clock, drops and truth, and every way it can be wrong refused by name."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from hw.sim.camera import arthroscope_rig
from hw.sim.errors import RenderCacheError, RenderCacheMiss
from hw.sim.phantom import knee_phantom
from hw.sim.render import StereoRenderer
from hw.sim.render_cache import CACHE_JSON, CachedRenderer, RenderCache, frame_poses
from hw.sim.rig import RigConfig, SimulatedRig, knee_trajectory

CONFIG = RigConfig(look="cadaver", motion="sweep", speed_mm_s=10.0, drop_probability=0.0)
FIRST, FRAMES = 5, 6  # grid frames 5 … 10


@pytest.fixture(scope="module")
def cache_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("render")
    RenderCache.ensure(CONFIG, FIRST, FRAMES, root, progress=None).close()
    return root


def _copy(cache_root: Path, root: Path) -> Path:
    """A copy of the module's cache folder under `root` (same folder name): to damage."""
    folder = next(cache_root.iterdir())
    return Path(shutil.copytree(folder, root / folder.name))


def test_a_cached_frame_is_the_render_of_its_grid_pose(cache_root):
    phantom = knee_phantom(CONFIG.look, CONFIG.seed)
    poses = frame_poses(CONFIG, knee_trajectory(phantom, CONFIG), FIRST, FIRST + FRAMES)
    renderer = StereoRenderer(phantom, arthroscope_rig(), seed=CONFIG.seed)
    with RenderCache.open(next(cache_root.iterdir())) as cache:
        assert (cache.first, cache.frames) == (FIRST, FRAMES)
        for k in (0, FRAMES - 1):
            cached, fresh = cache.frame(k), renderer.render(poses[k])
            np.testing.assert_array_equal(cached.T_world_cam, poses[k])
            np.testing.assert_array_equal(cached.left.depth_mm, fresh.left.depth_mm)
            np.testing.assert_array_equal(cached.right.labels, fresh.right.labels)
            # the images differ only by the sensor noise of another draw
            difference = np.abs(cached.left.bgr.astype(int) - fresh.left.bgr.astype(int))
            assert difference.mean() < 2.0 and (cached.left.bgr > 0).mean() > 0.5


def test_the_rig_serves_cached_frames_with_its_clock_and_truth(cache_root):
    with RenderCache.open(next(cache_root.iterdir())) as cache:
        config = dataclasses.replace(CONFIG, n_frames=FRAMES, realtime=False,
                                     camera_queue_size=FRAMES, truth_history=FRAMES)  # fmt: skip
        rig = SimulatedRig(config, renderer=CachedRenderer(cache))
        rig.open(camera=False)
        with rig:
            camera = rig.start_camera(first_frame=FIRST)
            frames = list(camera)
            period = rig.truth.camera_period_ns
            assert camera.t0_ns == rig.t0_ns + FIRST * period and rig.camera_first_frame == FIRST
            for frame in frames:
                truth = camera.truth(frame.sequence)
                served = cache.frame(frame.sequence)
                np.testing.assert_array_equal(frame.left, served.left.bgr)
                np.testing.assert_array_equal(truth.left_depth_mm, served.left.depth_mm)
                np.testing.assert_allclose(truth.T_world_cam, rig.T_world_cam(truth.t_exposure_ns),
                                           atol=1e-9)  # fmt: skip
        assert [f.sequence for f in frames] == list(range(FRAMES))


def test_a_pose_off_the_cached_grid_is_a_miss_naming_the_cache(cache_root):
    with RenderCache.open(next(cache_root.iterdir())) as cache:
        renderer = CachedRenderer(cache)
        off_grid = cache.poses[2].copy()
        off_grid[0, 3] += 0.01  # 10 µm away
        with pytest.raises(RenderCacheMiss, match=r"no frame at this camera pose \(nearest: "
                           r"frame 2.*grid frames 5-10.*look cadaver"):  # fmt: skip
            renderer.render(off_grid)
        with pytest.raises(RenderCacheMiss, match="frame 6 is not among its 6 frames"):
            cache.frame(FRAMES)
        # a run outlasting the cache: the camera's read raises the miss, not a slow render
        config = dataclasses.replace(CONFIG, n_frames=FRAMES + 1, realtime=False,
                                     camera_queue_size=8, truth_history=8)  # fmt: skip
        rig = SimulatedRig(config, renderer=CachedRenderer(cache))
        rig.open(camera=False)
        with rig:
            camera = rig.start_camera(first_frame=FIRST)
            with pytest.raises(RenderCacheMiss):
                list(camera)


def test_a_camera_started_too_late_for_its_first_frame_is_refused(cache_root):
    config = dataclasses.replace(CONFIG, n_frames=1, realtime=False)
    with RenderCache.open(next(cache_root.iterdir())) as cache:
        rig = SimulatedRig(config, renderer=CachedRenderer(cache))
        rig.open(camera=False)
        with rig, pytest.raises(RuntimeError, match=r"first_frame=0\): that frame's exposure"):
            rig.start_camera(first_frame=0)


def test_ensure_reuses_extends_and_survives_a_killed_build(cache_root, tmp_path):
    root = tmp_path / "render"
    with RenderCache.ensure(CONFIG, FIRST, 2, root, progress=None) as short:
        folder = short.folder
        kept = short.frame(1).left.bgr.copy()
    # a build killed after writing bytes past the committed count
    with open(folder / "left_bgr.u8", "ab") as stray:
        stray.write(b"\xff" * 1000)
    mtime = (folder / "poses.f64").stat().st_mtime_ns
    with RenderCache.ensure(CONFIG, FIRST, 2, root, progress=None) as again:
        assert again.frames == 2 and (folder / "poses.f64").stat().st_mtime_ns == mtime
    with RenderCache.ensure(CONFIG, FIRST, 3, root, progress=None) as longer:
        assert longer.frames == 3
        np.testing.assert_array_equal(longer.frame(1).left.bgr, kept)
        np.testing.assert_array_equal(longer.poses[2], RenderCache.open(
            next(cache_root.iterdir())).poses[2])  # fmt: skip
        size = (folder / "left_bgr.u8").stat().st_size
        assert size == 3 * longer.frame(0).left.bgr.nbytes


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda f: (f / CACHE_JSON).unlink(), "not a render cache"),
        (lambda f: (f / CACHE_JSON).write_text("{", encoding="utf-8"), "cache.json: unreadable"),
        (lambda f: (f / CACHE_JSON).write_text('{"key": 1}', encoding="utf-8"),
         "cache.json: not a render cache description"),
        (lambda f: (f / "right_depth.f32").write_bytes(b"12"),
         f"right_depth.f32: 2 bytes, the {FRAMES} frames of cache.json need"),
    ],
)  # fmt: skip
def test_a_damaged_cache_is_refused_naming_the_file(cache_root, tmp_path, damage, message):
    folder = _copy(cache_root, tmp_path)
    damage(folder)
    with pytest.raises(RenderCacheError, match=message):
        RenderCache.open(folder)


def test_a_cache_of_another_key_is_refused(cache_root, tmp_path):
    folder = _copy(cache_root, tmp_path)
    meta = json.loads((folder / CACHE_JSON).read_text(encoding="utf-8"))
    meta["key"]["look"] = "printed"
    (folder / CACHE_JSON).write_text(json.dumps(meta), encoding="utf-8")
    with pytest.raises(RenderCacheError, match="made for CacheKey\\(look='printed'"):
        RenderCache.ensure(CONFIG, FIRST, 1, tmp_path, progress=None)
