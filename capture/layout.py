"""The recorded session's index files, their row formats and strict readers:
the one module that defines, writes (a row at a time) and reads each of them.

::

    <session>/
      session.json      manifest (capture.manifest), replaced atomically
      calibration/      the calibration in use, copied (stereo YAML, hand-eye, time offset)
      frames.csv        index,t_ns,t_device_ns,sequence,dropped_before: each frame's host receipt
                        time, the device's timestamp and sequence number, the drops before it
      left/NNNNNN.png   right/NNNNNN.png     raw BGR frames, lossless; each PNG carries its own
                        frame row in a tEXt chunk, so that `repair` can re-index it
      left/NNNNNN.jpg   right/NNNNNN.jpg     or, from two MJPG devices, the JPEG each eye's
                        device sent, kept as it came (its lossless record), the frame row in a
                        COM segment after SOI
      stereo/NNNNNN.jpg or, from one MJPG device whose frames hold both eyes, its JPEG as it
                        came; the frame row's "layout" says how the eyes are packed. A frame
                        has one of these three forms
      sync.csv          index,t_ns,reason,tx_mm,ty_mm,tz_mm,qx,qy,qz,qw — the synchronised
                        T_world_cam of each frame at its common-clock time t_ns; empty pose
                        fields when refused, `reason` says why (sync.interpolate.Refusal)
      poses.tum         the OK rows of sync.csv as TUM: t_s tx ty tz qx qy qz qw (mm)
      tracker.csv       every raw tracker sample, as received: the rows of hw.ndi.sample_csv,
                        which `arthromap tracker --csv` writes too
      checksums.csv     path,bytes,sha256 of every image written (appended before its index row)
      gt/<eye>/depth/NNNNNN.png  (uint16, `depth_units_per_mm` in the manifest; 0 = invalid)
      gt/<eye>/labels/NNNNNN.png (uint8 classes)
      gt/poses.tum      the true T_world_cam (raw left camera at the frame's true exposure) of
                        every frame with ground truth, as TUM (t_s tx ty tz qx qy qz qw, mm),
                        stamped with that frame's sync.csv t_ns — the stamp poses.tum gives it
                        — and appended in index order (refused frames have one too)

Appending is by whole lines: a crash can tear only the last line of a file, and every reader here
ignores a last line without its newline (a torn line anywhere else is an error naming the file
and line).

gt/poses.tum keys: a TUM row carries only a time stamp, so `match_gt_poses` finds each row's
frame by walking gt/poses.tum and sync.csv together, both in frame-index order: a row belongs to
the next frame (after the previous row's) whose sync t_ns equals its stamp, read exactly in ns
(the stamp is written with 9 decimals and parsed as a decimal string, not a float). This needs
no sidecar and stays right even if two frames shared a sync time. Rows past the last indexed
frame (a crash between the appends) are left out and reported; an unmatched row followed by
matched ones is an error.
"""

from __future__ import annotations

import bisect
import csv
import io
import json
import math
import struct
import zlib
from collections.abc import Container
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from capture.session_errors import SessionFormatError
from hw.endoscope.source import LAYOUTS, split_packed
from hw.ndi import sample_csv
from hw.ndi.sample import ToolSample

MANIFEST = "session.json"
CALIBRATION_DIR = "calibration"
FRAMES_CSV = "frames.csv"
SYNC_CSV = "sync.csv"
POSES_TUM = "poses.tum"
TRACKER_CSV = "tracker.csv"
CHECKSUMS_CSV = "checksums.csv"
GT_DIR = "gt"
GT_POSES_TUM = "gt/poses.tum"
POSES_TUM_HEADER = "# T_world_cam at each frame time: t_s tx ty tz qx qy qz qw (mm)"
GT_POSES_TUM_HEADER = ("# true T_world_cam (raw left camera at the true exposure) at each frame's "
                       "sync time: t_s tx ty tz qx qy qz qw (mm)")  # fmt: skip
EYES = ("left", "right")
FRAME_COLUMNS = ("index", "t_ns", "t_device_ns", "sequence", "dropped_before")
TRACKER_COLUMNS = sample_csv.COLUMNS
SYNC_COLUMNS = ("index", "t_ns", "reason", "tx_mm", "ty_mm", "tz_mm", "qx", "qy", "qz", "qw")
CHECKSUM_COLUMNS = ("path", "bytes", "sha256")
FRAME_KEYWORD = b"arthromap-frame"  # names our text in a frame file (PNG tEXt, JPEG COM)


