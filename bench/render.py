"""Benchmark: simulated stereo arthroscope frames per second, per look.

Renders 384×384 stereo pairs of the synthetic knee (both eyes, with ground-truth depth and
labels) along the portal sweep and prints one JSON line at the end, e.g.::

    {"bench": "render", "width": 384, "height": 384, "frames": 60, "threads": 2,
     "stereo_fps": {"printed": 17.3, "cadaver": 17.5}, "ms_per_frame": {...},
     "cast_ms": {...}, "shade_ms": {...}, "build_s": {...}, "load_avg": [...]}

``stereo_fps`` comes from the median frame time (other processes on a shared machine make the
mean noisy); ``cast_ms`` is the median time of the ray cast alone, the floor under it, and
``shade_ms`` the rest of a frame (median frame time − median cast time). ``load_avg`` is the
1-minute load average before and after the run: on a shared machine, read the figures with it.

Run: ``.venv/bin/python bench/render.py [--frames N] [--threads T]``.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import open3d as o3d

from hw.sim.camera import arthroscope_rig
from hw.sim.phantom import LOOKS, Look, Phantom, knee_phantom
from hw.sim.render import StereoRenderer


def bench_look(look: Look, frames: int, threads: int) -> dict[str, float]:
    start = time.perf_counter()
    phantom = knee_phantom(look)
    renderer = StereoRenderer(phantom, arthroscope_rig(), threads=threads)
    build_s = time.perf_counter() - start
    motion = phantom.portal_motion(view=0)
    poses = motion.poses_at(np.arange(frames) / 25.0)
    renderer.render(poses[0])  # warm-up
    frame_s = []
    for pose in poses:
        start = time.perf_counter()
        frame = renderer.render(pose)
        frame_s.append(time.perf_counter() - start)
        assert frame.left.depth_mm.any() and frame.right.labels.any()
    cast_s = _cast_only(phantom, poses[: min(frames, 20)], threads)
    median = float(np.median(frame_s))
    return {
        "fps": round(1.0 / median, 2),
        "ms": round(1e3 * median, 2),
        "cast_ms": round(1e3 * float(np.median(cast_s)), 2),
        "shade_ms": round(1e3 * (median - float(np.median(cast_s))), 2),
        "build_s": round(build_s, 2),
    }


def _cast_only(phantom: Phantom, poses: np.ndarray, threads: int) -> list[float]:
    """Times of the bare `cast_rays` call for both eyes at each pose (no shading)."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(phantom.vertices.astype(np.float32)),
        o3d.core.Tensor(phantom.triangles.astype(np.uint32)),
    )
    rig = arthroscope_rig()
    times = []
    for T_world_cam in poses:
        rays = []
        for camera, T in ((rig.left, T_world_cam), (rig.right, T_world_cam @ rig.T_left_right)):
            directions = camera.ray_directions().reshape(-1, 3) @ T[:3, :3].T
            rays.append(np.hstack([np.broadcast_to(T[:3, 3], directions.shape), directions]))
        tensor = o3d.core.Tensor(np.vstack(rays).astype(np.float32))
        start = time.perf_counter()
        scene.cast_rays(tensor, threads)
        times.append(time.perf_counter() - start)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    args = parser.parse_args()
    o3d.utility.set_max_threads(args.threads)
    load_before = os.getloadavg()[0]
    results = {look: bench_look(look, args.frames, args.threads) for look in LOOKS}
    print(
        json.dumps(
            {
                "bench": "render",
                "width": 384,
                "height": 384,
                "frames": args.frames,
                "threads": args.threads,
                "stereo_fps": {look: r["fps"] for look, r in results.items()},
                "ms_per_frame": {look: r["ms"] for look, r in results.items()},
                "cast_ms": {look: r["cast_ms"] for look, r in results.items()},
                "shade_ms": {look: r["shade_ms"] for look, r in results.items()},
                "build_s": {look: r["build_s"] for look, r in results.items()},
                "load_avg": [round(load_before, 2), round(os.getloadavg()[0], 2)],
            }
        )
    )


if __name__ == "__main__":
    main()
