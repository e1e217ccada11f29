"""The rig file of `arthromap record --config` (strict loading: errors name the file and the key)
and `record --config` end to end against the real components with simulated devices beneath:
the real NDI driver on a `SimulatedAurora`'s pty, the real V4L2 source on `FakeV4L2` (a
side-by-side MJPG device at 25 fps on the host clock), the real synchroniser and recorder."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest

from arthromap.cli import build_parser
from capture.calib_files import write_rig_truth
from capture.check import check_session
from capture.dataset import Session
from capture.record_cli import run_record
from capture.rig_config import (
    CALIBRATION,
    FIRST,
    RigFile,
    RigFileError,
    default_values,
    load_rig_config,
)
from hw.endoscope.fake_v4l2 import FakeCamera, FakeFormat, FakeV4L2
from hw.ndi.sim import SimulatedAurora
from hw.sim.rig import RigConfig, SimulatedRig
from tests.capture.support import image

EXAMPLE = Path(__file__).parents[2] / "capture" / "rigs" / "example.toml"
DEVICE = "/dev/video0"
SECONDS = 2.0

GOOD = """
[tracker]
port = "/dev/ttyUSB1"
baud = 921600
mode = "tx"
sensor_handle = 10
rom_files = ["tools/probe.rom"]

[camera]
devices = ["/dev/video2", "/dev/video3"]
format = "YUYV"
size = [640, 480]
fps = 30
layout = "top-bottom"

