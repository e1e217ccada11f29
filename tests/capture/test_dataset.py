"""check names damaged files; readers refuse garbage; the training reader matches the truth."""

from __future__ import annotations

import contextlib
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from arthromap.cli import build_parser
from capture import layout
from capture.check import check_session, repair_session
from capture.dataset import Session, StereoPairDataset, export_tum, session_info, split_by_session
from capture.manifest import parse_manifest, read_manifest, write_manifest
from capture.plot import plot_session
from capture.session_errors import SessionFormatError, SessionUsageError
from tests.capture.support import T_world_cam, T_world_cam_true, calibration, record

N = 24


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("sessions")
    calib = calibration(root / "calib")
    record(root / "s", N, gt=True, calib=calib).close()
    return root / "s"


@pytest.fixture
def session(recorded, tmp_path):
    copy = tmp_path / "s"
    shutil.copytree(recorded, copy)
    return copy


@pytest.mark.parametrize("damage", ["corrupt", "truncate", "delete"])
def test_check_names_a_damaged_image(session, damage):
    target = session / "right" / "000007.png"
    data = target.read_bytes()
    if damage == "corrupt":
        target.write_bytes(data[:200] + bytes([data[200] ^ 0xFF]) + data[201:])
    elif damage == "truncate":
        target.write_bytes(data[: len(data) // 2])
    else:
        target.unlink()
    report = check_session(session)
    assert not report.ok
    assert any(str(target) in p for p in report.problems), report.problems


@pytest.mark.parametrize("name", ["tracker.csv", "sync.csv", "poses.tum", "frames.csv"])
def test_check_names_a_damaged_index_file(session, name):
    path = session / name
    data = path.read_bytes()
    path.write_bytes(data[:-40] + b"\n")
    report = check_session(session)
    assert not report.ok and any(name in p for p in report.problems), report.problems


def test_check_names_a_damaged_calibration_file_and_manifest(session):
    (session / "calibration" / "handeye.yaml").write_text("%YAML:1.0\n")
    (session / "session.json").write_text("{not json")
    problems = check_session(session).problems
    assert any("session.json" in p for p in problems)
    manifest_ok = check_session(session)  # the manifest is unreadable: calibration not listed
    assert not manifest_ok.ok


def test_check_names_a_damaged_calibration_file(session):
    (session / "calibration" / "handeye.yaml").write_text("%YAML:1.0\n")
    assert any("handeye.yaml" in p for p in check_session(session).problems)


def test_repair_cuts_torn_lines_and_indexes_frames_without_rows(session):
    manifest = (session / "session.json").read_text()
    (session / "session.json").write_text(manifest.replace('"complete"', '"recording"'))
    frames = (session / "frames.csv").read_text().splitlines(keepends=True)
    sync = (session / "sync.csv").read_text().splitlines(keepends=True)
    (session / "frames.csv").write_text("".join(frames[:-5]) + frames[-5][:7])  # torn
    (session / "sync.csv").write_text("".join(sync[:-6]))
    assert len(layout.read_frames_csv(session)) == N - 5
    report = repair_session(session)
    assert report.frames_indexed == 5 and "frames.csv" in report.torn_lines_removed
    assert len(layout.read_frames_csv(session)) == N
    result = check_session(session)
    assert result.ok, result.problems


@given(st.text(max_size=300))
@settings(max_examples=200, deadline=None)
def test_the_manifest_reader_takes_garbage_without_crashing(text):
    with contextlib.suppress(SessionFormatError):
        parse_manifest(text)


@given(st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
                    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c,
                                                                         max_size=4),
                    max_leaves=20))  # fmt: skip
@settings(max_examples=200, deadline=None)
def test_the_manifest_reader_takes_any_json_without_crashing(value):
    import json

    with contextlib.suppress(SessionFormatError):
        parse_manifest(json.dumps(value))