FRAME_SUFFIXES = (".png", ".jpg")
"""How a raw frame is stored: PNG (encoded here) or JPEG (an MJPG camera's bytes, as sent)."""
PACKED_DIR = "stereo"
"""``stereo/NNNNNN.jpg``: the JPEG of a single MJPG device whose frames hold both eyes."""


def frame_relpath(folder: str, index: int, suffix: str = ".png") -> str:
    """``<folder>/NNNNNN<suffix>`` (folder: an eye or `PACKED_DIR`), relative to the session,
    as `checksums.csv` names it."""
    return f"{folder}/{index:06d}{suffix}"


def frame_files(session: Path, index: int, known: Container[str] = ()) -> tuple[str, ...]:
    """The files of frame `index`, relative to the session: its packed JPEG alone when it
    exists or `known` (the checksummed paths) names it, else (left, right), each eye's JPEG
    or PNG, whichever exists or is known (the PNG's name when neither is: it is missing)."""
    session = Path(session)
    packed = frame_relpath(PACKED_DIR, index, ".jpg")
    if packed in known or (session / packed).is_file():
        return (packed,)
    return tuple(_eye_file(session, eye, index, known) for eye in EYES)


def _eye_file(session: Path, eye: str, index: int, known: Container[str]) -> str:
    for suffix in reversed(FRAME_SUFFIXES):
        rel = frame_relpath(eye, index, suffix)
        if rel in known or (session / rel).is_file():
            return rel
    return frame_relpath(eye, index)


def stored_frames(session: Path) -> dict[int, tuple[str, ...]]:
    """Every frame on disk, indexed or not, by index: the files `frame_files` names for it,
    for each index with a left-eye or a packed file."""
    session = Path(session)
    found = set()
    for folder, suffixes in (("left", FRAME_SUFFIXES), (PACKED_DIR, (".jpg",))):
        for suffix in suffixes:
            found.update(int(p.stem) for p in (session / folder).glob(f"[0-9]*{suffix}")
                         if p.stem.isdigit())  # fmt: skip
    return {index: frame_files(session, index) for index in sorted(found)}


def read_frame_image(session: Path, eye: str, index: int) -> np.ndarray:
    """The raw frame `index` of `eye` (uint8 BGR (H, W, 3)), or a `SessionFormatError` naming
    the file."""
    files = frame_files(session, index)
    if len(files) == 1:
        return read_frame_pair(session, index)[EYES.index(eye)]
    return _read_bgr(Path(session) / files[EYES.index(eye)])


def read_frame_pair(session: Path, index: int) -> tuple[np.ndarray, np.ndarray]:
    """Both eyes of frame `index` (uint8 BGR (H, W, 3) each). A packed JPEG is decoded once
    and split as the ``layout`` of the frame row it carries says."""
    files = frame_files(session, index)
    if len(files) == 2:
        left, right = (_read_bgr(Path(session) / rel) for rel in files)
        return left, right
    path = Path(session) / files[0]
    data = _read_bytes(path)
    image = _decode_bgr(data, path)
    try:
        packing = json.loads(jpeg_text(data) or "{}").get("layout")
    except (ValueError, AttributeError):
        packing = None
    if packing not in LAYOUTS:
        raise SessionFormatError(f"{path}: its frame row names no stereo layout "
                                 f"(one of {LAYOUTS}), got {packing!r}")  # fmt: skip
    left, right = split_packed(image, packing)
    return np.ascontiguousarray(left), np.ascontiguousarray(right)


def _read_bgr(path: Path) -> np.ndarray:
    return _decode_bgr(_read_bytes(path), path)


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except (FileNotFoundError, IsADirectoryError):
        raise SessionFormatError(f"{path}: missing") from None
    except OSError as exc:
        raise SessionFormatError(f"{path}: cannot read: {exc.strerror or exc}") from exc


def _decode_bgr(data: bytes, path: Path) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if image is None:
        raise SessionFormatError(f"{path}: not a readable image")
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise SessionFormatError(
            f"{path}: expected uint8 BGR (H, W, 3), got {image.dtype} {image.shape}"
        )
    return image


