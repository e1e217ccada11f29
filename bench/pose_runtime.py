"""Benchmark: the shipped pose model's motions through the runtime, against truth.

Per simulated session (`--data`, sessions that keep true poses): every pair of frames the pose
model's stride apart (``motion.stride_frames``), key after key as `fuse --pose network` chains
them (frames 0, s, 2s, ...), through `FrameNets` over the three models: the first frame's
depth from the depth model refined by stereo (its right image given), then the pose model's
motion ``T_a_b`` alone (``net``) and refined photometrically through that depth (``refined``,
`inference.runtime.pose_refine`). Against the true relative motion of the rectified left
camera: the RMSE of the translation error (mm) and of the rotation angle of the error (deg),
beside the same figures for predicting no motion at all (``no_motion``: the true motion's own
size) and their ratios, and ``kept``: the refinements accepted. The ATE (mm, after SE(3)
alignment) of the keys chained, per chunk of ~100 frames, is given for both.

Run: ``.venv/bin/python bench/pose_runtime.py --data hc2 hp2 [--models models] [--threads 1]``
(prints one JSON line per session).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

# run as a script, bench/ is sys.path[0], and bench/capture.py would shadow the capture package
sys.path[0] = str(Path(__file__).resolve().parents[1])

import numpy as np  # noqa: E402

from capture.calib_files import RemapRectifier  # noqa: E402
from capture.dataset import Session, StereoPairDataset  # noqa: E402
from inference.evaluate import trajectory  # noqa: E402
from inference.runtime.frame_nets import FrameNets  # noqa: E402

CHUNK_FRAMES = 100


def score_session(path: Path, models: Path, threads: int) -> dict:
    """The figures of one session (see module)."""
    session = Session(path)
    rectifier = RemapRectifier(session.calibration())
    files = (models / f"realtime_{n}.onnx" for n in ("depth", "seg", "pose"))
    nets = FrameNets.load(*files, threads=threads, K=rectifier.K, baseline_mm=rectifier.baseline_mm)
    stride = nets.pose_stride_frames
    chained = trajectory.chained_keys(session.has_pose_gt, stride)
    pairs = StereoPairDataset([session], stride=stride, with_gt=True,
                              pairs=[(0, a, a + stride) for a in chained[:-1]])  # fmt: skip
    moves: dict[str, list[np.ndarray]] = {"net": [], "refined": [], "truth": []}
    for k in range(len(pairs)):
        sample = pairs[k]
        left_a, right_a, left_b = (
            np.ascontiguousarray(eye[..., ::-1])
            for eye in (sample.left_t, sample.right_t, sample.left_t1)
        )
        nets.reset()
        depth_a = nets(left_a, right_a, motion=False).depth_mm
        moves["net"].append(nets.pair_motion(left_a, left_b)[0])
        moves["refined"].append(nets.pair_motion(left_a, left_b, depth_a)[0])
        moves["truth"].append(sample.T_t_t1_gt)
    T_gt = trajectory.chain_relative(np.stack(moves["truth"]), np.eye(4))
    per_chunk = max(2, CHUNK_FRAMES // stride)
    still = trajectory.rpe(np.repeat(T_gt[:1], len(T_gt), axis=0), T_gt)
    figures: dict = {"session": path.name, "pairs": len(T_gt) - 1, "stride_frames": stride,
                     "no_motion": {"rmse_mm": round(still["rmse_mm"], 3),
                                   "rmse_deg": round(still["rmse_deg"], 3)}}  # fmt: skip
    for name in ("net", "refined"):
        T_est = trajectory.chain_relative(np.stack(moves[name]), np.eye(4))
        error = trajectory.rpe(T_est, T_gt)  # each key pair's motion against the true one
        chunks = trajectory.chunked_ate(T_est, T_gt, per_chunk, min_chunk=min(10, per_chunk))
        figures[name] = {
            "rmse_mm": round(error["rmse_mm"], 3),
            "ratio_mm": round(error["rmse_mm"] / still["rmse_mm"], 3),
            "rmse_deg": round(error["rmse_deg"], 3),
            "ratio_deg": round(error["rmse_deg"] / still["rmse_deg"], 3),
            "ate_per_chunk_mean_rmse_mm": round(float(chunks["mean_rmse_mm"]), 3),
        }
    figures["kept"] = f"{nets.refined}/{nets.refinements}"
    return figures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, nargs="+", required=True, help="simulated sessions")
    parser.add_argument("--models", type=Path, default=Path("models"), help="models folder")
    parser.add_argument("--threads", type=int, default=1, help="intra-op threads per net (1)")
    args = parser.parse_args()
    for path in args.data:
        print(json.dumps(score_session(path, args.models, args.threads)), flush=True)


if __name__ == "__main__":
    main()