def test_a_real_manifest_with_one_wrong_field_is_named(recorded):
    text = (recorded / "session.json").read_text()
    with pytest.raises(SessionFormatError, match=r"counts\.frames"):
        parse_manifest(text.replace(f'"frames": {N}', '"frames": -1'))
    with pytest.raises(SessionFormatError, match="leaves the session"):
        parse_manifest(text.replace('"tracker.csv"', '"../tracker.csv"'))


@given(st.binary(max_size=400))
@settings(max_examples=150, deadline=None)
def test_index_readers_take_garbage_without_crashing(tmp_path_factory, data):
    folder = tmp_path_factory.mktemp("g")
    (folder / layout.GT_DIR).mkdir(exist_ok=True)
    for name in (layout.SYNC_CSV, layout.TRACKER_CSV, layout.CHECKSUMS_CSV, layout.FRAMES_CSV,
                 layout.GT_POSES_TUM):  # fmt: skip
        for prefix in (b"", {layout.SYNC_CSV: b",".join(c.encode() for c in layout.SYNC_COLUMNS),
                             layout.TRACKER_CSV: b",".join(c.encode()
                                                           for c in layout.TRACKER_COLUMNS),
                             layout.CHECKSUMS_CSV: b"path,bytes,sha256",
                             layout.FRAMES_CSV: b"index,t_ns,t_device_ns,sequence,dropped_before",
                             layout.GT_POSES_TUM: b"1.000000000 0 0 0 0 0 0 1",
                             }[name] + b"\n"):  # fmt: skip
            (folder / name).write_bytes(prefix + data)
            try:
                layout.read_sync_csv(folder)
                layout.read_tracker_csv(folder)
                layout.read_checksums(folder)
                layout.read_frames_csv(folder)
            except SessionFormatError:
                pass
            try:
                layout.read_tum(folder / layout.GT_POSES_TUM)
                layout.match_gt_poses(folder, [layout.SyncRow(0, 10**9, "OK", np.eye(4))])
            except SessionFormatError:
                pass


def test_png_text_survives_and_garbage_is_none():
    import cv2

    _ok, png = cv2.imencode(".png", np.zeros((4, 4, 3), np.uint8))
    tagged = layout.png_with_text(png.tobytes(), '{"index": 3}')
    assert layout.png_text(tagged) == '{"index": 3}'
    assert cv2.imdecode(np.frombuffer(tagged, np.uint8), cv2.IMREAD_UNCHANGED) is not None
    assert layout.png_text(tagged[:-30]) is None and layout.png_text(b"junk") is None


def test_samples_carry_the_true_relative_motion_and_gt(recorded, tmp_path):
    dataset = StereoPairDataset([recorded], with_gt=True, motion_frame="cam",
                                cache_dir=tmp_path / "cache")  # fmt: skip
    # frames 3, 10, 17 have no pose: pairs touching them are left out
    assert len(dataset) == N - 1 - 6
    for i in (0, 5, len(dataset) - 1):
        s = dataset[i]
        assert s.left_t.shape == (256, 256, 3) and s.right_t.shape == (256, 256, 3)
        truth = np.linalg.inv(T_world_cam(s.index_t)) @ T_world_cam(s.index_t1)
        assert np.allclose(s.T_t_t1, truth, atol=1e-5)
        assert np.allclose(s.euler_xyz, Rotation.from_matrix(truth[:3, :3]).as_euler("xyz"))
        assert s.depth_mm.shape == (256, 256)
        centre = s.depth_mm[128, 128]
        assert abs(centre - (20.0 + s.index_t)) < 0.01  # identity rectification here
        assert s.labels[128, 128] == s.index_t % 5
        assert abs(s.baseline_mm - 1.52) < 1e-6
    cached = list((tmp_path / "cache").rglob("*.npy"))
    assert cached
    again = StereoPairDataset([recorded], cache_dir=tmp_path / "cache")[0]
    assert np.array_equal(again.left_t, dataset[0].left_t)


