"""Calibration bench: a 30-view simulated session, scored against the rig's truth.

Prints one JSON line: stereo RMS, epipolar error, held-out rectified vertical misalignment
(256×256), hand-eye rotation/translation error against the true T_sensor_cam, and `seconds`,
the wall time of the calibration itself (detection + stereo + rectification + hand-eye; the
rendering of the simulated views is not counted).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

# run as a script, bench/ is sys.path[0], and bench/capture.py would shadow the capture package
sys.path[0] = str(Path(__file__).resolve().parents[1])

import numpy as np  # noqa: E402

from capture.calibration.commands import handeye_views, stereo_from_pairs  # noqa: E402
from capture.calibration.handeye import calibrate_hand_eye  # noqa: E402
from capture.calibration.sim import rotation_error_deg, simulate  # noqa: E402
from capture.calibration.targets import EXAMPLE_DIR, load_board  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--board", default=str(EXAMPLE_DIR / "checkerboard_9x6_1.5mm.toml"))
    parser.add_argument("--views", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--model", default="pinhole")
    args = parser.parse_args()
    board = load_board(args.board)
    session = simulate(board, args.views, 8, args.seed)
    start = time.perf_counter()
    outcome = stereo_from_pairs(session.pairs, board, args.model, heldout=session.heldout)
    views, _ = handeye_views(session.pairs, list(session.T_world_sensor), board)
    result = calibrate_hand_eye(
        views, outcome.calibration.K1, outcome.calibration.D1, fisheye=args.model == "fisheye"
    )
    seconds = time.perf_counter() - start
    rig, c = session.rig, outcome.calibration
    intrinsics = max(
        float(
            np.abs(
                np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]]) / [e.fx, e.fy, e.cx, e.cy] - 1
            ).max()
        )
        for e, K in ((rig.left, c.K1), (rig.right, c.K2))
    )
    figures = {
        "board": board.kind,
        "model": args.model,
        "views": len(c.views),
        "stereo_rms_px": round(c.rms_px, 4),
        "epipolar_px": round(outcome.epipolar_px, 4),
        "vertical_px_rms": round(float(np.sqrt(np.mean(outcome.vertical_px**2))), 4),
        "vertical_px_max": round(float(np.abs(outcome.vertical_px).max()), 4),
        "intrinsics_pct": round(100 * intrinsics, 3),
        "baseline_pct": round(100 * abs(c.baseline_mm / rig.baseline_mm - 1), 3),
        "handeye_deg": round(rotation_error_deg(result.T_sensor_cam, session.T_sensor_cam), 4),
        "handeye_mm": round(
            float(np.linalg.norm(result.T_sensor_cam[:3, 3] - session.T_sensor_cam[:3, 3])), 4
        ),
        "seconds": round(seconds, 2),
    }
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
