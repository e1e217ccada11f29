"""`arthromap dataset check` and `repair`: integrity of a recorded session, and finishing the
index of one whose recorder was killed.

`check_session` reads everything and names every problem by file (and line or field): missing
or unreadable images, checksum mismatches, counts that disagree with the manifest, malformed
rows, digests of the append-only files (gt/poses.tum among them, when the session has one:
sessions recorded before the true poses were kept have none). A session that was not closed
(state `recording`) or was interrupted is not a problem by itself (it is noted): its indexed
frames must still all be good, and gt/poses.tum rows past them (a killed recorder) are noted.
When something is wrong or unfinished, its last note says what `repair` would do, or why it
would refuse: both come from `plan_repair`, so that the advice and the tool agree. A recording
that a signal stopped before its planned end is complete (noted, with its planned and recorded
frames). A symbolic link in the session that leads outside it (`links_outside`) is a problem
naming the link and its target: repair refuses to write through one, and the exports
(`check_export`) refuse to follow one, as they refuse a manifest path that leaves the folder.

`check_export` is what both exports (``dataset export-tum``, ``export-bag``) ask first: a
session whose recorder did not finish its index (state `recording`: killed, or still being
recorded; `interrupted` and not repaired) is refused until `repair` has finished it, unless the
caller allows it (``--allow-interrupted``); what an export of an unfinished or stopped session
then carries is a note saying so.

`repair_session` rebuilds what a crash can leave unfinished, from the data on disk: torn last
lines are cut, complete frames that never got their index row are indexed from the row each
left frame file (PNG or JPEG) carries (in order, up to the first frame that is not complete),
missing sync rows and checksums are added, poses.tum is rebuilt from sync.csv, gt/poses.tum
gets the rows of the frames after its last row whose left frame file carries a true pose (and
loses rows past the indexed frames), temporary files are removed, and the manifest is
rewritten (interrupted, with the counts found and what was repaired). Repair only appends to
the index files (poses.tum and gt/poses.tum are replaced atomically); it never rewrites a
frame.

A damaged manifest (`capture.manifest.salvage_manifest`) is rewritten keeping every field that
reads, and the original is kept beside it (``session.json.orig-<n>``); a closed session keeps
its state, and only its manifest is rewritten. What a repair cannot do without loss it refuses
before touching anything, saying why: a closed session with a sound manifest (repair never
rewrites recorded data), an index file damaged other than by a torn last line, a manifest
of which nothing reads or whose lost fields the data cannot give back (settings, devices,
calibration digests, times).
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from capture import layout
from capture.diskio import DiskIO
from capture.layout import FrameRecord, read_frames_csv
from capture.manifest import (
    Counts,
    FileDigest,
    Manifest,
    Salvage,
    read_manifest,
    salvage_manifest,
    write_manifest,
)
from capture.session import recording_stop
from capture.session_errors import SessionError, SessionFormatError, SessionUsageError

APPEND_FILES = (layout.FRAMES_CSV, layout.SYNC_CSV, layout.POSES_TUM, layout.TRACKER_CSV,
                layout.CHECKSUMS_CSV)  # fmt: skip
OPTIONAL_APPEND_FILES = (layout.GT_POSES_TUM,)  # absent from sessions recorded before it


def _append_files(session: Path) -> tuple[str, ...]:
    """The append-only files of `session`: every required one, and the optional ones it has."""
    return APPEND_FILES + tuple(n for n in OPTIONAL_APPEND_FILES if (session / n).exists())


@dataclass
class CheckReport:
    session: Path
    problems: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    frames: int = 0

    @property
    def ok(self) -> bool:
        return not self.problems


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def links_outside(session: str | Path) -> list[tuple[Path, Path]]:
    """Every symbolic link in the folder `session` (a file's or a folder's, never followed)
    that leads outside it, with where it leads (resolved, a dangling link's too), in path order.
    """
    root = Path(os.path.realpath(session))
    found = []
    folders = [Path(session)] if Path(session).is_dir() else []
    while folders:
        with os.scandir(folders.pop()) as entries:
            for entry in entries:
                if entry.is_symlink():
                    target = Path(os.path.realpath(entry.path))
                    if not target.is_relative_to(root):
                        found.append((Path(entry.path), target))
                elif entry.is_dir():
                    folders.append(Path(entry.path))
    return sorted(found)


def _link_outside(link: Path, target: Path) -> str:
    return f"{link}: a symbolic link to {target}, outside the session"


def session_note(session: Path, manifest: Manifest) -> str | None:
    """How the recording of `manifest` ended, when not by running its course: the state and
    reason of an unfinished one, or how a signal stopped it early; None for a complete one (a
    `SessionFormatError` when its ``settings.stopped`` does not read)."""
    if manifest.state == "recording":
        return "state recording (the recorder did not close: killed, or still recording)"
    if manifest.state != "complete":
        reason = f" ({manifest.reason})" if manifest.reason else ""
        return f"{manifest.state}{reason}" + (", repaired" if manifest.repaired else "")
    stop = recording_stop(manifest, session)
    return stop.describe() if stop is not None and stop.early else None


def check_export(session: str | Path, manifest: Manifest, *, allow_interrupted: bool) -> str | None:
    """What an export of the session (read with `manifest`) says about how its recording
    ended (`session_note`); a `SessionUsageError` when its recorder did not finish the index
    and no repair has since (state `recording`, or `interrupted` and not repaired), unless
    `allow_interrupted`. Call `refuse_links_outside` before reading the session."""
    session = Path(session)
    note = session_note(session, manifest)
    unfinished = manifest.state != "complete" and not manifest.repaired
    if unfinished and not allow_interrupted:
        raise SessionUsageError(
            f"{session}: {note}, not repaired: its index may lack frames that are on disk; run "
            f"`arthromap dataset repair {session}` first, or pass --allow-interrupted to export "
            "what is indexed"
        )
    return note


def refuse_links_outside(session: str | Path, reader: str = "an export") -> None:
    """A `SessionFormatError` naming the first symbolic link of `session` that leads outside
    it (`links_outside`): `reader` (an export, the dataset reader) never follows one, so that
    what it reads is the session's own data, which its checksums and digests cover."""
    links = links_outside(session)
    if links:
        raise SessionFormatError(f"{_link_outside(*links[0])}; {reader} never follows one "
                                 "(copy what it points to into the session instead)")  # fmt: skip


def check_session(path: str | Path) -> CheckReport:
    session = Path(path)
    report = CheckReport(session)
    problem, note = report.problems.append, report.notes.append
    if not session.is_dir():
        problem(f"{session}: not a folder")
        return report
    for link, target in links_outside(session):
        problem(_link_outside(link, target))
    manifest: Manifest | None = None
    try:
        manifest = read_manifest(session)
    except SessionFormatError as exc:
        problem(str(exc))
    unfinished = manifest is not None and manifest.state == "recording"
    if manifest is not None:
        try:
            ended = session_note(session, manifest)
        except SessionFormatError as exc:
            problem(str(exc))
        else:
            if ended is not None:
                note(f"{session}: {ended}")
    complete = manifest is not None and (manifest.state == "complete" or bool(manifest.repaired))
    try:
        indexed_records: list[FrameRecord] | None = read_frames_csv(session)
    except SessionFormatError as exc:
        problem(str(exc))
        indexed_records = None  # what follows from it is left unchecked, not reported as wrong
    records = indexed_records or []
    report.frames = len(records)
    try:
        checksums = layout.read_checksums(session)
    except SessionFormatError as exc:
        problem(str(exc))
        checksums = {}

    def verify(rel: str, *, image: bool = True) -> np.ndarray | None:
        file = session / rel
        try:
            data = file.read_bytes()
        except FileNotFoundError:
            problem(f"{file}: missing")
            return None
        except OSError as exc:
            problem(f"{file}: cannot read: {exc}")
            return None
        row = checksums.get(rel)
        if row is None:
            problem(f"{file}: no checksum in {layout.CHECKSUMS_CSV}")
        elif row.nbytes != len(data):
            problem(f"{file}: {len(data)} bytes, the checksum row says {row.nbytes} (truncated?)")
        elif row.sha256 != _sha(data):
            problem(f"{file}: sha256 does not match {layout.CHECKSUMS_CSV} (corrupted)")
        if not image:
            return None
        decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if decoded is None:
            problem(f"{file}: not a readable image")
        return decoded

    gt_eyes = (manifest.gt or {}).get("eyes", []) if manifest else []
    for record in records:
        files = layout.frame_files(session, record.index, checksums)
        if len(files) == 2:
            images = [verify(rel) for rel in files]
        else:  # one JPEG holding both eyes: its checksum here, its eyes decoded once below
            images = [None, None]
            verify(files[0], image=False)
            if (session / files[0]).is_file():  # (a missing one: named by verify)
                try:
                    images = list(layout.read_frame_pair(session, record.index))
                except SessionFormatError as exc:
                    problem(str(exc))
        if images[0] is not None and images[1] is not None and images[0].shape != images[1].shape:
            problem(f"{session}: frame {record.index}: left {images[0].shape} and right "
                    f"{images[1].shape} differ")  # fmt: skip
        for eye in gt_eyes:
            for kind in ("depth", "labels"):
                rel = f"gt/{eye}/{kind}/{record.index:06d}.png"
                if rel in checksums or (session / rel).exists():
                    verify(rel)
    indexed = {r.index for r in records}
    orphans = sorted(
        files[0] for i, files in layout.stored_frames(session).items() if i not in indexed
    ) if indexed_records is not None else []  # fmt: skip
    if orphans:
        note(f"{session}: {len(orphans)} frames on disk not indexed ({orphans[0]} ...)")
    temps = list(session.rglob(".*.tmp"))
    if temps:
        note(f"{session}: {len(temps)} temporary files left by a crash ({temps[0]})")
    unfinished = unfinished or bool(orphans or temps)
    sync_rows = _check_sync(session, indexed_records, complete, report)
    unfinished = _check_gt_poses(session, manifest, sync_rows, complete, report) or unfinished
    try:
        tracker = layout.read_tracker_csv(session)
    except SessionFormatError as exc:
        problem(str(exc))
        tracker = None
    if manifest is None:
        return _advise(report, unfinished)
    for rel, digest in manifest.calibration.items():
        _check_digest(session / layout.CALIBRATION_DIR / rel, digest, report)
    if complete:
        counts = manifest.counts
        expected = {}
        if indexed_records is not None:
            expected = {"frames": (counts.frames, len(records)),
                        "dropped_frames": (counts.dropped_frames,
                                           sum(r.dropped_before for r in records))}  # fmt: skip
        if tracker is not None:
            expected["tracker_samples"] = (counts.tracker_samples, len(tracker))
        for name, (said, found) in expected.items():
            if said != found:
                problem(f"{session / layout.MANIFEST}: counts.{name} is {said}, found {found}")
        for rel, digest in manifest.files.items():
            _check_digest(session / rel, digest, report)
        missing = sorted(set(_append_files(session)) - set(manifest.files))
        if missing:
            problem(f"{session / layout.MANIFEST}: no digests for {missing}")
    return _advise(report, unfinished)


def _advise(report: CheckReport, unfinished: bool) -> CheckReport:
    """End the notes of a session with problems, or left unfinished, with what `repair` does
    about it (`plan_repair`, as `repair_session` itself), or why it refuses."""
    if not (report.problems or unfinished):
        return report
    try:
        plan = plan_repair(report.session)
    except SessionError as exc:
        report.notes.append(f"`arthromap dataset repair` cannot fix this: {exc}")
    else:
        report.notes.append(f"`arthromap dataset repair` {plan.describe()}")
    return report


def _check_digest(file: Path, digest: FileDigest, report: CheckReport) -> None:
    try:
        data = file.read_bytes()
    except OSError:
        report.problems.append(f"{file}: missing or unreadable")
        return
    if len(data) != digest.bytes:
        report.problems.append(f"{file}: {len(data)} bytes, the manifest says {digest.bytes}")
    elif _sha(data) != digest.sha256:
        report.problems.append(f"{file}: sha256 does not match the manifest (corrupted)")


def _check_sync(session: Path, records: list[FrameRecord] | None, complete: bool,
                report: CheckReport) -> list[layout.SyncRow] | None:  # fmt: skip
    """sync.csv against frames.csv (unless that is unreadable: None) and poses.tum; its rows,
    or None when unreadable."""
    try:
        rows = layout.read_sync_csv(session)
    except SessionFormatError as exc:
        report.problems.append(str(exc))
        return None
    frame_ids = [r.index for r in records or []]
    sync_ids = [r.index for r in rows]
    if records is None:
        pass  # frames.csv is unreadable (reported): nothing to hold sync.csv against
    elif sync_ids != frame_ids[: len(sync_ids)]:
        report.problems.append(f"{session / layout.SYNC_CSV}: indices do not follow frames.csv")
    elif len(sync_ids) < len(frame_ids):
        message = (f"{session / layout.SYNC_CSV}: {len(frame_ids) - len(sync_ids)} frames have "
                   "no sync row")  # fmt: skip
        (report.problems if complete else report.notes).append(message)
    ok = sum(r.T_world_cam is not None for r in rows)
    tum = _tum_lines(session / layout.POSES_TUM, report)
    if tum is not None and tum != ok and (complete or tum > ok):
        report.problems.append(
            f"{session / layout.POSES_TUM}: {tum} poses, sync.csv has {ok} frames with a pose"
        )
    return rows


def _check_gt_poses(session: Path, manifest: Manifest | None,
                    sync_rows: list[layout.SyncRow] | None, complete: bool,
                    report: CheckReport) -> bool:  # fmt: skip
    """gt/poses.tum: well formed, each row at the sync time of a frame, in frame order, as many
    rows as the manifest says; rows past the indexed frames are a problem once closed, and
    before that noted (then True: the session is unfinished)."""
    path = session / layout.GT_POSES_TUM
    said = (manifest.gt or {}) if manifest is not None else {}
    if not path.exists():
        if said.get("poses"):
            report.problems.append(f"{path}: missing, but {layout.MANIFEST} says gt poses")
        return False
    if sync_rows is None:
        return False  # sync.csv is unreadable (reported): no frame to match the rows to
    try:
        gt = layout.match_gt_poses(session, sync_rows)
    except SessionFormatError as exc:
        report.problems.append(str(exc))
        return False
    if gt.unindexed:
        message = (f"{path}: {len(gt.unindexed)} rows (from line {gt.unindexed[0].line}) are "
                   "of no indexed frame")  # fmt: skip
        if complete:
            report.problems.append(message)
        else:
            report.notes.append(message + " (a killed recorder)")
    expected = said.get("pose_frames")
    if complete and isinstance(expected, int) and expected != len(gt.rows):
        report.problems.append(
            f"{session / layout.MANIFEST}: gt.pose_frames is {expected}, {path} has "
            f"{len(gt.rows)} rows of indexed frames"
        )
    return bool(gt.unindexed) and not complete


def _tum_lines(path: Path, report: CheckReport) -> int | None:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        report.problems.append(f"{path}: missing or unreadable ({exc})")
        return None
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
        lines = lines[:-1]
    count = 0
    for no, line in enumerate(lines, start=1):
        if line.startswith("#") or not line.strip():
            continue
        fields = line.split()
        try:
            values = [float(v) for v in fields]
        except ValueError:
            values = []
        if len(fields) != 8 or len(values) != 8 or not np.all(np.isfinite(values)):
            report.problems.append(f"{path}: line {no} is not 't_s tx ty tz qx qy qz qw'")
            return None
        count += 1
    return count


# -- repair ---------------------------------------------------------------------------------------
@dataclass
class RepairReport:
    session: Path
    torn_lines_removed: list[str] = field(default_factory=list)
    frames_indexed: int = 0
    sync_rows_added: int = 0
    checksums_added: int = 0
    temp_files_removed: int = 0
    gt_poses_added: int = 0
    gt_rows_dropped: int = 0
    stopped_at: str | None = None
    manifest_kept_as: str | None = None
    manifest_left_out: list[str] = field(default_factory=list)

    def summary(self) -> str:
        text = (f"{self.session}: {self.frames_indexed} frames indexed, "
                f"{self.sync_rows_added} sync rows and {self.checksums_added} checksums added, "
                f"{self.gt_poses_added} true poses added and {self.gt_rows_dropped} dropped, "
                f"torn lines cut in {self.torn_lines_removed or 'no file'}, "
                f"{self.temp_files_removed} temporary files removed")  # fmt: skip
        if self.stopped_at:
            text += f"; stopped at {self.stopped_at}"
        if self.manifest_kept_as:
            text += f"; {layout.MANIFEST} rewritten, the original kept as {self.manifest_kept_as}"
        if self.manifest_left_out:
            text += f" (left out: {'; '.join(self.manifest_left_out)})"
        return text


@dataclass(frozen=True, eq=False)
class RepairPlan:
    """What `repair_session` starts from, read without writing anything (`plan_repair`): the
    manifest as read (None when there is none, or it is damaged), the `salvage` of a damaged
    one, and the index files' complete rows."""

    session: Path
    manifest: Manifest | None
    salvage: Salvage | None
    records: list[FrameRecord]
    sync_rows: list[layout.SyncRow]
    checksums: dict[str, layout.ChecksumRow]
    missing_sync: list[dict]  # the left frame files' rows of indexed frames without a sync row

    @property
    def manifest_only(self) -> bool:
        """A closed session whose manifest alone is damaged: only the manifest is rewritten."""
        return self.salvage is not None and self.salvage.manifest.state == "complete"

    @property
    def base(self) -> Manifest | None:
        """The manifest a repair starts from: the one read, else what was salvaged."""
        return self.manifest or (self.salvage.manifest if self.salvage else None)

    def describe(self) -> str:
        """What the repair does, for `check`'s advice."""
        if self.salvage is not None:
            left_out = ", ".join(item.where for item in self.salvage.left_out)
            what = (f"rewrites {layout.MANIFEST} keeping every field that reads (leaving out "
                    f"{left_out}; the original is kept beside it)")  # fmt: skip
            return what if self.manifest_only else f"indexes the complete frames and {what}"
        made = "rewrites" if self.manifest is not None else "rebuilds"
        return (
            f"cuts torn lines, indexes the complete frames and {made} {layout.MANIFEST} "
            "(as interrupted)"
        )


def plan_repair(path: str | Path) -> RepairPlan:
    """Read what `repair_session` needs, writing nothing; a `SessionUsageError` or
    `SessionFormatError` saying why a repair would refuse (see the module docstring)."""
    session = Path(path)
    links = links_outside(session)
    if links:
        raise SessionUsageError(
            f"cannot repair: {_link_outside(*links[0])}; repair never writes through one "
            "(copy what it points to into the session instead)"
        )
    manifest: Manifest | None = None
    salvage: Salvage | None = None
    try:
        manifest = read_manifest(session)
    except SessionFormatError as exc:
        if (session / layout.MANIFEST).exists():
            salvage = _salvage(session / layout.MANIFEST, exc)
    if manifest is not None and manifest.state == "complete":
        raise SessionUsageError(
            f"{session}: complete (closed cleanly), with a sound {layout.MANIFEST}: repair "
            "never rewrites the recorded data of a closed session (restore a damaged file from "
            "a copy)"
        )
    if not (session / layout.FRAMES_CSV).exists():
        raise SessionFormatError(f"{session / layout.FRAMES_CSV}: missing; not a session")
    try:
        records = read_frames_csv(session)
        sync_rows = layout.read_sync_csv(session)
        checksums = layout.read_checksums(session)
        layout.read_tracker_csv(session)
        if (session / layout.GT_POSES_TUM).exists():
            layout.match_gt_poses(session, sync_rows)
    except SessionFormatError as exc:
        raise SessionFormatError(
            f"cannot repair: {exc} (repair mends only what a crash "
            "leaves: torn last lines, frames not indexed yet)"
        ) from exc
    # rows for frames indexed but without sync rows (a crash between the two appends)
    sync_ids = {r.index for r in sync_rows}
    missing_sync = []
    for record in records:
        if record.index not in sync_ids:
            file = session / layout.frame_files(session, record.index)[0]
            meta = _frame_meta(file.read_bytes()) if file.is_file() else None
            if meta is None:
                raise SessionFormatError(f"cannot repair: {session}: frame {record.index} has no "
                                         f"sync row and {file} carries no frame row")  # fmt: skip
            missing_sync.append(meta)
    return RepairPlan(session, manifest, salvage, records, sync_rows, checksums, missing_sync)


def _salvage(path: Path, error: SessionFormatError) -> Salvage:
    """What a repair can keep of the damaged manifest at `path` (`error`: why it does not
    read); a `SessionFormatError` when keeping it would lose what the data cannot give back."""
    try:
        salvage = salvage_manifest(path.read_text(encoding="utf-8"), path)
    except (OSError, UnicodeDecodeError, SessionFormatError) as exc:
        raise SessionFormatError(
            f"{error}; nothing of it reads, and rebuilding it would lose the recording's "
            "settings, devices, software, calibration digests and times: fix it by hand, or "
            "move it away to have repair rebuild one from the data"
        ) from exc
    if salvage.lost:
        item = salvage.lost[0]
        raise SessionFormatError(f"{path}: {item.why}: rewriting {layout.MANIFEST} would lose "
                                 f"{item.where}, which the data on disk cannot give back: fix "
                                 "it by hand")  # fmt: skip
    return salvage


def _keep_original(session: Path, disk: DiskIO) -> str:
    """Copy the manifest to the first free ``session.json.orig-<n>``; its name."""
    data = (session / layout.MANIFEST).read_bytes()
    n = 1
    while (session / f"{layout.MANIFEST}.orig-{n}").exists():
        n += 1
    name = f"{layout.MANIFEST}.orig-{n}"
    disk.write_file_atomic(session / name, data)
    disk.fsync_dir(session)
    return name


def _cut_torn_line(path: Path) -> bool:
    if not path.exists():
        return False
    data = path.read_bytes()
    if not data or data.endswith(b"\n"):
        return False
    os.truncate(path, data.rfind(b"\n") + 1)
    return True


def _frame_meta(data: bytes) -> dict | None:
    """The frame row a frame file (PNG or JPEG) carries, or None."""
    text = layout.frame_text(data)
    if text is None:
        return None
    try:
        meta = json.loads(text)
    except ValueError:
        return None
    keys = {"index", "t_ns", "t_device_ns", "sequence", "dropped_before", "sync_t_ns", "reason",
            "pose"}  # fmt: skip
    return meta if isinstance(meta, dict) and keys <= set(meta) else None


def repair_session(path: str | Path, disk: DiskIO | None = None) -> RepairReport:
    """See the module docstring; `plan_repair` says what it refuses."""
    session = Path(path)
    disk = disk or DiskIO()
    plan = plan_repair(session)
    report = RepairReport(session)
    if plan.salvage is not None:
        report.manifest_kept_as = _keep_original(session, disk)
        report.manifest_left_out = [f"{item.where}: {item.why}" for item in plan.salvage.left_out]
    if plan.manifest_only:
        _restore_manifest(plan, report, disk)
        return report
    for tmp in session.rglob(".*.tmp"):
        tmp.unlink()
        report.temp_files_removed += 1
    for name in _append_files(session):
        if _cut_torn_line(session / name):
            report.torn_lines_removed.append(name)
    records, checksums = plan.records, plan.checksums
    indexed = {r.index for r in records}
    last = records[-1].index if records else -1
    candidates = [i for i in layout.stored_frames(session) if i > last]
    new_frames: list[dict] = []
    new_checksums: list[str] = []
    for index in candidates:
        files = {rel: session / rel for rel in layout.frame_files(session, index)}
        if not all(f.exists() for f in files.values()):
            report.stopped_at = f"frame {index}: an eye is missing"
            break
        data = {rel: f.read_bytes() for rel, f in files.items()}
        meta = _frame_meta(next(iter(data.values())))
        if (
            meta is None
            or meta["index"] != index
            or any(
                cv2.imdecode(np.frombuffer(d, np.uint8), cv2.IMREAD_UNCHANGED) is None
                for d in data.values()
            )
        ):
            report.stopped_at = f"frame {index}: not complete or not readable"
            break
        for rel in list(files) + [
            p.relative_to(session).as_posix() for p in (session / layout.GT_DIR).glob(
                f"*/*/{index:06d}.png")
        ]:  # fmt: skip
            if rel not in checksums:
                blob = (session / rel).read_bytes()
                new_checksums.append(layout.checksum_line(rel, len(blob), _sha(blob)))
        new_frames.append(meta)
        indexed.add(index)
    missing_sync = plan.missing_sync
    for name, lines in (
        (layout.CHECKSUMS_CSV, new_checksums),
        (layout.SYNC_CSV, [_sync(m) for m in missing_sync]),
        (
            layout.FRAMES_CSV,
            [
                layout.frame_line(
                    m["index"], m["t_ns"], m["t_device_ns"], m["sequence"], m["dropped_before"]
                )
                for m in new_frames
            ],
        ),
        (layout.SYNC_CSV, [_sync(m) for m in new_frames]),
    ):
        if lines:
            fd = disk.open_existing_append(session / name)
            try:
                disk.write_all(fd, "".join(lines).encode())
                disk.fsync(fd)
            finally:
                disk.close(fd)
    report.frames_indexed = len(new_frames)
    report.sync_rows_added = len(missing_sync) + len(new_frames)
    report.checksums_added = len(new_checksums)
    _repair_gt_poses(session, {m["index"]: m for m in new_frames}, report, disk)
    _rewrite_manifest(session, plan.base, report, disk)
    return report


def _repair_gt_poses(session: Path, metas: dict[int, dict], report: RepairReport,
                     disk: DiskIO) -> None:  # fmt: skip
    """Finish gt/poses.tum (when the session has one): drop rows of no indexed frame, and add
    the true pose each left frame file carries for the frames after the last row, in order, up
    to the first frame without one (the recorder writes a frame's row after its sync row, so only
    the last frames can have lost theirs). `metas`: the frame rows already read, by index."""
    path = session / layout.GT_POSES_TUM
    if not path.exists():
        return
    try:
        sync_rows = layout.read_sync_csv(session)
        gt = layout.match_gt_poses(session, sync_rows)
    except SessionFormatError as exc:
        raise SessionFormatError(f"cannot repair: {exc}") from exc
    last = max(gt.rows, default=-1)
    added = []
    for row in sync_rows:
        if row.index <= last:
            continue
        meta = metas.get(row.index)
        if meta is None:
            try:
                first = layout.frame_files(session, row.index)[0]
                meta = _frame_meta((session / first).read_bytes())
            except OSError:
                meta = None
        pose = None if meta is None else meta.get("gt_pose")
        if not _is_pose_fields(pose):
            break
        added.append(layout.tum_line(row.t_ns, layout.pose_from_fields(pose)))
    if not added and not gt.unindexed:
        return
    kept = "".join(r.text for r in gt.rows.values())  # in frame order, as written
    text = layout.GT_POSES_TUM_HEADER + "\n" + kept + "".join(added)
    disk.write_file_atomic(path, text.encode())
    disk.fsync_dir(path.parent)
    report.gt_poses_added = len(added)
    report.gt_rows_dropped = len(gt.unindexed)


def _is_pose_fields(value: object) -> bool:
    """Whether `value` is (tx, ty, tz, qx, qy, qz, qw): 7 finite numbers, a unit quaternion."""
    if not isinstance(value, list) or len(value) != 7:
        return False
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        return False
    return bool(np.all(np.isfinite(value))) and 0.99 < float(np.linalg.norm(value[3:])) < 1.01


def _sync(meta: dict) -> str:
    pose = None if meta["pose"] is None else layout.pose_from_fields(meta["pose"])
    return layout.sync_line(meta["index"], meta["sync_t_ns"], meta["reason"], pose)


def _counts(session: Path, records: list[FrameRecord], rows: list[layout.SyncRow]
            ) -> tuple[Counts, dict[str, int]]:  # fmt: skip
    """The counts and the refusals by reason that the data on disk gives."""
    tracker = layout.read_tracker_csv(session)
    refused: dict[str, int] = {}
    for r in rows:
        if r.T_world_cam is None:
            refused[r.reason] = refused.get(r.reason, 0) + 1
    gt_frames = sum(any((session / layout.GT_DIR).glob(f"*/depth/{r.index:06d}.png"))
                    for r in records)  # fmt: skip
    counts = Counts(frames=len(records), tracker_samples=len(tracker),
                    poses=sum(r.T_world_cam is not None for r in rows),
                    dropped_frames=sum(r.dropped_before for r in records),
                    gt_frames=gt_frames)  # fmt: skip
    return counts, refused


def _digest(path: Path) -> FileDigest:
    data = path.read_bytes()
    return FileDigest(len(data), _sha(data))


def _utc_now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="milliseconds")


