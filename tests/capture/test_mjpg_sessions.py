"""An MJPG camera's frames kept as it sent them: two MJPG devices give each eye's JPEG beside
the decoded image, the recorder stores those bytes (``.jpg``, the frame row in a COM segment),
and the check, repair, replay and the dataset reader read them."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from capture import layout
from capture.check import check_session, repair_session
from capture.dataset import StereoPairDataset
from capture.replay import ReplaySource
from capture.session import RecorderConfig, SessionRecorder
from capture.session_errors import SessionFormatError, SessionUsageError
from hw.endoscope.fake_v4l2 import FakeCamera, FakeFormat, FakeV4L2
from hw.endoscope.v4l2 import CaptureFormat, V4L2StereoSource
from tests.capture.support import T_SENSOR_CAM, T_world_cam
from tests.capture.support import frame as png_frame

N = 8


def textured(n: int, width: int, height: int) -> np.ndarray:
    """A textured scene that moves with n (JPEG of it is far from trivial)."""
    yy, xx = np.mgrid[0:height, 0:width]
    grey = 128 + 60 * np.sin(xx / 7.0 + n * 0.4) * np.cos(yy / 11.0) + 20 * np.sin(xx * yy / 900)
    image = np.repeat(grey[..., None], 3, axis=2)
    image[..., 2] += 25  # a reddish tint, as inside a knee
    return np.clip(image, 0, 255).astype(np.uint8)


def camera(path: str, fourcc: str = "MJPG", size: tuple[int, int] = (384, 384)) -> FakeCamera:
    return FakeCamera(path, formats=(FakeFormat(fourcc, (size,), (25,)),), frame_source=textured)


def read_frames(fourcc: str = "MJPG", n: int = N) -> list:
    kernel = FakeV4L2([camera("/dev/video0", fourcc), camera("/dev/video2", fourcc)])
    fmt = CaptureFormat(fourcc, 384, 384)
    with V4L2StereoSource("/dev/video0", "/dev/video2", fmt=fmt, syscalls=kernel,
                          queue_size=32) as source:  # fmt: skip
        return [source.read(5.0) for _ in range(n)]


@pytest.fixture(scope="module")
def mjpg_frames() -> list:
    return read_frames()


def record_frames(path, frames) -> None:
    with SessionRecorder(path, T_SENSOR_CAM, config=RecorderConfig(durable=False)) as rec:
        for i, f in enumerate(frames):
            rec.add_frame(f, f.t_ns, T_world_cam(i) @ np.linalg.inv(T_SENSOR_CAM))


def decoded(data: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)


def test_two_mjpg_devices_give_each_eyes_jpeg_beside_the_image_it_decodes_to(mjpg_frames):
    for f in mjpg_frames:
        assert f.encoded is not None
        for image, jpeg in zip((f.left, f.right), f.encoded, strict=True):
            assert jpeg[:2] == b"\xff\xd8" and len(jpeg) < image.nbytes / 3
            np.testing.assert_array_equal(decoded(jpeg), image)
    # YUYV is raw pixels: nothing to keep but the image
    assert all(f.encoded is None for f in read_frames("YUYV", 2))


def read_packed(packing: str, n: int = N) -> list:
    size = (768, 384) if packing == "side-by-side" else (384, 768)
    kernel = FakeV4L2([camera("/dev/video0", size=size)])
    with V4L2StereoSource("/dev/video0", fmt=CaptureFormat("MJPG", *size), layout=packing,
                          syscalls=kernel, queue_size=32) as source:  # fmt: skip
        return [source.read(5.0) for _ in range(n)]


@pytest.mark.parametrize("packing", ["side-by-side", "top-bottom"])
def test_one_mjpg_device_holding_both_eyes_is_kept_as_one_jpeg_and_read_as_two_eyes(
    tmp_path, packing
):
    frames = read_packed(packing)
    for f in frames:
        assert len(f.encoded) == 1 and f.layout == packing and f.left.shape == (384, 384, 3)
        whole = decoded(f.encoded[0])
        halves = (whole[:, :384], whole[:, 384:]) if packing == "side-by-side" else (
            whole[:384], whole[384:])  # fmt: skip
        np.testing.assert_array_equal(halves[0], f.left)
        np.testing.assert_array_equal(halves[1], f.right)
    session = tmp_path / "s"
    record_frames(session, frames)
    stored = (session / layout.frame_relpath(layout.PACKED_DIR, 5, ".jpg")).read_bytes()
    assert stored == layout.jpeg_with_text(frames[5].encoded[0], layout.frame_text(stored))
    assert not any((session / "left").iterdir()) and not any((session / "right").iterdir())
    report = check_session(session)
    assert report.ok and report.frames == N, report.problems
    with ReplaySource(session, realtime=False, queue_size=100) as source:
        replayed = list(source)
    for r, f in zip(replayed, frames, strict=True):
        np.testing.assert_array_equal(r.left, f.left)
        np.testing.assert_array_equal(r.right, f.right)
    np.testing.assert_array_equal(layout.read_frame_image(session, "right", 2), frames[2].right)
    # a crash before the last rows: repair indexes the packed frames from their own rows
    (session / "session.json").write_text(
        (session / "session.json").read_text().replace('"complete"', '"recording"')
    )
    for name, cut in (("frames.csv", 2), ("sync.csv", 3)):
        rows = (session / name).read_text().splitlines(keepends=True)
        (session / name).write_text("".join(rows[:-cut]))
    assert repair_session(session).frames_indexed == 2
    assert check_session(session).ok


def test_a_packed_jpeg_whose_row_names_no_layout_is_an_error_naming_the_file(tmp_path):
    frames = read_packed("side-by-side", 2)
    session = tmp_path / "s"
    record_frames(session, frames)
    path = session / layout.frame_relpath(layout.PACKED_DIR, 1, ".jpg")
    path.write_bytes(layout.jpeg_with_text(frames[1].encoded[0], '{"index":1}'))
    with pytest.raises(SessionFormatError, match=rf"{path}: .*no stereo layout"):
        layout.read_frame_image(session, "left", 1)
    assert any("no stereo layout" in p for p in check_session(session).problems)


def test_the_recorder_keeps_the_bytes_the_camera_sent_and_every_reader_reads_them(
    tmp_path, mjpg_frames
):
    session = tmp_path / "s"
    record_frames(session, mjpg_frames)
    for i, f in enumerate(mjpg_frames):
        for eye, jpeg in zip(layout.EYES, f.encoded, strict=True):
            assert not (session / layout.frame_relpath(eye, i)).exists()  # no PNG beside it
            stored = (session / layout.frame_relpath(eye, i, ".jpg")).read_bytes()
            text = layout.frame_text(stored)
            assert stored == layout.jpeg_with_text(jpeg, text)  # the camera's bytes, + our row
            assert f'"index":{i},' in text and f'"sequence":{f.sequence},' in text
            np.testing.assert_array_equal(layout.read_frame_image(session, eye, i),
                                          f.left if eye == "left" else f.right)  # fmt: skip
    report = check_session(session)
    assert report.ok and report.frames == N, report.problems
    with ReplaySource(session, realtime=False, queue_size=100) as source:
        replayed = list(source)
    assert [r.sequence for r in replayed] == [f.sequence for f in mjpg_frames]
    for r, f in zip(replayed, mjpg_frames, strict=True):
        np.testing.assert_array_equal(r.left, f.left)
        np.testing.assert_array_equal(r.right, f.right)
    dataset = StereoPairDataset([session], stride=1)
    np.testing.assert_array_equal(dataset.sessions[0].image(3, "right"), mjpg_frames[3].right)


def test_check_names_a_damaged_jpeg_and_an_orphan_one(tmp_path, mjpg_frames):
    session = tmp_path / "s"
    record_frames(session, mjpg_frames)
    damaged = session / layout.frame_relpath("right", 2, ".jpg")
    data = bytearray(damaged.read_bytes())
    data[len(data) // 2] ^= 0xFF
    damaged.write_bytes(bytes(data))
    (session / "left" / "000099.jpg").write_bytes(b"\xff\xd8")
    report = check_session(session)
    assert any(str(damaged) in p and "sha256" in p for p in report.problems), report.problems
    assert any("not indexed" in n and "000099.jpg" in n for n in report.notes), report.notes


def test_repair_indexes_jpeg_frames_from_the_row_each_carries(tmp_path, mjpg_frames):
    session = tmp_path / "s"
    record_frames(session, mjpg_frames)
    manifest = (session / "session.json").read_text()
    (session / "session.json").write_text(manifest.replace('"complete"', '"recording"'))
    frames = (session / "frames.csv").read_text().splitlines(keepends=True)
    sync = (session / "sync.csv").read_text().splitlines(keepends=True)
    (session / "frames.csv").write_text("".join(frames[:-3]))
    (session / "sync.csv").write_text("".join(sync[:-4]))
    report = repair_session(session)
    assert report.frames_indexed == 3 and report.sync_rows_added == 4
    assert [r.sequence for r in layout.read_frames_csv(session)] == [
        f.sequence for f in mjpg_frames
    ]
    result = check_session(session)
    assert result.ok, result.problems


def test_a_session_may_hold_png_frames_and_jpeg_frames(tmp_path, mjpg_frames):
    session = tmp_path / "s"
    with SessionRecorder(session, T_SENSOR_CAM, config=RecorderConfig(durable=False)) as rec:
        rec.add_frame(mjpg_frames[0], mjpg_frames[0].t_ns, np.eye(4))
        rec.add_frame(png_frame(1), mjpg_frames[1].t_ns, np.eye(4))
    assert (session / "left" / "000000.jpg").is_file()
    assert (session / "left" / "000001.png").is_file()
    assert check_session(session).ok
    np.testing.assert_array_equal(layout.read_frame_image(session, "left", 1), png_frame(1).left)


def test_encoded_bytes_that_are_not_two_jpegs_are_refused_naming_the_field(tmp_path, mjpg_frames):
    import dataclasses

    with SessionRecorder(tmp_path / "s", T_SENSOR_CAM,
                         config=RecorderConfig(durable=False)) as rec:  # fmt: skip
        for bad in ((b"\x89PNG", mjpg_frames[0].encoded[1]), (b"\xff\xd8",) * 3):
            f = dataclasses.replace(mjpg_frames[0], encoded=bad)
            with pytest.raises(SessionUsageError, match=r"frame\.encoded"):
                rec.add_frame(f, f.t_ns, np.eye(4))
        packed = dataclasses.replace(mjpg_frames[0], encoded=mjpg_frames[0].encoded[:1])
        with pytest.raises(SessionUsageError, match=r"frame\.layout .* got None"):
            rec.add_frame(packed, packed.t_ns, np.eye(4))


def test_the_frame_row_in_a_jpeg_survives_and_garbage_reads_as_none(mjpg_frames):
    jpeg = mjpg_frames[0].encoded[0]
    tagged = layout.jpeg_with_text(jpeg, '{"index": 3}')
    assert layout.frame_text(tagged) == '{"index": 3}' and layout.jpeg_text(jpeg) is None
    np.testing.assert_array_equal(decoded(tagged), decoded(jpeg))
    assert layout.frame_text(tagged[:30]) is None and layout.frame_text(b"\xff\xd8junk") is None
    with pytest.raises(ValueError, match="SOI"):
        layout.jpeg_with_text(b"\x89PNG", "x")