def test_rect_frame_motion_is_the_conjugate(recorded):
    cam = StereoPairDataset([recorded], motion_frame="cam")
    rect = StereoPairDataset([recorded], motion_frame="rect")
    R = np.eye(4)
    R[:3, :3] = rect.rectifier(0).R1
    assert np.allclose(rect[2].T_t_t1, R @ cam[2].T_t_t1 @ R.T)


def test_stride_and_time_blocks_never_leak(recorded):
    dataset = StereoPairDataset([recorded], stride=2)
    assert all(b - a == 2 for _, a, b in dataset.pairs)
    train, val = dataset.split_by_time(block_s=0.2, val_every=2)
    assert len(train) and len(val)
    t = dataset.sessions[0].t_ns
    blocks = lambda d: {int((t[a] - t[0]) // 2e8) for _, a, _ in d.pairs}  # noqa: E731
    assert not blocks(train) & blocks(val)
    assert split_by_session(["a/x", "b/y"], ["y"]) == ([Path("a/x")], [Path("b/y")])


def test_info_plot_and_tum_export(recorded, tmp_path):
    info = session_info(recorded)
    assert info["frames"] == N and info["dropped_frames"] == 2
    assert abs(info["pose_coverage"] - (N - 3) / N) < 1e-9
    assert info["motion"]["step_mm"]["max"] > 0
    plot = plot_session(Session(recorded), tmp_path / "info.png")
    assert plot.stat().st_size > 10_000
    assert export_tum(recorded, tmp_path / "x.tum") == N - 3
    first = (tmp_path / "x.tum").read_text().splitlines()[0].split()
    assert np.allclose([float(v) for v in first[1:4]], T_world_cam(0)[:3, 3], atol=1e-6)


@given(
    st.integers(1, 9),
    st.integers(1, 9),
    st.sampled_from([1, 3]),
    st.integers(0, 2**32 - 1),
    st.sampled_from(sorted(layout.PNG_STRATEGIES)),
)
@settings(max_examples=60, deadline=None)
def test_our_png_encoder_is_lossless_as_opencv_reads_it(h, w, channels, seed, strategy):
    import cv2

    shape = (h, w) if channels == 1 else (h, w, 3)
    image = np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)
    png = layout.encode_png(image, 1, "x", strategy)
    assert np.array_equal(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED), image)
    assert layout.png_text(png) == "x"


# ------------------------------------------------------------------------ true poses (gt/)


def tum_stamps(path: Path) -> list[str]:
    return [line.split()[0] for line in path.read_text().splitlines() if not line.startswith("#")]


def make_old(session: Path) -> None:
    """What a session recorded before the true poses were kept looks like: no gt/poses.tum."""
    (session / layout.GT_POSES_TUM).unlink()
    manifest = read_manifest(session)
    gt = {k: v for k, v in manifest.gt.items() if k not in ("poses", "pose_frames")}
    files = {k: v for k, v in manifest.files.items() if k != layout.GT_POSES_TUM}
    write_manifest(session, manifest.with_(gt=gt, files=files))


def test_the_session_reads_the_true_pose_of_every_frame(recorded):
    session = Session(recorded)
    assert session.has_pose_gt.dtype == bool and session.has_pose_gt.all()  # refused ones too
    assert session.T_world_cam_gt.shape == (N, 4, 4) and session.T_world_cam_gt.dtype == np.float64
    for row, f in enumerate(session.frames):
        np.testing.assert_allclose(session.T_world_cam_gt[row], T_world_cam_true(f.index),
                                   atol=1e-6)  # fmt: skip
    assert not session.has_pose.all()  # the tracker refused some of them
    manifest = session.manifest
    assert manifest.gt["poses"] is True and manifest.gt["pose_frames"] == N
    by_index = layout.read_gt_poses(recorded)
    assert sorted(by_index) == [f.index for f in session.frames]
    assert tum_stamps(recorded / layout.GT_POSES_TUM)[:3] == tum_stamps(recorded / "poses.tum")[:3]


