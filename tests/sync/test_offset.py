"""`sync offset`: the camera↔tracker offset from images — a recorded session's layout read
back, and the simulated rig through the real driver (with a cheap plane renderer)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from arthromap.cli import build_parser
from hw.endoscope.replay import SessionFramesWriter
from hw.endoscope.source import StereoFrame
from hw.ndi.console import CSV_COLUMNS
from hw.sim.motion import SweepMotion, make_pose
from sync.sessions import SessionReadError, offset_session, read_session
from sync.sim_runs import offset_sim
from tests.sync.plane import PlaneRenderer

MOTION = SweepMotion(
    amplitude_mm=(14.0, 10.0, 2.0),
    period_s=(2.4, 1.8, 3.6),
    rotation_amplitude_rad=(0.05, 0.04, 0.1),
    rotation_period_s=(2.8, 2.0, 3.2),
)
T_SENSOR_CAM = make_pose(Rotation.from_euler("xyz", [4.0, -7.0, 95.0], degrees=True),
                         np.array([1.8, -2.4, -6.5]))  # fmt: skip


def _write_session(path: Path, offset_ms: float, seconds: float = 12.0, seed: int = 0) -> float:
    """A session folder: frames exposed every 40 ms, received 30 ms later; the tracker measures
    every 25 ms, its pose `30 + offset` ms old, received 1 ms later with Aurora-like noise.
    Returns the true offset (ns) the synchroniser needs."""
    rng = np.random.default_rng(seed)
    renderer = PlaneRenderer(MOTION.pose_at(0.0), seed=seed)
    t0 = 5_000_000_000_000
    cam_latency, trk_latency = 30_000_000, 30_000_000 + round(offset_ms * 1e6)
    with SessionFramesWriter(path) as writer:
        for k in range(int(seconds * 25)):
            t_exp = t0 + k * 40_000_000
            image = renderer.render(MOTION.pose_at((t_exp - t0) / 1e9)).left.bgr
            receipt = t_exp + cam_latency + int(rng.uniform(0, 2e6))
            writer.write(StereoFrame(image, image, receipt, t_exp, k, 0))
    with (path / "tracker.csv").open("w", newline="") as f:
        out = csv.writer(f)
        out.writerow(CSV_COLUMNS)
        for j in range(int(seconds * 40) + 20):
            t_meas = t0 - 200_000_000 + j * 25_000_000
            T = MOTION.pose_at((t_meas - trk_latency - t0) / 1e9) @ np.linalg.inv(T_SENSOR_CAM)
            rot = Rotation.from_matrix(T[:3, :3]) * Rotation.from_rotvec(rng.normal(0, 3e-3, 3))
            p = T[:3, 3] + rng.normal(0, 0.3, 3)
            receipt = t_meas + 1_000_000 + int(rng.uniform(0, 3e-3) * 1e9)
            out.writerow(["0A", receipt, 1000 + j, "VALID", "00000031", "0000",
                          *rot.as_quat(), *p, 0.1])  # fmt: skip
    return trk_latency + 1_000_000 - cam_latency


@pytest.mark.slow
@pytest.mark.parametrize(("offset_ms", "seed"), [(0.0, 0), (80.0, 2)])
def test_session_offset_from_images(tmp_path: Path, offset_ms: float, seed: int) -> None:
    """12 s of a plane 60 mm away, the camera sweeping at ~30 mm/s, tracker noise ~0.5 mm /
    0.3°: the estimate is within its own ±3σ and a couple of ms (1 ms needs longer
    recordings)."""
    true_ns = _write_session(tmp_path, offset_ms, seed=seed)
    result = offset_session(tmp_path, plot=str(tmp_path / "offset.png"))
    error = abs(result["offset_ms"] - true_ns / 1e6)
    assert result["frames"] == 300
    assert error < 2.5 and error < 3 * result["uncertainty_ms"] + 0.3, result
    assert 0 < result["uncertainty_ms"] < 2.5 and result["correlation"] > 0.9
    assert (tmp_path / "offset.png").stat().st_size > 10_000


def test_session_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(SessionReadError, match=r"frames\.csv"):
        read_session(tmp_path)
    _write_session(tmp_path, 10.0, seconds=1.0)
    lines = (tmp_path / "tracker.csv").read_text().splitlines(keepends=True)
    (tmp_path / "tracker.csv").write_text("".join(lines[:5]) + "0A,12,x\n")
    with pytest.raises(SessionReadError, match=r"tracker\.csv: line 6"):
        read_session(tmp_path)
    (tmp_path / "tracker.csv").write_text("".join(lines[:5]) + "0A,12,x")  # torn: ignored
    assert len(read_session(tmp_path).sample_t_ns) == 4


def test_offset_command_is_registered() -> None:
    args = build_parser().parse_args(["sync", "offset", "--sim", "--offset-ms", "20"])
    assert args.sim and args.offset_ms == 20.0 and callable(args.handler)
    args = build_parser().parse_args(["sync", "offset", "some/session", "--plot", "x.png"])
    assert args.session == "some/session" and not args.sim and args.plot == "x.png"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["sync", "offset"])


@pytest.mark.slow
def test_offset_command_on_a_session(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    true_ns = _write_session(tmp_path, 25.0, seconds=5.0)
    args = build_parser().parse_args(["sync", "offset", str(tmp_path)])
    assert args.handler(args) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["frames"] == 125 and result["uncertainty_ms"] > 0
    assert abs(result["offset_ms"] - true_ns / 1e6) < 10.0  # 5 s: the path, not the precision
    args = build_parser().parse_args(["sync", "offset", str(tmp_path / "nothing")])
    assert args.handler(args) == 1
    assert "frames.csv" in capsys.readouterr().err


@pytest.mark.slow
def test_offset_sim_through_the_real_driver(tmp_path: Path) -> None:
    """The rig (camera as fast as possible, the Aurora sim on a pty read by the real driver,
    its Aurora-like noise on) with a plane renderer: the image-based estimate is near truth."""
    renderer = PlaneRenderer(MOTION.pose_at(0.0))
    result = offset_sim(10.0, 50.0, renderer=renderer, trajectory=MOTION,
                        plot=str(tmp_path / "sim.png"))  # fmt: skip
    assert result["frames"] == 250 and result["tracker_samples"] > 300
    error = abs(result["error_ms"])
    assert error < 4.0 and error < 3 * result["uncertainty_ms"] + 0.3, result
    assert 49.0 < result["true_offset_ms"] < 65.0
    assert (tmp_path / "sim.png").is_file()
