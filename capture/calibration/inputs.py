"""Calibration inputs: folders of image pairs, their frame times, and tracker logs.

A folder holds pairs either flat (``left_007.png`` beside ``right_007.png``: the text after
``left``/``right`` pairs them) or as a recorded session (``left/000007.png``, ``right/...``).
PNG and JPEG are read. For hand-eye, ``frames.csv`` in the folder gives each pair's host time:
in a flat folder, a ``t_ns`` column and either ``name`` (the pair's key, e.g. ``_007``) or
``index`` (the number in the file name); in a recorded session, the session's own frames.csv
(`capture.layout`, its owner, reads it). The tracker log is the CSV that ``arthromap tracker
--csv`` writes (a session's tracker.csv is one too), read by `capture.layout.read_tracker_log`.
"""

from __future__ import annotations

import csv
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from capture import layout
from capture.calibration.detect import Detection, Detector, Rejection, ViewFilter
from capture.errors import CalibrationError
from capture.session_errors import SessionFormatError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
FRAME_TIMES_CSV = "frames.csv"  # of an image folder: name,t_ns (or index,t_ns)
_JPEG_START, _JPEG_END = b"\xff\xd8", b"\xff\xd9"  # SOI, EOI (some encoders pad with zeros)
_PNG_START, _PNG_END = b"\x89PNG\r\n\x1a\n", b"IEND\xae\x42\x60\x82"  # signature, IEND + CRC


@dataclass(frozen=True)
class ImagePair:
    """One stereo pair: `name` (its key), `left`/`right` uint8 BGR, `t_ns` host time if known."""

    name: str
    left: np.ndarray
    right: np.ndarray
    t_ns: int | None = None


@dataclass(frozen=True)
class StereoView:
    name: str
    left: Detection | Rejection
    right: Detection | Rejection

    @property
    def usable(self) -> bool:
        return isinstance(self.left, Detection) and isinstance(self.right, Detection)

    @property
    def reason(self) -> str | None:
        """Why the pair is not usable (None if it is)."""
        reasons = [
            f"{eye}: {d.reason}"
            for eye, d in (("left", self.left), ("right", self.right))
            if isinstance(d, Rejection)
        ]
        return "; ".join(reasons) or None


def _key(path: Path, prefix: str) -> str:
    return path.stem[len(prefix) :] if path.stem.lower().startswith(prefix) else path.stem


def _images(folder: Path, prefix: str) -> dict[str, Path]:
    return {
        _key(p, prefix): p
        for p in sorted(folder.iterdir())
        if p.suffix.lower() in IMAGE_SUFFIXES and p.stem.lower().startswith(prefix)
    }


def find_image_pairs(folder: str | Path) -> list[tuple[str, Path, Path]]:
    """(key, left path, right path) of every pair in `folder`, sorted by key."""
    folder = Path(folder)
    if not folder.is_dir():
        raise CalibrationError(f"{folder}: not a folder of image pairs")
    if (folder / "left").is_dir() and (folder / "right").is_dir():
        lefts, rights = _images(folder / "left", ""), _images(folder / "right", "")
    else:
        lefts, rights = _images(folder, "left"), _images(folder, "right")
    if not lefts and not rights:
        raise CalibrationError(
            f"{folder}: no images named left*.png|jpg / right*.png|jpg (or left/ and right/ "
            "folders of them)"
        )
    unpaired = sorted(set(lefts) ^ set(rights))
    if unpaired:
        key = unpaired[0]
        path = lefts.get(key) or rights.get(key)
        raise CalibrationError(
            f"{path}: has no partner image ({len(unpaired)} unpaired in {folder}); every left "
            "image needs a right one with the same name after 'left'/'right'"
        )
    return [(key, lefts[key], rights[key]) for key in sorted(lefts)]


def read_image(path: Path) -> np.ndarray:
    """The image at `path` (uint8 BGR), decoded whole: a file that does not end where its
    format says an image ends (a JPEG without its end-of-image marker, a PNG without IEND) is
    refused by name before the decoder sees it, rather than decoded as what was left of it."""
    try:
        data = path.read_bytes()
    except OSError as error:
        raise CalibrationError(f"{path}: cannot read ({error.strerror})") from error
    if data.startswith(_JPEG_START) and not data.rstrip(b"\0").endswith(_JPEG_END):
        raise CalibrationError(f"{path}: truncated JPEG (no end-of-image marker)")
    if data.startswith(_PNG_START) and not data.endswith(_PNG_END):
        raise CalibrationError(f"{path}: truncated PNG (no IEND chunk at the end)")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise CalibrationError(f"{path}: unreadable image (not a PNG/JPEG, or truncated)")
    return image


def read_image_pairs(folder: str | Path) -> list[ImagePair]:
    """Every pair in `folder`, checked to have one image size throughout."""
    folder = Path(folder)
    times = read_frame_times(folder)
    pairs: list[ImagePair] = []
    size: tuple[tuple[int, ...], Path] | None = None
    for key, left_path, right_path in find_image_pairs(folder):
        left, right = read_image(left_path), read_image(right_path)
        for path, image in ((left_path, left), (right_path, right)):
            if size is None:
                size = (image.shape[:2], path)
            elif image.shape[:2] != size[0]:
                raise CalibrationError(
                    f"{path}: image size {image.shape[1]}×{image.shape[0]} differs from "
                    f"{size[1].name}'s {size[0][1]}×{size[0][0]}; all images must share one size"
                )
        pairs.append(ImagePair(key, left, right, _time_of(key, times)))
    return pairs