def _manifest_repair(report: RepairReport) -> dict[str, object]:
    """The `repaired` entry about a rewritten damaged manifest (empty when it was sound)."""
    if report.manifest_kept_as is None:
        return {}
    return {"manifest": {"original": report.manifest_kept_as,
                         "left_out": report.manifest_left_out}}  # fmt: skip


def _restore_manifest(plan: RepairPlan, report: RepairReport, disk: DiskIO) -> None:
    """Rewrite the damaged manifest of a closed session from what was salvaged: the counts,
    refusals and digests left out come from the data on disk (a digest that read is kept, so
    that `check` still holds the data against it), an earlier repair's record is kept; the
    data is not touched."""
    assert plan.salvage is not None
    session, base = plan.session, plan.salvage.manifest
    left_out = {item.where for item in plan.salvage.left_out}
    counts, refused = _counts(session, plan.records, plan.sync_rows)
    files = {name: base.files.get(name) or _digest(session / name)
             for name in _append_files(session)}  # fmt: skip
    write_manifest(session, base.with_(
        counts=base.counts if "counts" not in left_out else counts,
        refused_poses=base.refused_poses if "refused_poses" not in left_out else refused,
        files=files,
        repaired={**(base.repaired or {}), "utc": _utc_now(), **_manifest_repair(report)},
    ), disk)  # fmt: skip