def gt_path(session: Path, eye: str, kind: str, index: int) -> Path:
    """``gt/<eye>/<kind>/NNNNNN.png`` (kind: depth or labels)."""
    return Path(session) / GT_DIR / eye / kind / f"{index:06d}.png"


# -- rows ---------------------------------------------------------------------------------------
def frame_line(index: int, t_ns: int, t_device_ns: int, sequence: int, dropped: int) -> str:
    """One frames.csv row (`FRAME_COLUMNS`): times in ns, `dropped` the frames lost before it."""
    return f"{int(index)},{int(t_ns)},{int(t_device_ns)},{int(sequence)},{int(dropped)}\n"


def tracker_line(sample: ToolSample) -> str:
    """One tracker.csv row: the tool-sample row of `hw.ndi.sample_csv`."""
    return sample_csv.format_row(sample)


@dataclass(frozen=True, eq=False)
class SyncRow:
    """One row of sync.csv: frame `index`, common-clock `t_ns`, `reason` (OK or the refusal)
    and `T_world_cam` (4×4, mm) or None."""

    index: int
    t_ns: int
    reason: str
    T_world_cam: np.ndarray | None


def pose_fields(T: np.ndarray) -> tuple[float, ...]:
    """(tx, ty, tz, qx, qy, qz, qw) of a 4×4 transform."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(np.asarray(T)[:3, :3]).as_quat()
    return (*(float(v) for v in np.asarray(T)[:3, 3]), *(float(v) for v in q))


def pose_from_fields(values: tuple[float, ...] | list[float]) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(values[3:7]).as_matrix()
    T[:3, 3] = values[:3]
    return T


def sync_line(index: int, t_ns: int, reason: str, T_world_cam: np.ndarray | None) -> str:
    if T_world_cam is None:
        return f"{int(index)},{int(t_ns)},{reason},,,,,,,\n"
    values = pose_fields(T_world_cam)
    return f"{int(index)},{int(t_ns)},{reason}," + ",".join(f"{v:.9g}" for v in values) + "\n"


def tum_line(t_ns: int, T_world_cam: np.ndarray) -> str:
    values = pose_fields(T_world_cam)
    return (
        f"{int(t_ns) // 10**9}.{int(t_ns) % 10**9:09d} "
        + " ".join(f"{v:.9g}" for v in values)
        + "\n"
    )


def tum_stamp_ns(text: str) -> int:
    """The integer ns of a TUM time stamp ``S[.FFFFFFFFF]`` (at most 9 decimals), exactly; a
    `ValueError` for anything else."""
    whole, _, fraction = text.partition(".")
    digits = whole + fraction
    if not whole or not digits.isascii() or not digits.isdigit() or len(fraction) > 9:
        raise ValueError(f"not a TUM time stamp in s with at most 9 decimals: {text!r}")
    return int(whole) * 10**9 + int(fraction.ljust(9, "0"))


def checksum_line(relpath: str, nbytes: int, sha256: str) -> str:
    return f"{relpath},{int(nbytes)},{sha256}\n"


# -- strict readers -----------------------------------------------------------------------------
def _complete_rows(path: Path, header: tuple[str, ...] | None) -> list[tuple[int, list[str]]]:
    """(line number, fields) of every complete row; a torn last line is dropped."""
    try:
        data = path.read_bytes()
    except FileNotFoundError as exc:
        raise SessionFormatError(f"{path}: missing") from exc
    except OSError as exc:
        raise SessionFormatError(f"{path}: cannot read: {exc}") from exc
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise SessionFormatError(f"{path}: not UTF-8 text ({exc})") from exc
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
        lines = lines[:-1]
    if "\0" in text or "\r" in "".join(lines):
        raise SessionFormatError(f"{path}: contains NUL or carriage-return characters")
    rows = list(csv.reader(io.StringIO("".join(lines))))
    numbered = list(enumerate(rows, start=1))
    if header is None:
        return numbered
    if not numbered or tuple(numbered[0][1]) != header:
        got = numbered[0][1] if numbered else "nothing"
        raise SessionFormatError(f"{path}: header must be {','.join(header)}, got {got}")
    out = numbered[1:]
    for line_no, row in out:
        if len(row) != len(header):
            raise SessionFormatError(
                f"{path}: line {line_no} has {len(row)} fields, expected {len(header)}"
            )
    return out


def _int(path: Path, line_no: int, name: str, value: str) -> int:
    try:
        return int(value)
    except ValueError as exc:
        raise SessionFormatError(
            f"{path}: line {line_no}, field {name}: {value!r} is not an integer"
        ) from exc


def _float(path: Path, line_no: int, name: str, value: str) -> float:
    try:
        number = float(value)
    except ValueError as exc:
        raise SessionFormatError(
            f"{path}: line {line_no}, field {name}: {value!r} is not a number"
        ) from exc
    if not math.isfinite(number):
        raise SessionFormatError(f"{path}: line {line_no}, field {name}: {value!r} not finite")
    return number


@dataclass(frozen=True)
class FrameRecord:
    """One row of frames.csv: frame `index`, host receipt `t_ns`, the device's `t_device_ns`
    and `sequence`, and the frames `dropped_before` it (ns, counts)."""

    index: int
    t_ns: int
    t_device_ns: int
    sequence: int
    dropped_before: int


def read_frames_csv(session: Path) -> list[FrameRecord]:
    """The rows of frames.csv, checked (header, integers, increasing index, no negative index
    or drop count)."""
    path = Path(session) / FRAMES_CSV
    out: list[FrameRecord] = []
    for line_no, row in _complete_rows(path, FRAME_COLUMNS):
        values = [_int(path, line_no, name, v) for name, v in zip(FRAME_COLUMNS, row, strict=True)]
        record = FrameRecord(*values)
        if out and record.index <= out[-1].index:
            raise SessionFormatError(f"{path}: line {line_no}, field index: {record.index} does "
                                     f"not follow {out[-1].index}")  # fmt: skip
        if record.index < 0 or record.dropped_before < 0:
            raise SessionFormatError(f"{path}: line {line_no}: negative index or drop count")
        out.append(record)
    return out


def read_sync_csv(session: Path) -> list[SyncRow]:
    """The rows of sync.csv, checked (header, numbers, unit quaternions, increasing index)."""
    path = Path(session) / SYNC_CSV
    out: list[SyncRow] = []
    for line_no, row in _complete_rows(path, SYNC_COLUMNS):
        index = _int(path, line_no, "index", row[0])
        t_ns = _int(path, line_no, "t_ns", row[1])
        reason = row[2]
        if not reason.replace("_", "").isalpha() or not reason.isupper():
            raise SessionFormatError(f"{path}: line {line_no}, field reason: {reason!r}")
        if out and index <= out[-1].index:
            raise SessionFormatError(
                f"{path}: line {line_no}, field index: {index} does not follow {out[-1].index}"
            )
        pose = None
        if reason == "OK":
            values = [
                _float(path, line_no, n, v) for n, v in zip(SYNC_COLUMNS[3:], row[3:], strict=False)
            ]
            norm = math.sqrt(sum(v * v for v in values[3:]))
            if not 0.99 < norm < 1.01:
                raise SessionFormatError(
                    f"{path}: line {line_no}: quaternion norm {norm:.4f} is not 1"
                )
            pose = pose_from_fields(values)
        elif any(row[3:]):
            raise SessionFormatError(f"{path}: line {line_no}: a refused row carries a pose")
        out.append(SyncRow(index, t_ns, reason, pose))
    return out


@dataclass(frozen=True, eq=False)
class TumRow:
    """One pose row of a TUM file: its 1-based `line` number, the stamp `t_ns` (exact), the
    pose `T` (4×4, mm) and the `text` of the line as written (with its newline)."""

    line: int
    t_ns: int
    T: np.ndarray
    text: str


def read_tum(path: Path) -> list[TumRow]:
    """The pose rows of a TUM file, checked: 8 fields, a stamp in s with at most 9 decimals,
    finite numbers, a unit quaternion. ``#`` lines are comments; a torn last line is dropped."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError as exc:
        raise SessionFormatError(f"{path}: missing") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise SessionFormatError(f"{path}: cannot read: {exc}") from exc
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
        lines = lines[:-1]
    out: list[TumRow] = []
    for line_no, line in enumerate(lines, start=1):
        if line.startswith("#"):
            continue
        fields = line.split()
        if len(fields) != 8 or "\r" in line or "\0" in line:
            raise SessionFormatError(
                f"{path}: line {line_no} is not 't_s tx ty tz qx qy qz qw' ({line[:60]!r})"
            )
        try:
            t_ns = tum_stamp_ns(fields[0])
        except ValueError as exc:
            raise SessionFormatError(f"{path}: line {line_no}, field t_s: {exc}") from exc
        names = ("tx", "ty", "tz", "qx", "qy", "qz", "qw")
        values = [_float(path, line_no, n, v) for n, v in zip(names, fields[1:], strict=True)]
        norm = math.sqrt(sum(v * v for v in values[3:]))
        if not 0.99 < norm < 1.01:
            raise SessionFormatError(f"{path}: line {line_no}: quaternion norm {norm:.4f} is not 1")
        out.append(TumRow(line_no, t_ns, pose_from_fields(values), line))
    return out