def write_image_pairs(folder: Path, pairs: list[ImagePair]) -> None:
    """`pairs` as ``left<name>.png`` / ``right<name>.png`` and ``frames.csv`` (name, t_ns):
    the flat layout `read_image_pairs` reads."""
    folder.mkdir(parents=True, exist_ok=True)
    with (folder / FRAME_TIMES_CSV).open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["name", "t_ns"])
        for pair in pairs:
            for eye, image in (("left", pair.left), ("right", pair.right)):
                path = folder / f"{eye}{pair.name}.png"
                if not cv2.imwrite(str(path), image):
                    raise CalibrationError(f"{path}: could not write the view")
            writer.writerow([pair.name, pair.t_ns])


def read_frame_times(folder: Path) -> dict[str, int] | None:
    """``frames.csv`` as {key or index: t_ns}, or None when there is none."""
    path = folder / FRAME_TIMES_CSV
    if not path.is_file():
        return None
    if (folder / "left").is_dir() and (folder / "right").is_dir():  # a recorded session
        try:
            return {str(r.index): r.t_ns for r in layout.read_frames_csv(folder)}
        except SessionFormatError as error:
            raise CalibrationError(str(error)) from error
    with path.open(newline="") as handle:
        reader = csv.DictReader(handle)
        columns = reader.fieldnames or []
        if "t_ns" not in columns or not ({"name", "index"} & set(columns)):
            raise CalibrationError(
                f"{path}: needs a t_ns column and a name or index column, has {columns}"
            )
        times: dict[str, int] = {}
        for line, row in enumerate(reader, start=2):
            try:
                key = row["name"] if "name" in columns else str(int(row["index"]))
                times[key] = int(row["t_ns"])
            except (TypeError, ValueError) as error:
                raise CalibrationError(f"{path}:{line}: bad row {row} ({error})") from error
    return times


def _time_of(key: str, times: dict[str, int] | None) -> int | None:
    if times is None:
        return None
    if key in times:
        return times[key]
    digits = re.sub(r"\D", "", key)
    return times.get(str(int(digits))) if digits else None


def detect_pairs(
    pairs: list[ImagePair], detector: Detector
) -> tuple[list[StereoView], tuple[int, int]]:
    """Detect the board in every pair and drop duplicates; returns the views (usable or with a
    reason) and the image size (width, height)."""
    if not pairs:
        raise CalibrationError("no image pairs to calibrate on")
    height, width = pairs[0].left.shape[:2]
    seen = ViewFilter(detector.config.duplicate_px)
    views = []
    for pair in pairs:
        left, right = detector.detect(pair.left), detector.detect(pair.right)
        if isinstance(left, Detection) and isinstance(right, Detection):
            twin = seen.duplicate_of(left)
            if twin is not None:
                left = right = Rejection(f"duplicate of view {twin}")
            else:
                seen.keep(pair.name, left)
        views.append(StereoView(pair.name, left, right))
    return views, (width, height)


# ---------------------------------------------------------------------- tracker log


@dataclass(frozen=True)
class ToolTrack:
    """The valid samples of one tool of a tracker log at `path`: `handle` (2 hex digits),
    `t_ns` (N,) host times, sorted; `T_world_sensor` (N, 4, 4), mm."""

    path: Path
    handle: str
    t_ns: np.ndarray
    T_world_sensor: np.ndarray

    def pose_at(self, t_ns: int, max_gap_ns: int = 60_000_000) -> np.ndarray | None:
        """`T_world_sensor` at `t_ns`, interpolated (SLERP, linear) between the two samples
        around it; None when there is no sample within `max_gap_ns` on both sides."""
        i = int(np.searchsorted(self.t_ns, t_ns))
        if i < len(self.t_ns) and self.t_ns[i] == t_ns:
            return self.T_world_sensor[i].copy()
        if i == 0 or i == len(self.t_ns):
            return None
        t0, t1 = self.t_ns[i - 1], self.t_ns[i]
        if t1 - t0 > 2 * max_gap_ns or min(t_ns - t0, t1 - t_ns) > max_gap_ns:
            return None
        from scipy.spatial.transform import Rotation, Slerp  # calibration only, not recording

        a = (t_ns - t0) / (t1 - t0)
        rotations = Rotation.from_matrix(self.T_world_sensor[i - 1 : i + 1, :3, :3])
        pose = np.eye(4)
        pose[:3, :3] = Slerp([0.0, 1.0], rotations)([a]).as_matrix()[0]
        pose[:3, 3] = (1 - a) * self.T_world_sensor[i - 1, :3, 3] + a * self.T_world_sensor[
            i, :3, 3
        ]
        return pose


def read_tool_track(path: str | Path, handle: str | None = None) -> ToolTrack:
    """The VALID samples of `handle` (hex, e.g. ``0A``; None: the log's only tool) in the
    tracker log at `path`."""
    path = Path(path)
    try:
        log = layout.read_tracker_log(path)
    except SessionFormatError as error:
        raise CalibrationError(
            f"{error} (not a tracker log from arthromap tracker --csv?)"
        ) from error
    if not len(log):
        raise CalibrationError(f"{path}: a tracker log without samples")
    handles = sorted({f"{h:02X}" for h in log.handle})
    if handle is None:
        if len(handles) != 1:
            raise CalibrationError(f"{path}: has tools {handles}: say which with --handle")
        handle = handles[0]
    try:
        handle = f"{int(handle, 16):02X}"
    except ValueError:
        raise CalibrationError(f"--handle {handle!r}: not a port handle (hex, e.g. 0A)") from None
    if handle not in handles:
        raise CalibrationError(f"{path}: no tool with handle {handle} (has {handles})")
    chosen = log.valid & (log.handle == int(handle, 16))
    if not chosen.any():
        raise CalibrationError(f"{path}: tool {handle} has no VALID samples")
    order = np.argsort(log.t_ns[chosen], kind="stable")
    return ToolTrack(path, handle, log.t_ns[chosen][order], log.T_world_sensor[chosen][order])