def _rewrite_manifest(session: Path, manifest: Manifest | None, report: RepairReport,
                      disk: DiskIO) -> None:  # fmt: skip
    records = read_frames_csv(session)
    rows = layout.read_sync_csv(session)
    tum = "".join(layout.tum_line(r.t_ns, r.T_world_cam) for r in rows if r.T_world_cam is not None)
    head = layout.POSES_TUM_HEADER + "\n"
    disk.write_file_atomic(session / layout.POSES_TUM, (head + tum).encode())
    counts, refused = _counts(session, records, rows)
    base = manifest or Manifest(reason=f"{layout.MANIFEST} was missing; rebuilt by repair")
    files = {name: _digest(session / name) for name in _append_files(session)}
    reason = base.reason or "the recorder did not close (killed or crashed)"
    repaired = {"utc": _utc_now(), "frames_indexed": report.frames_indexed,
                "sync_rows_added": report.sync_rows_added,
                "checksums_added": report.checksums_added,
                "torn_lines_removed": report.torn_lines_removed,
                "temp_files_removed": report.temp_files_removed,
                "gt_poses_added": report.gt_poses_added,
                "gt_rows_dropped": report.gt_rows_dropped,
                "stopped_at": report.stopped_at, **_manifest_repair(report)}  # fmt: skip
    gt_poses = 0
    if (session / layout.GT_POSES_TUM).exists():
        gt_poses = len(layout.match_gt_poses(session, rows).rows)
    gt = base.gt
    if gt is None and (counts.gt_frames or gt_poses):
        gt = {"eyes": sorted(p.name for p in (session / "gt").iterdir() if p.is_dir()),
              "depth_units_per_mm": 256}  # fmt: skip
    if gt is not None and (session / layout.GT_POSES_TUM).exists():
        gt = {**gt, "poses": gt_poses > 0, "pose_frames": gt_poses}
    write_manifest(session, base.with_(
        state="interrupted", reason=reason, counts=counts, refused_poses=refused, files=files,
        repaired=repaired, gt=gt,
        t_stop_ns=int(records[-1].t_ns) if records else base.t_stop_ns,
    ), disk)  # fmt: skip