@dataclass(frozen=True, eq=False)
class GtPoses:
    """gt/poses.tum matched to the frames of sync.csv (see the module docstring): `rows` by
    frame index (`TumRow.T` is the true T_world_cam, 4×4 mm); `unindexed` the rows after the
    last frame with a sync row, left out (a recorder killed between its appends)."""

    rows: dict[int, TumRow]
    unindexed: tuple[TumRow, ...]

    @property
    def T_world_cam(self) -> dict[int, np.ndarray]:
        return {index: row.T for index, row in self.rows.items()}


def match_gt_poses(session: Path, sync_rows: list[SyncRow] | None = None) -> GtPoses:
    """gt/poses.tum of `session`, each row given its frame index; `sync_rows`: sync.csv, if
    already read. A `SessionFormatError` for a malformed row, or a row that matches no frame
    while later rows do (out of order, or a stamp that is no frame's)."""
    path = Path(session) / GT_POSES_TUM
    rows = read_tum(path)
    sync = read_sync_csv(Path(session)) if sync_rows is None else sync_rows
    positions: dict[int, list[int]] = {}
    for k, sync_row in enumerate(sync):
        positions.setdefault(sync_row.t_ns, []).append(k)
    matched: dict[int, TumRow] = {}
    unmatched: list[TumRow] = []
    j = 0  # the first sync row the next gt row may belong to
    for row in rows:
        candidates = positions.get(row.t_ns, [])
        at = bisect.bisect_left(candidates, j)
        if at == len(candidates):
            unmatched.append(row)
            continue
        k = candidates[at]
        if unmatched:
            first = unmatched[0]
            raise SessionFormatError(
                f"{path}: line {first.line}: stamp {first.t_ns} ns is the sync time of no "
                f"frame after the previous row's (rows must follow the frames of {SYNC_CSV})"
            )
        matched[sync[k].index] = row
        j = k + 1
    return GtPoses(matched, tuple(unmatched))


