"""Benchmark: semantic TSDF fusion against Open3D's plain integration, and the map it makes.

One chunk of `--frames` frames of the simulated knee along the rig's portal sweep (25 fps):
ground-truth depth and labels ray cast straight into the rectified 256×256 camera of the true
rig calibration (the images are the class colours: colour costs the same whatever it shows),
fused at `--voxel-mm` (0.25 mm) with true poses. Prints one JSON line, e.g.::

    {"bench": "fusion", "frames": 100, "voxel_mm": 0.25, "threads": 2, "plain_ms": 61.5,
     "semantic_ms": 84.0, "ratio": 1.37, "mesh_s": 0.6, "chamfer_mm_gt": 0.018,
     "label_acc_gt": 0.997, "fscore_gt": {...}, "peak_mb": 900, ...}

- ``plain_ms``: Open3D's own pipeline for one frame — `compute_unique_block_coordinates` and
  `integrate` — on a plain TSDF grid (tsdf and weight only, float32), median over frames;
- ``plain_colour_ms``: the same with a colour attribute (tsdf, weight, colour: the attribute
  types of ours);
- ``semantic_ms``: `SemanticVolume.blocks_for` + `integrate` (tsdf, weight, plus the class
  evidence: label counts; no image colour, as `fuse --colour class` fuses) on the same frames
  in the same run, ``semantic_probs_ms`` with softmax probabilities (summed log-probabilities,
  what `--depth network` fuses; the probabilities are the one-hot labels softened to 0.9), and
  ``semantic_colour_ms`` with label counts and the image colour (``--colour image``), all five
  interleaved frame by frame (the order rotates), medians; ``ratio`` = semantic_ms / plain_ms
  (the target), ``ratio_probs`` = semantic_probs_ms / plain_ms, ``ratio_colour`` =
  semantic_colour_ms / plain_colour_ms;
- ``mesh_s``: extracting the chunk's labelled mesh (`SemanticVolume.extract_mesh`);
- ``chamfer_mm_gt``, ``fscore_gt``, ``label_acc_gt``: `inference.fusion.evaluate` scores of
  that mesh against the phantom, the truth restricted to what the frames saw;
- ``peak_mb``: the process's peak resident memory (phantom and frames included);
  ``volume_mb``: the volume's voxel buffers (its bound, `capacity_blocks` × bytes per block);
- ``load_avg``: the 1-minute load average before and after (read the times with it on a shared
  machine).

Targets (`docs/measurements.md`): ratio ≤ 1.5 (against plain TSDF integration),
chamfer_mm_gt ≤ 0.05, label_acc_gt ≥ 0.97. Measured alternating with the volume that always
kept the image colour (2 threads, load 6.4-6.6): ratio 2.05 / 2.11 before, 1.63 / 1.56 after;
ratio_probs 2.83 / 2.77 before, 1.97 / 1.90 after; the same chamfer_mm_gt (0.0102) and
label_acc_gt (0.9974).

Run: ``.venv/bin/python bench/fusion.py [--frames N] [--voxel-mm V] [--threads T]``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

# run as a script, bench/ is sys.path[0], and bench/capture.py would shadow the capture package
sys.path[0] = str(Path(__file__).resolve().parents[1])

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import open3d as o3d  # noqa: E402

from capture.calib_files import RemapRectifier, load_calibration, write_rig_truth  # noqa: E402
from hw.sim.camera import arthroscope_rig  # noqa: E402
from hw.sim.phantom import knee_phantom  # noqa: E402
from hw.sim.rig import RigConfig, knee_trajectory  # noqa: E402
from inference.fusion.evaluate import TruthSurface, score_map, seen_surface  # noqa: E402
from inference.fusion.render import class_rgb  # noqa: E402
from inference.fusion.volume import SemanticVolume, VolumeConfig  # noqa: E402


def rectified_camera() -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """(K, R1, size) of the true rig's rectified left camera."""
    truth = SimpleNamespace(stereo=arthroscope_rig(), T_sensor_cam=np.eye(4),
                            tracker_latency_ns=0, camera_latency_ns=0)  # fmt: skip
    with tempfile.TemporaryDirectory() as folder:
        rectifier = RemapRectifier(load_calibration(write_rig_truth(Path(folder) / "c", truth)))
    return rectifier.K, rectifier.R1, rectifier.size


def plain_grid(config: VolumeConfig, colour: bool) -> o3d.t.geometry.VoxelBlockGrid:
    """Open3D's grid with tsdf and weight, float32 both (its depth-only integrate takes no
    other weight type); with `colour`, our attribute types (uint16 weight and colour)."""
    names, types, channels = ["tsdf", "weight"], [o3d.core.float32, o3d.core.float32], [1, 1]
    if colour:
        names, types, channels = [*names, "color"], [o3d.core.float32, o3d.core.uint16,
                                                     o3d.core.uint16], [1, 1, 3]  # fmt: skip
    return o3d.t.geometry.VoxelBlockGrid(
        tuple(names), tuple(types), tuple(channels), config.voxel_mm, config.block_resolution,
        config.capacity_blocks, o3d.core.Device("CPU:0"),
    )  # fmt: skip