[sync]
max_wait_ms = 80
time_offset_ms = -3.5
"""


def write(tmp_path: Path, text: str, name: str = "rig.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def minimal(port: str = "/dev/ttyUSB0", extra: str = "") -> str:
    return f'[tracker]\nport = "{port}"\n{extra}\n[camera]\ndevices = ["{DEVICE}"]\n'


# ------------------------------------------------------------------------------------ loading


def test_a_full_file_loads_every_key(tmp_path):
    (tmp_path / "tools").mkdir()
    (tmp_path / "tools" / "probe.rom").write_bytes(b"\0" * 8)
    rig = load_rig_config(write(tmp_path, GOOD))
    assert rig.tracker.port == "/dev/ttyUSB1" and rig.tracker.baud == 921600
    assert rig.tracker.mode == "tx" and rig.tracker.handle == 10
    assert rig.tracker.rom_files == (tmp_path / "tools" / "probe.rom",)  # beside the rig file
    driver = rig.tracker.driver_config()
    assert (driver.baud, driver.mode, driver.rom_files) == (921600, "tx", rig.tracker.rom_files)
    assert rig.camera.devices == ("/dev/video2", "/dev/video3")
    fmt = rig.camera.capture_format()
    assert (fmt.pixel_format, fmt.width, fmt.height, fmt.fps) == ("YUYV", 640, 480, 30.0)
    assert rig.camera.layout == "top-bottom"
    assert rig.sync.max_wait_ns == 80_000_000
    assert rig.time_offset_ns(calibration_offset_ns=123) == -3_500_000  # the file wins
    json.dumps(rig.as_dict())  # what the session stores


def test_omitted_keys_take_the_drivers_defaults(tmp_path):
    rig = load_rig_config(write(tmp_path, minimal()))
    assert rig.tracker.sensor_handle == FIRST and rig.tracker.handle is None
    assert rig.sync.time_offset_ms == CALIBRATION
    assert rig.time_offset_ns(calibration_offset_ns=7_000) == 7_000
    defaults = default_values()
    assert (rig.tracker.baud, rig.tracker.mode) == (115200, "bx")
    assert rig.camera.size == defaults["camera"]["size"] == (768, 384)
    assert rig.sync.max_wait_ns == 100_000_000


def test_the_example_file_loads_and_shows_the_defaults():
    rig = load_rig_config(EXAMPLE)
    # a real rig's file, by a name of its own: the simulated rig's settings are RigConfig
    assert type(rig) is RigFile and RigFile.__name__ != RigConfig.__name__
    for table, values in default_values().items():
        section = getattr(rig, table)
        for key, value in values.items():
            assert getattr(section, key) == value, (table, key)


@pytest.mark.parametrize(
    ("text", "words"),
    [
        (minimal(extra="bauds = 115200"), ["[tracker]", "unknown key 'bauds'", "baud"]),
        (minimal() + "fsp = 25\n", ["[camera]", "unknown key 'fsp'"]),
        (minimal() + "[sync]\nmax_wait = 5\n", ["[sync]", "unknown key 'max_wait'"]),
        (minimal() + "[extra]\n", ["top level", "unknown key 'extra'"]),
        (minimal(extra='baud = "fast"'), ["[tracker] baud", "an integer", "'fast'"]),
        (minimal(extra="baud = 12345"), ["[tracker] baud", "12345"]),
        (minimal(extra="sensor_handle = true"), ["[tracker] sensor_handle", "True"]),
        (minimal().replace('"/dev/ttyUSB0"', "3"), ["[tracker] port", "a string"]),
        (minimal(extra='mode = "fast"'), ["[tracker] mode", "'fast'"]),
        (minimal(extra='rom_files = ["none.rom"]'), ["[tracker] rom_files", "none.rom"]),
        (minimal() + "fps = true\n", ["[camera] fps", "a number"]),
        (minimal() + "size = [768]\n", ["[camera] size"]),
        (minimal() + 'layout = "diagonal"\n', ["[camera] layout", "'diagonal'"]),
        (minimal() + 'format = "H264"\n', ["[camera] format", "'H264'"]),
        (minimal() + '[sync]\ntime_offset_ms = "later"\n', ["[sync] time_offset_ms"]),
        ('[camera]\ndevices = ["/dev/video0"]\n', ["[tracker] table is missing"]),
        ('[tracker]\nport = "x"\n[camera]\n', ["[camera] devices", "missing (required)"]),
        ('[tracker]\n[camera]\ndevices = ["a"]\n', ["[tracker] port", "missing (required)"]),
        (minimal().replace(f'["{DEVICE}"]', '["a", "b", "c"]'), ["[camera] devices"]),
        ("[tracker\n", ["not valid TOML"]),
    ],
)
def test_a_bad_file_is_refused_naming_the_file_and_the_key(tmp_path, text, words):
    path = write(tmp_path, text)
    with pytest.raises(RigFileError) as caught:
        load_rig_config(path)
    message = str(caught.value)
    assert message.startswith(f"{path}:"), message
    for word in words:
        assert word in message, message


def test_a_missing_file_is_an_error_naming_it(tmp_path):
    with pytest.raises(RigFileError, match=r"nowhere\.toml: rig config file not found"):
        load_rig_config(tmp_path / "nowhere.toml")


def test_the_cli_reports_a_bad_rig_file_and_fails(tmp_path, capsys):
    path = write(tmp_path, minimal(extra="bogus = 1"))
    argv = ["record", "--config", str(path), "--calib", str(tmp_path / "calib"),
            "--out", str(tmp_path / "s")]  # fmt: skip
    args = build_parser().parse_args(argv)
    assert run_record(args, syscalls=FakeV4L2()) == 1
    err = capsys.readouterr().err
    assert str(path) in err and "'bogus'" in err
    assert not (tmp_path / "s").exists()


# --------------------------------------------------------------------------------- end to end


def sbs_frame(n: int, width: int, height: int) -> np.ndarray:
    left = image(n, height)
    return np.concatenate([left, np.roll(left, 3, axis=1)], axis=1)[:, :width]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("record-config")
    calibration = write_rig_truth(root / "calib", SimulatedRig().truth)
    camera = FakeCamera(DEVICE, formats=(FakeFormat("MJPG", ((768, 384),), (25,)),),
                        frame_source=sbs_frame)  # fmt: skip
    kernel = FakeV4L2([camera], realtime=True)
    with SimulatedAurora() as aurora:
        rig_file = write(root, minimal(aurora.path, 'sensor_handle = "first"')
                         + "[sync]\nmax_wait_ms = 150\n")  # fmt: skip
        argv = ["record", "--config", str(rig_file), "--calib", str(calibration), "--out",
                str(root / "session"), "--seconds", str(SECONDS), "--no-fsync"]  # fmt: skip
        args = build_parser().parse_args(argv)
        rc = run_record(args, syscalls=kernel)
    return root / "session", rc, rig_file


@pytest.mark.slow
def test_record_config_records_frames_and_samples_and_passes_the_check(recorded):
    path, rc, _ = recorded
    assert rc == 0
    session = Session(path)
    manifest = session.manifest
    assert manifest.state == "complete"
    # The fake camera runs in real time: a loaded machine records fewer of its frames, but
    # every frame it sent is recorded or counted as dropped (its sequence numbers say so).
    expected = SECONDS * 25
    frames = session.frames
    assert 10 <= manifest.counts.frames <= 1.2 * expected
    gaps = [b.sequence - a.sequence - 1 for a, b in itertools.pairwise(frames)]
    assert [f.dropped_before for f in frames[1:]] == gaps
    assert manifest.counts.dropped_frames == sum(f.dropped_before for f in frames)
    assert manifest.counts.tracker_samples >= SECONDS * 30  # ~40 Hz tracker
    refused = manifest.refused_poses or {}
    assert manifest.counts.poses + sum(refused.values()) == manifest.counts.frames
    assert manifest.counts.poses >= 0.8 * manifest.counts.frames, refused
    report = check_session(path)
    assert report.ok, report.problems


@pytest.mark.slow
def test_a_real_rig_session_has_no_gt_folder(recorded):
    path, rc, _ = recorded
    manifest = Session(path).manifest
    assert rc == 0 and manifest.state == "complete" and manifest.gt is None
    assert not (path / "gt").exists() and "gt/poses.tum" not in manifest.files


@pytest.mark.slow
def test_the_session_keeps_the_effective_rig_config(recorded):
    path, _, rig_file = recorded
    manifest = Session(path).manifest
    saved = manifest.devices["rig_config"]
    assert saved == load_rig_config(rig_file).as_dict()
    assert saved["camera"]["fps"] == 25.0 and saved["sync"]["max_wait_ms"] == 150.0  # defaults
    assert manifest.devices["camera"]["source"] == "hw.endoscope.v4l2"
    sync = manifest.settings["sync"]
    assert sync["max_wait_ns"] == 150_000_000
    assert sync["offset_from"].endswith("time_offset.yaml")