def test_samples_carry_the_true_relative_motion(recorded):
    # (identity rectification here: the rect frame is tested on the simulated rig's calibration)
    dataset = StereoPairDataset([recorded], with_gt=True, motion_frame="cam")
    for i in (0, 7, len(dataset) - 1):
        s = dataset[i]
        truth = np.linalg.inv(T_world_cam_true(s.index_t)) @ T_world_cam_true(s.index_t1)
        np.testing.assert_allclose(s.T_t_t1_gt, truth, atol=1e-6)
        tracked = np.linalg.inv(T_world_cam(s.index_t)) @ T_world_cam(s.index_t1)
        np.testing.assert_allclose(s.T_t_t1, tracked, atol=1e-5)
        assert np.linalg.norm(s.T_t_t1_gt[:3, 3] - s.T_t_t1[:3, 3]) > 0.01  # not the tracker's
    assert StereoPairDataset([recorded], with_gt=False)[0].T_t_t1_gt is None


def test_a_session_without_true_poses_still_loads_and_checks(session):
    make_old(session)
    loaded = Session(session)
    assert len(loaded) == N and not loaded.has_pose_gt.any()
    assert np.isnan(loaded.T_world_cam_gt).all() and loaded.has_pose.sum() == N - 3
    sample = StereoPairDataset([loaded], with_gt=True)[0]
    assert sample.T_t_t1_gt is None and sample.depth_mm is not None
    report = check_session(session)
    assert report.ok, report.problems
    with pytest.raises(SessionUsageError, match=r"gt/poses\.tum"):
        export_tum(loaded, session.parent / "gt.tum", gt=True)
    assert not (session.parent / "gt.tum").exists()


def _flip_a_digit(text: str) -> str:
    def change(line: str) -> str:
        fields = line.split(" ")
        digit = fields[2][-2]
        fields[2] = fields[2][:-2] + ("1" if digit != "1" else "2") + fields[2][-1]
        return " ".join(fields)

    return _on_row(text, change)


def _on_row(text: str, change: Callable[[str], str], row: int = 5) -> str:
    lines = text.splitlines(keepends=True)
    lines[row] = change(lines[row])
    return "".join(lines)


def _swap_rows(text: str) -> str:
    lines = text.splitlines(keepends=True)
    lines[4], lines[5] = lines[5], lines[4]
    return "".join(lines)