def read_gt_poses(session: Path, sync_rows: list[SyncRow] | None = None) -> dict[int, np.ndarray]:
    """The true T_world_cam (4×4, mm, raw left camera at the true exposure) of every indexed
    frame that has one in gt/poses.tum, by frame index (`match_gt_poses`)."""
    return match_gt_poses(session, sync_rows).T_world_cam


@dataclass(frozen=True)
class TrackerLog:
    """A tracker log as arrays, one entry a sample in arrival order: `handle`, `t_ns` (host
    receipt), `frame` (device counter), `valid` (bool), `translation_mm` (N, 3) and
    `rotation_xyzw` (N, 4), NaN where not valid."""

    handle: np.ndarray
    t_ns: np.ndarray
    frame: np.ndarray
    valid: np.ndarray
    translation_mm: np.ndarray
    rotation_xyzw: np.ndarray

    def __len__(self) -> int:
        return len(self.t_ns)

    @property
    def T_world_sensor(self) -> np.ndarray:
        """(N, 4, 4) float64 poses (mm), NaN where not valid."""
        from scipy.spatial.transform import Rotation

        T = np.full((len(self), 4, 4), np.nan)
        if self.valid.any():
            T[self.valid] = np.eye(4)
            T[self.valid, :3, :3] = Rotation.from_quat(self.rotation_xyzw[self.valid]).as_matrix()
            T[self.valid, :3, 3] = self.translation_mm[self.valid]
        return T


