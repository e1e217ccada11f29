"""`session.json`: the manifest of a recorded session, replaced atomically, read strictly.

The recorder rewrites it every few seconds and at the end (`write_manifest`: write a temporary
file, fsync, rename over the old one, fsync the folder), so a crash leaves either the previous
or the new manifest, never a torn one. `read_manifest` accepts only what `Manifest.to_json`
writes: any other input — not JSON, wrong types, unknown keys, a newer schema — is a
`SessionFormatError` naming the file and the field. `salvage_manifest` reads what it can of a
damaged one, field by field (and digest by digest), for `arthromap dataset repair`: it says
what it left out, and which of that a repair would lose (`Salvage.lost`: the fields that the
data on disk cannot give back, `DERIVED_FIELDS` being those that it can).

States::

    recording --close()--> complete
        \\--(write error, disk full, writers behind, Ctrl-C with --strict)--> interrupted
    recording (and nobody running): the recorder was killed; `arthromap dataset repair`
        rebuilds the index from the data on disk and marks it interrupted (reason: killed)
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from capture.diskio import DiskIO
from capture.layout import MANIFEST, check_relative
from capture.session_errors import SessionFormatError

SCHEMA = "arthromap.session"
SCHEMA_VERSION = 1
STATES = ("recording", "complete", "interrupted")
# The fields `arthromap dataset repair` recomputes from the data on disk (or sets itself).
DERIVED_FIELDS = frozenset({"state", "reason", "counts", "refused_poses", "files", "repaired"})


@dataclass(frozen=True)
class Counts:
    """`frames` indexed in frames.csv; `tracker_samples` rows of tracker.csv; `poses` frames
    with a synchronised pose; `dropped_frames` the sum of `dropped_before` (device and queue
    drops before recording); `gt_frames` frames with ground truth."""

    frames: int = 0
    tracker_samples: int = 0
    poses: int = 0
    dropped_frames: int = 0
    gt_frames: int = 0


@dataclass(frozen=True)
class FileDigest:
    bytes: int
    sha256: str


@dataclass(frozen=True)
class Manifest:
    """Everything `session.json` holds. `devices` and `settings` are free-form JSON tables
    (the effective device configuration, the recorder's settings); `calibration` names the
    copied files (relative to ``calibration/``) with their digests; `files` the digests of the
    append-only files, filled in when the session is closed or repaired; times are host
    `monotonic_ns` plus UTC ISO strings for people."""

    state: str = "recording"
    reason: str | None = None
    software: dict[str, Any] = field(default_factory=dict)
    devices: dict[str, Any] = field(default_factory=dict)
    settings: dict[str, Any] = field(default_factory=dict)
    calibration_source: str | None = None
    calibration: dict[str, FileDigest] = field(default_factory=dict)
    started_utc: str | None = None
    stopped_utc: str | None = None
    t_start_ns: int | None = None
    t_stop_ns: int | None = None
    counts: Counts = field(default_factory=Counts)
    refused_poses: dict[str, int] = field(default_factory=dict)
    files: dict[str, FileDigest] = field(default_factory=dict)
    image: dict[str, Any] = field(default_factory=dict)
    gt: dict[str, Any] | None = None
    repaired: dict[str, Any] | None = None
    schema: str = SCHEMA
    schema_version: int = SCHEMA_VERSION

    def with_(self, **changes: Any) -> Manifest:
        return replace(self, **changes)

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2, sort_keys=True, allow_nan=False) + "\n"


def write_manifest(session: Path, manifest: Manifest, disk: DiskIO | None = None) -> None:
    """Replace `<session>/session.json` atomically."""
    disk = disk or DiskIO()
    disk.write_file_atomic(Path(session) / MANIFEST, manifest.to_json().encode("utf-8"))
    disk.fsync_dir(Path(session))


# -- strict reading -----------------------------------------------------------------------------
_MAX_BYTES = 16 * 1024 * 1024


def read_manifest(session: Path) -> Manifest:
    path = Path(session) / MANIFEST
    try:
        if os.path.getsize(path) > _MAX_BYTES:
            raise SessionFormatError(f"{path}: larger than {_MAX_BYTES} bytes")
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError as exc:
        raise SessionFormatError(f"{path}: missing (not a recorded session?)") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise SessionFormatError(f"{path}: cannot read: {exc}") from exc
    return parse_manifest(text, path)


def parse_manifest(text: str, path: Path | str = MANIFEST) -> Manifest:
    return _Parser(str(path)).manifest(_json(text, path))


def _json(text: str, path: Path | str) -> Any:
    try:
        return json.loads(text, parse_constant=_no_constant)
    except (ValueError, RecursionError) as exc:
        raise SessionFormatError(f"{path}: not valid JSON ({exc})") from exc


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not allowed")


@dataclass(frozen=True)
class LeftOut:
    """A field (``files``) or entry (``files['x.csv']``) of a damaged manifest that
    `salvage_manifest` could not read: `why`; `lost`: whether rewriting the manifest without it
    loses what the data on disk cannot give back (an unknown key is not ours: not lost)."""

    where: str
    why: str
    lost: bool


@dataclass(frozen=True)
class Salvage:
    """What `salvage_manifest` read: `manifest` (defaults where a field was left out) and
    `left_out`, in the file's order."""

    manifest: Manifest
    left_out: tuple[LeftOut, ...]

    @property
    def lost(self) -> tuple[LeftOut, ...]:
        return tuple(item for item in self.left_out if item.lost)


def salvage_manifest(text: str, path: Path | str = MANIFEST) -> Salvage:
    """What can be read of a manifest that `parse_manifest` refuses (see `Salvage`). Nothing can
    be, and this is a `SessionFormatError`, when the text is not a JSON object of this schema
    and version: its fields might not mean what ours do."""
    parser = _Parser(str(path))
    top = parser.header(_json(text, path))
    left_out = [LeftOut(key, "unknown key", lost=False) for key in top if key not in _FIELDS]
    values: dict[str, Any] = {}
    for name, read in parser.readers().items():
        lost = name not in DERIVED_FIELDS
        if name not in top:
            left_out.append(LeftOut(name, "missing", lost))
            continue
        try:
            if name in _DIGEST_FIELDS:
                values[name] = parser.salvage_digests(top[name], name, left_out, lost)
            else:
                values[name] = read(top[name], name)
        except SessionFormatError as exc:
            left_out.append(LeftOut(name, parser.reason(exc), lost))
    return Salvage(Manifest(**values), tuple(left_out))


_FIELDS = frozenset(f.name for f in fields(Manifest))
_DIGEST_FIELDS = ("calibration", "files")


class _Parser:
    def __init__(self, path: str) -> None:
        self.path = path

    def fail(self, where: str, message: str) -> SessionFormatError:
        return SessionFormatError(f"{self.path}: field {where}: {message}")

    def reason(self, error: SessionFormatError) -> str:
        """The message of one of our errors without the file name in front."""
        return str(error).removeprefix(f"{self.path}: ")

    def table(self, value: Any, where: str) -> dict[str, Any]:
        if not isinstance(value, dict):
            raise self.fail(where, f"expected an object, got {type(value).__name__}")
        return value

    def int_(self, value: Any, where: str, *, optional: bool = False) -> int | None:
        if value is None and optional:
            return None
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(where, f"expected an integer, got {value!r:.60}")
        return value

    def count(self, value: Any, where: str) -> int:
        number = self.int_(value, where)
        assert number is not None
        if number < 0:
            raise self.fail(where, f"must be >= 0, got {number}")
        return number

    def str_(self, value: Any, where: str, *, optional: bool = False) -> str | None:
        if value is None and optional:
            return None
        if not isinstance(value, str):
            raise self.fail(where, f"expected a string, got {value!r:.60}")
        return value

    def json_table(self, value: Any, where: str) -> dict[str, Any]:
        table = self.table(value, where)
        self.plain(table, where)
        return table

    def plain(self, value: Any, where: str) -> None:
        """Free-form tables hold only JSON values with finite numbers."""
        if isinstance(value, float) and not math.isfinite(value):
            raise self.fail(where, "not a finite number")
        if isinstance(value, dict):
            for key, item in value.items():
                self.plain(item, f"{where}.{key}")
        elif isinstance(value, list):
            for i, item in enumerate(value):
                self.plain(item, f"{where}[{i}]")

    def digest(self, name: str, item: Any, where: str) -> FileDigest:
        check_relative(Path(self.path), name, f"field {where}")
        entry = self.table(item, f"{where}.{name}")
        self.keys(entry, {"bytes", "sha256"}, f"{where}.{name}")
        digest = self.str_(entry["sha256"], f"{where}.{name}.sha256")
        assert digest is not None
        if len(digest) != 64 or any(c not in "0123456789abcdef" for c in digest):
            raise self.fail(f"{where}.{name}.sha256", f"not a sha256 digest: {digest!r:.70}")
        return FileDigest(self.count(entry["bytes"], f"{where}.{name}.bytes"), digest)

    def digests(self, value: Any, where: str) -> dict[str, FileDigest]:
        return {name: self.digest(name, item, where)
                for name, item in self.table(value, where).items()}  # fmt: skip

    def salvage_digests(self, value: Any, where: str, left_out: list[LeftOut],
                        lost: bool) -> dict[str, FileDigest]:  # fmt: skip
        """The entries of a digest table that read, each unreadable one in `left_out`."""
        out = {}
        for name, item in self.table(value, where).items():
            try:
                out[name] = self.digest(name, item, where)
            except SessionFormatError as exc:
                left_out.append(LeftOut(f"{where}[{name!r:.60}]", self.reason(exc), lost))
        return out

    def keys(self, table: dict[str, Any], allowed: set[str], where: str) -> None:
        unknown = sorted(set(table) - allowed)
        if unknown:
            raise self.fail(where, f"unknown keys {unknown}")
        missing = sorted(allowed - set(table))
        if missing:
            raise self.fail(where, f"missing keys {missing}")

    def state(self, value: Any, where: str) -> str:
        state = self.str_(value, where)
        if state not in STATES:
            raise self.fail(where, f"expected one of {STATES}, got {state!r:.60}")
        return state

    def counts(self, value: Any, where: str) -> Counts:
        table = self.table(value, where)
        self.keys(table, {f.name for f in fields(Counts)}, where)
        return Counts(**{k: self.count(v, f"{where}.{k}") for k, v in table.items()})

    def refused(self, value: Any, where: str) -> dict[str, int]:
        return {k: self.count(v, f"{where}.{k}") for k, v in self.table(value, where).items()}

    def optional_table(self, value: Any, where: str) -> dict[str, Any] | None:
        return None if value is None else self.json_table(value, where)

    def optional_str(self, value: Any, where: str) -> str | None:
        return self.str_(value, where, optional=True)

    def optional_int(self, value: Any, where: str) -> int | None:
        return self.int_(value, where, optional=True)

    def readers(self) -> dict[str, Callable[[Any, str], Any]]:
        """The reader of each field of `Manifest` but the schema's, by name."""
        return {
            "state": self.state, "reason": self.optional_str, "software": self.json_table,
            "devices": self.json_table, "settings": self.json_table,
            "calibration_source": self.optional_str, "calibration": self.digests,
            "started_utc": self.optional_str, "stopped_utc": self.optional_str,
            "t_start_ns": self.optional_int, "t_stop_ns": self.optional_int,
            "counts": self.counts, "refused_poses": self.refused, "files": self.digests,
            "image": self.json_table, "gt": self.optional_table, "repaired": self.optional_table,
        }  # fmt: skip

    def header(self, data: Any) -> dict[str, Any]:
        """The top-level object, checked to be of this schema and version."""
        top = self.table(data, "(top level)")
        if top.get("schema") != SCHEMA:
            raise self.fail("schema", f"expected {SCHEMA!r}, got {top.get('schema')!r:.60}")
        version = self.int_(top.get("schema_version"), "schema_version")
        if version != SCHEMA_VERSION:
            raise self.fail("schema_version", f"this reader knows {SCHEMA_VERSION}, got {version}")
        return top

    def manifest(self, data: Any) -> Manifest:
        top = self.header(data)
        self.keys(top, set(_FIELDS), "(top level)")
        return Manifest(**{name: read(top[name], name) for name, read in self.readers().items()})