GT_DAMAGE = {
    "a digit": _flip_a_digit,  # still well formed: the manifest's digest catches it
    "cut mid-line": lambda text: text[: len(text) // 2] + "\n",
    "a row lost": lambda text: "".join(text.splitlines(keepends=True)[:-1]),
    "rows swapped": _swap_rows,
    "a stamp off by 1 ns": lambda text: text.replace("000 ", "001 ", 1),
    "not a number": lambda text: _on_row(text, lambda line: line.replace(" ", " x", 1)),
}


@pytest.mark.parametrize("damage", sorted(GT_DAMAGE))
def test_check_names_a_damaged_gt_poses_file(session, damage):
    path = session / layout.GT_POSES_TUM
    text = path.read_text()
    damaged = GT_DAMAGE[damage](text)
    assert damaged != text
    path.write_text(damaged)
    report = check_session(session)
    assert not report.ok and any(layout.GT_POSES_TUM in p for p in report.problems), report.problems
    if damage not in ("a digit", "a row lost"):  # seen without the manifest's digests too
        _as_killed(session)
        report = check_session(session)
        assert any(layout.GT_POSES_TUM in p for p in report.problems), report.problems


def test_check_names_a_missing_gt_poses_file(session):
    (session / layout.GT_POSES_TUM).unlink()
    problems = check_session(session).problems
    assert any(layout.GT_POSES_TUM in p and "missing" in p for p in problems), problems


def _as_killed(session: Path) -> None:
    """As if the recorder had been killed: state recording, no digests of the index files."""
    manifest = read_manifest(session)
    write_manifest(session, manifest.with_(state="recording", files={}))


def test_a_torn_gt_row_and_rows_of_unindexed_frames_are_tolerated_then_repaired(session):
    _as_killed(session)
    path = session / layout.GT_POSES_TUM
    intact = path.read_text()
    for name in ("frames.csv", "sync.csv", "poses.tum"):  # the last 2 frames: not indexed
        lines = (session / name).read_text().splitlines(keepends=True)
        (session / name).write_text("".join(lines[:-2]))
    path.write_text(intact + intact.splitlines(keepends=True)[-1][:25])  # a torn row
    loaded = Session(session)
    assert len(loaded) == N - 2 and loaded.has_pose_gt.all()
    report = check_session(session)
    assert report.ok, report.problems
    assert any(layout.GT_POSES_TUM in n and "2 rows" in n for n in report.notes), report.notes
    repaired = repair_session(session)
    assert layout.GT_POSES_TUM in repaired.torn_lines_removed and repaired.frames_indexed == 2
    assert path.read_text() == intact
    result = check_session(session)
    assert result.ok, result.problems
    assert Session(session).has_pose_gt.sum() == N


def test_repair_gives_the_frames_it_indexes_their_true_poses(session):
    _as_killed(session)
    path = session / layout.GT_POSES_TUM
    intact = path.read_text()
    cuts = (("frames.csv", -4), ("sync.csv", -5), ("poses.tum", -5), (layout.GT_POSES_TUM, -6))
    for name, keep in cuts:
        lines = (session / name).read_text().splitlines(keepends=True)
        (session / name).write_text("".join(lines[:keep]))
    assert Session(session).has_pose_gt.sum() == N - 6
    report = repair_session(session)
    assert report.frames_indexed == 4 and report.gt_poses_added == 6
    assert path.read_text() == intact  # the same rows, from the true pose each PNG carries
    loaded = Session(session)
    assert loaded.has_pose_gt.all() and loaded.manifest.gt["pose_frames"] == N
    result = check_session(session)
    assert result.ok, result.problems


def test_export_tum_of_the_truth_shares_the_stamps_and_never_overwrites(recorded, tmp_path):
    tracked, true = tmp_path / "tracked.tum", tmp_path / "true.tum"
    assert export_tum(recorded, tracked) == N - 3
    assert export_tum(recorded, true, gt=True) == N
    assert set(tum_stamps(tracked)) < set(tum_stamps(true))  # evo pairs them exactly
    first = np.array(true.read_text().split()[1:4], float)
    np.testing.assert_allclose(first, T_world_cam_true(0)[:3, 3], atol=1e-6)
    before = true.read_text()
    with pytest.raises(SessionUsageError, match="--force"):
        export_tum(recorded, true)
    assert true.read_text() == before
    assert export_tum(recorded, true, force=True) == N - 3
    with pytest.raises(SessionUsageError, match="never replaced"):
        export_tum(recorded, recorded / "poses.tum", force=True)


def test_the_export_cli_refuses_without_truth_or_force_in_one_line(session, tmp_path, capsys):
    out = tmp_path / "out.tum"
    run = lambda *argv: build_parser().parse_args(["dataset", "export-tum", *argv])  # noqa: E731
    args = run(str(session), str(out), "--gt")
    assert args.handler(args) == 0 and out.exists()
    capsys.readouterr()
    args = run(str(session), str(out), "--gt")
    assert args.handler(args) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(out) in err[0] and "--force" in err[0]
    make_old(session)
    args = run(str(session), str(tmp_path / "new.tum"), "--gt", "--force")
    assert args.handler(args) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and layout.GT_POSES_TUM in err[0]
    assert not (tmp_path / "new.tum").exists()