def read_tracker_log(path: Path) -> TrackerLog:
    """A tracker log at `path` (tracker.csv, or what `arthromap tracker --csv` wrote): the
    rows of `hw.ndi.sample_csv`, checked; an error names the file, line and field."""
    path = Path(path)
    rows = _complete_rows(path, TRACKER_COLUMNS)
    n = len(rows)
    handle = np.zeros(n, np.int64)
    t_ns = np.zeros(n, np.int64)
    frame = np.zeros(n, np.int64)
    valid = np.zeros(n, bool)
    pose = np.full((n, 7), np.nan)
    for i, (line_no, row) in enumerate(rows):
        try:
            sample = sample_csv.parse_row(row)
        except ValueError as exc:
            raise SessionFormatError(f"{path}: line {line_no}, {exc}") from exc
        handle[i], t_ns[i], frame[i] = sample.handle, sample.t_ns, sample.frame
        valid[i] = sample.valid
        if sample.rotation_xyzw is not None and sample.translation_mm is not None:
            pose[i] = (*sample.rotation_xyzw, *sample.translation_mm)
    return TrackerLog(handle, t_ns, frame, valid, pose[:, 4:7], pose[:, :4])


def read_tracker_csv(session: Path) -> TrackerLog:
    """The session's tracker.csv (`read_tracker_log`)."""
    return read_tracker_log(Path(session) / TRACKER_CSV)


def read_tracker_samples(session: Path) -> list[ToolSample]:
    """Every sample of the session's tracker.csv as the driver delivered it, in arrival order
    (a replay hands them out again); an error names the file, line and field."""
    path = Path(session) / TRACKER_CSV
    samples = []
    for line_no, row in _complete_rows(path, TRACKER_COLUMNS):
        try:
            samples.append(sample_csv.parse_row(row))
        except ValueError as exc:
            raise SessionFormatError(f"{path}: line {line_no}, {exc}") from exc
    return samples


@dataclass(frozen=True)
class ChecksumRow:
    path: str
    nbytes: int
    sha256: str


def read_checksums(session: Path) -> dict[str, ChecksumRow]:
    """checksums.csv by relative path (the last row of a path wins)."""
    path = Path(session) / CHECKSUMS_CSV
    out: dict[str, ChecksumRow] = {}
    for line_no, row in _complete_rows(path, CHECKSUM_COLUMNS):
        rel, nbytes, digest = row
        check_relative(path, rel, f"line {line_no}")
        if len(digest) != 64 or any(c not in "0123456789abcdef" for c in digest):
            raise SessionFormatError(f"{path}: line {line_no}, field sha256: {digest!r}")
        out[rel] = ChecksumRow(rel, _int(path, line_no, "bytes", nbytes), digest)
    return out


def check_relative(source: Path, rel: str, where: str) -> None:
    """A path named by a session file must stay inside the session (`docs/conventions.md`)."""
    parts = Path(rel).parts
    if not rel or Path(rel).is_absolute() or ".." in parts or "\\" in rel or "\0" in rel:
        raise SessionFormatError(f"{source}: {where}: path {rel!r} leaves the session folder")


# -- self-describing PNGs -----------------------------------------------------------------------
def png_with_text(png: bytes, text: str) -> bytes:
    """`png` with a tEXt chunk (keyword `FRAME_KEYWORD`) inserted before IEND."""
    if png[-12:-8] != b"\0\0\0\0" or png[-8:-4] != b"IEND":
        raise ValueError("not a PNG ending in IEND")
    data = FRAME_KEYWORD + b"\0" + text.encode("latin-1")
    chunk = struct.pack(">I", len(data)) + b"tEXt" + data
    chunk += struct.pack(">I", zlib.crc32(b"tEXt" + data) & 0xFFFFFFFF)
    return png[:-12] + chunk + png[-12:]


def png_text(png: bytes) -> str | None:
    """The text of our tEXt chunk in `png`, or None (no chunk, or not a well-formed PNG)."""
    if png[:8] != b"\x89PNG\r\n\x1a\n":
        return None
    pos = 8
    while pos + 12 <= len(png):
        (length,) = struct.unpack(">I", png[pos : pos + 4])
        kind = png[pos + 4 : pos + 8]
        data = png[pos + 8 : pos + 8 + length]
        if len(data) != length:
            return None
        if kind == b"tEXt" and data.startswith(FRAME_KEYWORD + b"\0"):
            (crc,) = struct.unpack(">I", png[pos + 8 + length : pos + 12 + length])
            if crc != zlib.crc32(kind + data) & 0xFFFFFFFF:
                return None
            return data[len(FRAME_KEYWORD) + 1 :].decode("latin-1")
        if kind == b"IEND":
            return None
        pos += 12 + length
    return None


