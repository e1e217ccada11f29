"""`arthromap sync offset SESSION`: the camera↔tracker offset of a recorded session, read with
capture's own readers (frames.csv, the left frames, tracker.csv) — a session written by the
session recorder, the one writer of those files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from arthromap.cli import build_parser, main
from capture.session import RecorderConfig, SessionRecorder
from capture.session_errors import SessionFormatError
from capture.session_offset import offset_session, read_recording
from hw.endoscope.source import StereoFrame
from hw.ndi.replies import HandleStatus
from hw.ndi.sample import ToolSample
from hw.sim.rig import RigConfig
from tests.sync.plane import SWEEP, PlaneRenderer

T_SENSOR_CAM = RigConfig().T_sensor_cam


def _write_session(path: Path, offset_ms: float, seconds: float = 12.0, seed: int = 0) -> float:
    """A session recorded by `SessionRecorder`: frames exposed every 40 ms, received 30 ms
    later; the tracker measures every 25 ms, its pose `30 + offset` ms old, received 1 ms later
    with Aurora-like noise. Returns the true offset (ns) the synchroniser needs."""
    rng = np.random.default_rng(seed)
    renderer = PlaneRenderer(SWEEP.pose_at(0.0), seed=seed)
    t0 = 5_000_000_000_000
    cam_latency, trk_latency = 30_000_000, 30_000_000 + round(offset_ms * 1e6)
    config = RecorderConfig(durable=False, queue_frames=512, writer_threads=1)
    with SessionRecorder(path, T_SENSOR_CAM, config=config) as recorder:
        for j in range(int(seconds * 40) + 20):
            t_meas = t0 - 200_000_000 + j * 25_000_000
            T = SWEEP.pose_at((t_meas - trk_latency - t0) / 1e9) @ np.linalg.inv(T_SENSOR_CAM)
            rot = Rotation.from_matrix(T[:3, :3]) * Rotation.from_rotvec(rng.normal(0, 3e-3, 3))
            qx, qy, qz, qw = (float(v) for v in rot.as_quat())
            tx, ty, tz = (float(v) for v in T[:3, 3] + rng.normal(0, 0.3, 3))
            receipt = t_meas + 1_000_000 + int(rng.uniform(0, 3e-3) * 1e9)
            recorder.add_sample(ToolSample(0x0A, receipt, 1000 + j, HandleStatus.VALID, 0x31, 0,
                                           (qx, qy, qz, qw), (tx, ty, tz), 0.1))  # fmt: skip
        for k in range(int(seconds * 25)):
            t_exp = t0 + k * 40_000_000
            image = renderer.render(SWEEP.pose_at((t_exp - t0) / 1e9)).left.bgr
            receipt = t_exp + cam_latency + int(rng.uniform(0, 2e6))
            recorder.add_frame(StereoFrame(image, image, receipt, t_exp, k, 0),
                               reason="NO_SAMPLE_BEFORE")  # fmt: skip
    return trk_latency + 1_000_000 - cam_latency


@pytest.mark.slow
@pytest.mark.parametrize(("offset_ms", "seed"), [(0.0, 0), (80.0, 2)])
def test_session_offset_from_images(tmp_path: Path, offset_ms: float, seed: int) -> None:
    """12 s of a plane 60 mm away, the camera sweeping at ~30 mm/s, tracker noise ~0.5 mm /
    0.3°: the estimate is within its own ±3σ and a couple of ms (1 ms needs longer
    recordings)."""
    true_ns = _write_session(tmp_path / "s", offset_ms, seed=seed)
    result = offset_session(tmp_path / "s", plot=str(tmp_path / "offset.png"))
    error = abs(result["offset_ms"] - true_ns / 1e6)
    assert result["frames"] == 300
    assert error < 2.5 and error < 3 * result["uncertainty_ms"] + 0.3, result
    assert 0 < result["uncertainty_ms"] < 2.5 and result["correlation"] > 0.9
    assert (tmp_path / "offset.png").stat().st_size > 10_000


def test_session_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(SessionFormatError, match=r"frames\.csv: missing"):
        read_recording(tmp_path)
    session = tmp_path / "s"
    _write_session(session, 10.0, seconds=1.0)
    recording = read_recording(session)
    assert len(recording.frame_t_ns) == 25 and len(recording.sample_t_ns) == 60
    assert recording.grey.shape == (25, 160, 160) and recording.sample_valid.all()
    assert np.allclose(recording.T_world_sensor[:, 3], [0, 0, 0, 1])
    lines = (session / "tracker.csv").read_text().splitlines(keepends=True)
    (session / "tracker.csv").write_text("".join(lines[:5]) + "0A,12,x\n")
    with pytest.raises(SessionFormatError, match=r"tracker\.csv: line 6 has 3 fields"):
        read_recording(session)
    (session / "tracker.csv").write_text("".join(lines[:5]) + "0A,12,x")  # torn: ignored
    assert len(read_recording(session).sample_t_ns) == 4


def test_the_command_refuses_a_tracker_row_the_session_reader_refuses(tmp_path: Path,
                                                                      capsys) -> None:  # fmt: skip
    """One reader of tracker.csv: a sample whose status is no NDI status is refused by
    ``sync offset SESSION`` as by ``dataset check``, naming the file, line and field (the
    estimate used to read it as a missing sample)."""
    session = tmp_path / "s"
    _write_session(session, 10.0, seconds=1.0)
    lines = (session / "tracker.csv").read_text().splitlines(keepends=True)
    lines[3] = lines[3].replace(",VALID,", ",LOST,")
    (session / "tracker.csv").write_text("".join(lines))
    assert main(["sync", "offset", str(session)]) == 1
    err = capsys.readouterr().err
    assert "tracker.csv: line 4, field status: 'LOST'" in err, err


def test_offset_command_is_registered(capsys: pytest.CaptureFixture) -> None:
    args = build_parser().parse_args(["sync", "offset", "--sim", "--offset-ms", "20"])
    assert args.sim and args.offset_ms == 20.0 and callable(args.handler)
    args = build_parser().parse_args(["sync", "offset", "some/session", "--plot", "x.png"])
    assert args.session == "some/session" and not args.sim and args.plot == "x.png"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["sync", "offset"])
    with pytest.raises(SystemExit):  # one group: sync's check, capture's offset
        main(["sync", "--help"])
    listed = capsys.readouterr().out.split()
    assert listed.index("check") < listed.index("offset")


@pytest.mark.slow
def test_offset_command_on_a_session(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    true_ns = _write_session(tmp_path / "s", 25.0, seconds=5.0)
    assert main(["sync", "offset", str(tmp_path / "s")]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["frames"] == 125 and result["uncertainty_ms"] > 0
    assert abs(result["offset_ms"] - true_ns / 1e6) < 10.0  # 5 s: the path, not the precision
    assert main(["sync", "offset", str(tmp_path / "nothing")]) == 1
    assert "frames.csv" in capsys.readouterr().err
