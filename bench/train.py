"""Benchmark: training steps per second of each profile and net, and where a step's time goes.

Per profile (``--profiles``) and objective (depth-pose with the card's recipe — stereo, Depth
Hints, the 20 mm angle lever —, its pose stage — the pose net alone on the supervised pose
loss, pairs also reversed — and seg), at batch ``--batch-size`` (8) of 256² frames of a small
simulated printed/cadaver session recorded first, on ``--threads`` torch threads (2), after a
warm-up step, ``--steps`` timed steps, each split into

- ``data_ms``: taking the batch from the in-memory dataset and collating it;
- ``forward_ms``: the objective's forward (nets, warps, losses);
- ``backward_ms``: ``total.backward()``;
- ``optimiser_ms``: the optimiser's step;

with ``steps_per_s`` from their sum. Variants, measured side by side in one run (alternating
order) because the machine's speed drifts from hour to hour: ``channels_last`` (the nets and
images in NHWC) and ``bf16`` (CPU autocast). ``load_avg`` before and after: read the figures
with it.

Measured (realtime profile, batch 8, 2 threads, load 0.4–1.6, two runs side by side):
depth-pose 1.23 steps/s in fp32 (forward 494 ms — the nets and the losses' warps —, backward
304, data 9, optimiser 8), 1.14–1.21 channels-last, 0.39 bf16; seg 2.5–2.7 fp32, 2.3–3.1
channels-last, 0.53 bf16. This CPU has no fast bf16, and channels-last gains nothing for the
depth-pose step: the training stays fp32, NCHW. The pose stage, side by side with depth-pose
(fp32, 1 thread, load 4.4–4.6): 11.3 against 0.51 steps/s (forward 64 ms against 1212,
backward 14 against 762).

Run: ``.venv/bin/python bench/train.py [--profiles realtime,paper] [--steps N] [--threads T]
[--variants fp32,channels_last,bf16]``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch is imported
# run as a script, bench/ is sys.path[0], and bench/capture.py would shadow the capture package
sys.path[0] = str(Path(__file__).resolve().parents[1])

import torch  # noqa: E402

from capture.calib_files import write_rig_truth  # noqa: E402
from capture.dataset import StereoPairDataset  # noqa: E402
from capture.session import RecorderConfig  # noqa: E402
from capture.sim_record import record_simulated, sim_rig_config  # noqa: E402
from hw.sim.rig import SimulatedRig  # noqa: E402
from inference.train.data import DepthPoseData, SegData  # noqa: E402
from inference.train.depth_pose import DepthPoseConfig, DepthPoseObjective, build_nets  # noqa: E402
from inference.train.seg import SegObjective, build_seg_net  # noqa: E402


def _record(root: Path, look: str, seconds: float) -> Path:
    calib = root / "calib"
    if not calib.exists():
        write_rig_truth(calib, SimulatedRig().truth)
    config = sim_rig_config(seconds, look=look, seed=1, motion="sweep", view=1, speed_mm_s=12.0,
                            drop_probability=0.0)  # fmt: skip
    out = root / look
    record_simulated(out, calib, rig_config=config,
                     recorder_config=RecorderConfig(durable=False), status=None)  # fmt: skip
    return out


def _objective(kind: str, profile: str, session: Path) -> tuple[torch.nn.Module, object]:
    if kind in ("depth-pose", "pose-stage"):
        joint = kind == "depth-pose"  # the stage's `init` names no file: no trained depth needed
        stage = {} if joint else {"pose_only": True, "reversed_pairs": True, "init": "(untrained)"}
        config = DepthPoseConfig(profile=profile, hints=joint, batch_size=8, **stage)
        pairs = StereoPairDataset([session], stride=config.stride)
        data = DepthPoseData(pairs, pose_filter_s=config.pose_filter_s, stereo=joint, hints=joint,
                             reversed_pairs=not joint)  # fmt: skip
        depth, pose = build_nets(config, focal_px=float(data.K[0, 0]), baseline_mm=data.baseline_mm)
        return DepthPoseObjective(depth, pose, config), data
    pairs = StereoPairDataset([session], stride=1, with_gt=True)
    return SegObjective(build_seg_net(profile)), SegData(pairs, augment=True, seed=0)


def _channels_last(batch):
    if isinstance(batch, dict):
        return {k: _channels_last(v) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(_channels_last(v) for v in batch)
    if isinstance(batch, torch.Tensor) and batch.ndim == 4:
        return batch.contiguous(memory_format=torch.channels_last)
    return batch


def measure(objective, data, variant: str, batch_size: int, steps: int) -> dict[str, float]:
    """The median split of `steps` steps (after one warm-up) of `objective` on `data`."""
    if variant == "channels_last":
        objective = objective.to(memory_format=torch.channels_last)
    objective.train()
    trained = getattr(objective, "trained_parameters", objective.parameters)
    optimizer = torch.optim.Adam(trained(), lr=1e-4)
    splits: dict[str, list[float]] = {k: [] for k in ("data", "forward", "backward", "optimiser")}
    for step in range(steps + 1):
        t0 = time.perf_counter()
        start = (step * batch_size) % max(1, len(data) - batch_size)
        batch = torch.utils.data.default_collate([data[start + i] for i in range(batch_size)])
        if variant == "channels_last":
            batch = _channels_last(batch)
        t1 = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=variant == "bf16"):
            losses = objective(batch, 0)
        t2 = time.perf_counter()
        optimizer.zero_grad(set_to_none=True)
        losses["total"].backward()
        t3 = time.perf_counter()
        optimizer.step()
        t4 = time.perf_counter()
        if step:  # the first is the warm-up
            for key, dt in zip(splits, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
                splits[key].append(dt * 1e3)
    out = {f"{k}_ms": round(statistics.median(v), 1) for k, v in splits.items()}
    out["steps_per_s"] = round(1e3 / sum(out.values()), 3)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--profiles", default="realtime")
    parser.add_argument("--variants", default="fp32,channels_last,bf16")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        printed = _record(Path(tmp), "printed", 1.6)
        sessions = {"depth-pose": printed, "pose-stage": printed,
                    "seg": _record(Path(tmp), "cadaver", 1.6)}  # fmt: skip
        for profile in args.profiles.split(","):
            for kind, session in sessions.items():
                variants = args.variants.split(",")
                results: dict[str, dict[str, float]] = {}
                for turn in range(2):  # alternate the order: the machine drifts
                    for variant in variants if turn == 0 else variants[::-1]:
                        torch.manual_seed(0)
                        objective, data = _objective(kind, profile, session)
                        figures = measure(objective, data, variant, args.batch_size, args.steps)
                        old = results.get(variant)
                        results[variant] = figures if old is None else {
                            k: round((old[k] + figures[k]) / 2, 3) for k in figures
                        }  # fmt: skip
                for variant, figures in results.items():
                    row = {"profile": profile, "net": kind, "variant": variant,
                           "batch": args.batch_size, "threads": args.threads}  # fmt: skip
                    row.update(figures)
                    print(json.dumps(row), flush=True)
    print(json.dumps({"load_avg": [round(load_before, 2), round(os.getloadavg()[0], 2)]}))


if __name__ == "__main__":
    main()