# -- self-describing JPEGs ----------------------------------------------------------------------
_SOI, _COM = b"\xff\xd8", b"\xff\xfe"


def jpeg_with_text(jpeg: bytes, text: str) -> bytes:
    """`jpeg` with a COM segment holding `FRAME_KEYWORD`, NUL, `text` right after its SOI marker.
    The entropy-coded data is untouched: the image decodes to the same pixels. A `ValueError`
    for bytes that do not start with SOI or a text too long for one segment."""
    if not jpeg.startswith(_SOI):
        raise ValueError("not a JPEG starting with SOI")
    data = FRAME_KEYWORD + b"\0" + text.encode("latin-1")
    if len(data) > 0xFFFF - 2:
        raise ValueError(f"frame text of {len(data)} bytes does not fit one COM segment")
    return _SOI + _COM + struct.pack(">H", len(data) + 2) + data + jpeg[2:]


def jpeg_text(jpeg: bytes) -> str | None:
    """The text of our COM segment in `jpeg` (among the segments before its scan), or None."""
    if not jpeg.startswith(_SOI):
        return None
    pos = 2
    while pos + 4 <= len(jpeg) and jpeg[pos] == 0xFF:
        marker = jpeg[pos + 1]
        if marker == 0xDA:  # SOS: the scan starts, no more header segments
            return None
        (length,) = struct.unpack(">H", jpeg[pos + 2 : pos + 4])
        data = jpeg[pos + 4 : pos + 2 + length]
        if length < 2 or len(data) != length - 2:
            return None
        if marker == 0xFE and data.startswith(FRAME_KEYWORD + b"\0"):
            return data[len(FRAME_KEYWORD) + 1 :].decode("latin-1")
        pos += 2 + length
    return None


def frame_text(data: bytes) -> str | None:
    """The frame row a raw frame file carries (PNG tEXt or JPEG COM), or None."""
    return jpeg_text(data) if data.startswith(_SOI) else png_text(data)


def _chunk(kind: bytes, data: bytes) -> bytes:
    crc = zlib.crc32(kind + data) & 0xFFFFFFFF
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)


PNG_STRATEGIES = {"default": zlib.Z_DEFAULT_STRATEGY, "huffman": zlib.Z_HUFFMAN_ONLY,
                  "rle": zlib.Z_RLE}  # fmt: skip
"""zlib's strategies for the PNG data: "huffman" (Huffman coding only, no string matching)
is 2-3× cheaper than "default" at level 1 on Sub-filtered endoscope images, and as small."""


def encode_png(image: np.ndarray, level: int = 1, text: str | None = None,
               strategy: str = "default") -> bytes:  # fmt: skip
    """A lossless PNG of a uint8 BGR (H, W, 3) or grey (H, W) image: filter "Sub" on every row
    (numpy) and zlib at `level` with `strategy` (`PNG_STRATEGIES`), which releases the GIL, so
    writer threads scale with cores (OpenCV's encoder holds it). `text` goes into our tEXt
    chunk. `cv2.imread` reads it back as the same BGR array."""
    if image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise ValueError(f"encode_png: uint8 (H, W[, 3]) expected, got {image.dtype} {image.shape}")
    channels = 1 if image.ndim == 2 else image.shape[2]
    if channels not in (1, 3):
        raise ValueError(f"encode_png: 1 or 3 channels expected, got {channels}")
    h, w = image.shape[:2]
    rows = (image if channels == 1 else image[..., ::-1]).reshape(h, w * channels)
    raw = np.empty((h, w * channels + 1), np.uint8)
    raw[:, 0] = 1  # Sub: each byte minus the byte one pixel to the left
    raw[:, 1 : 1 + channels] = rows[:, :channels]
    np.subtract(rows[:, channels:], rows[:, :-channels], out=raw[:, 1 + channels :])
    colour_type = 0 if channels == 1 else 2
    out = b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, colour_type,
                                                              0, 0, 0))  # fmt: skip
    deflate = zlib.compressobj(level, zlib.DEFLATED, zlib.MAX_WBITS, 8, PNG_STRATEGIES[strategy])
    out += _chunk(b"IDAT", deflate.compress(raw.tobytes()) + deflate.flush())
    if text is not None:
        out += _chunk(b"tEXt", FRAME_KEYWORD + b"\0" + text.encode("latin-1"))
    return out + _chunk(b"IEND", b"")