def plain_integrate(grid: o3d.t.geometry.VoxelBlockGrid, config: VolumeConfig,
                    depth: np.ndarray, colour: np.ndarray | None, K: np.ndarray,
                    T_world_cam: np.ndarray) -> None:  # fmt: skip
    """Open3D's own pipeline for one frame (without `colour`: depth only)."""
    depth_image = o3d.t.geometry.Image(o3d.core.Tensor(depth))
    intrinsic = o3d.core.Tensor(K)
    extrinsic = o3d.core.Tensor(np.linalg.inv(T_world_cam))
    blocks = grid.compute_unique_block_coordinates(
        depth_image, intrinsic, extrinsic, 1.0, config.depth_max_mm, config.trunc_voxels
    )
    if colour is None:
        grid.integrate(blocks, depth_image, intrinsic, extrinsic, 1.0, config.depth_max_mm,
                       config.trunc_voxels)  # fmt: skip
        return
    colour_image = o3d.t.geometry.Image(o3d.core.Tensor(colour.astype(np.float32)))
    grid.integrate(blocks, depth_image, colour_image, intrinsic, extrinsic, 1.0,
                   config.depth_max_mm, config.trunc_voxels)  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--voxel-mm", type=float, default=0.25)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    o3d.utility.set_max_threads(args.threads)
    cv2.setNumThreads(args.threads)
    load_before = os.getloadavg()[0]

    rig_config = RigConfig()
    phantom = knee_phantom(rig_config.look, rig_config.seed)
    truth = TruthSurface.from_meshes(phantom.meshes)
    K, R1, size = rectified_camera()
    T_cam_rect = np.eye(4)
    T_cam_rect[:3, :3] = R1.T
    trajectory = knee_trajectory(phantom, rig_config)
    poses = np.asarray(trajectory.poses_at(np.arange(args.frames) / 25.0)) @ T_cam_rect
    frames = []
    for T in poses:
        depth, labels = truth.cast(K, size, T)
        frames.append((depth, labels, class_rgb(labels.reshape(-1)).reshape(*labels.shape, 3)))

    config = VolumeConfig(voxel_mm=args.voxel_mm, threads=args.threads)
    plain, plain_colour = plain_grid(config, colour=False), plain_grid(config, colour=True)
    class_config = replace(config, image_colour=False)
    volumes = {"semantic": SemanticVolume(class_config),
               "semantic_probs": SemanticVolume(class_config, "log_probs"),
               "semantic_colour": SemanticVolume(config)}  # fmt: skip
    names = ("plain", "plain_colour", *volumes)
    seconds: dict[str, list[float]] = {name: [] for name in names}
    for i, ((depth, labels, colour), T) in enumerate(zip(frames, poses, strict=True)):
        probs = np.where(np.arange(config.n_classes)[:, None, None] == labels, 0.9,
                         0.1 / (config.n_classes - 1)).astype(np.float32)  # fmt: skip
        turn = i % len(names)
        for name in names[turn:] + names[:turn]:
            start = time.perf_counter()
            if name == "plain":
                plain_integrate(plain, config, depth, None, K, T)
            elif name == "plain_colour":
                plain_integrate(plain_colour, config, depth, colour, K, T)
            else:
                volume = volumes[name]
                evidence = {"probs": probs} if name == "semantic_probs" else {"labels": labels}
                volume.integrate(volume.blocks_for(depth, K, T), depth,
                                 colour if volume.config.image_colour else None, K, T,
                                 **evidence)  # fmt: skip
            seconds[name].append(time.perf_counter() - start)
    volume = volumes["semantic"]
    start = time.perf_counter()
    mesh = volume.extract_mesh()
    mesh_s = time.perf_counter() - start
    seen = seen_surface(truth, K, [f[0] for f in frames], poses, config.depth_max_mm,
                        spacing_mm=config.voxel_mm)  # fmt: skip
    scores = score_map(mesh, truth, seen)
    ms = {name: float(1e3 * np.median(seconds[name])) for name in names}
    print(json.dumps({
        "bench": "fusion", "frames": args.frames, "voxel_mm": args.voxel_mm,
        "threads": args.threads, "image": list(size),
        **{f"{name}_ms": round(ms[name], 2) for name in names},
        "ratio": round(ms["semantic"] / ms["plain"], 3),
        "ratio_probs": round(ms["semantic_probs"] / ms["plain"], 3),
        "ratio_colour": round(ms["semantic_colour"] / ms["plain_colour"], 3),
        "mesh_s": round(mesh_s, 3),
        "chamfer_mm_gt": round(scores.chamfer_mm, 4), "fscore_gt": scores.fscore,
        "label_acc_gt": round(scores.label_accuracy, 4), "vertices": scores.vertices,
        "blocks": volume.active_blocks, "capacity_blocks": volume.capacity,
        "volume_mb": round(volume.memory_bytes / 2**20, 1),
        "peak_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "load_avg": [round(load_before, 2), round(os.getloadavg()[0], 2)],
    }))  # fmt: skip


if __name__ == "__main__":
    main()
