"""`session.json`: the manifest of a recorded session, replaced atomically, read strictly.

The recorder rewrites it every few seconds and at the end (`write_manifest`: write a temporary
file, fsync, rename over the old one, fsync the folder), so a crash leaves either the previous
or the new manifest, never a torn one. `read_manifest` accepts only what `Manifest.to_json`
writes: any other input — not JSON, wrong types, unknown keys, a newer schema — is a
`SessionFormatError` naming the file and the field.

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
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from capture.diskio import DiskIO
from capture.layout import MANIFEST, check_relative
from capture.session_errors import SessionFormatError

SCHEMA = "arthromap.session"
SCHEMA_VERSION = 1
STATES = ("recording", "complete", "interrupted")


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
    try:
        data = json.loads(text, parse_constant=_no_constant)
    except (ValueError, RecursionError) as exc:
        raise SessionFormatError(f"{path}: not valid JSON ({exc})") from exc
    return _Parser(str(path)).manifest(data)


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not allowed")


class _Parser:
    def __init__(self, path: str) -> None:
        self.path = path

    def fail(self, where: str, message: str) -> SessionFormatError:
        return SessionFormatError(f"{self.path}: field {where}: {message}")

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

    def digests(self, value: Any, where: str) -> dict[str, FileDigest]:
        out = {}
        for name, item in self.table(value, where).items():
            check_relative(Path(self.path), name, f"field {where}")
            entry = self.table(item, f"{where}.{name}")
            self.keys(entry, {"bytes", "sha256"}, f"{where}.{name}")
            digest = self.str_(entry["sha256"], f"{where}.{name}.sha256")
            assert digest is not None
            if len(digest) != 64 or any(c not in "0123456789abcdef" for c in digest):
                raise self.fail(f"{where}.{name}.sha256", f"not a sha256 digest: {digest!r:.70}")
            out[name] = FileDigest(self.count(entry["bytes"], f"{where}.{name}.bytes"), digest)
        return out

    def keys(self, table: dict[str, Any], allowed: set[str], where: str) -> None:
        unknown = sorted(set(table) - allowed)
        if unknown:
            raise self.fail(where, f"unknown keys {unknown}")
        missing = sorted(allowed - set(table))
        if missing:
            raise self.fail(where, f"missing keys {missing}")

    def manifest(self, data: Any) -> Manifest:
        top = self.table(data, "(top level)")
        if top.get("schema") != SCHEMA:
            raise self.fail("schema", f"expected {SCHEMA!r}, got {top.get('schema')!r:.60}")
        version = self.int_(top.get("schema_version"), "schema_version")
        if version != SCHEMA_VERSION:
            raise self.fail("schema_version", f"this reader knows {SCHEMA_VERSION}, got {version}")
        self.keys(top, {f.name for f in fields(Manifest)}, "(top level)")
        state = self.str_(top["state"], "state")
        if state not in STATES:
            raise self.fail("state", f"expected one of {STATES}, got {state!r:.60}")
        counts_table = self.table(top["counts"], "counts")
        self.keys(counts_table, {f.name for f in fields(Counts)}, "counts")
        counts = Counts(**{k: self.count(v, f"counts.{k}") for k, v in counts_table.items()})
        refused = {
            k: self.count(v, f"refused_poses.{k}")
            for k, v in self.table(top["refused_poses"], "refused_poses").items()
        }
        gt = None if top["gt"] is None else self.json_table(top["gt"], "gt")
        repaired = None if top["repaired"] is None else self.json_table(top["repaired"], "repaired")
        return Manifest(
            state=state,
            reason=self.str_(top["reason"], "reason", optional=True),
            software=self.json_table(top["software"], "software"),
            devices=self.json_table(top["devices"], "devices"),
            settings=self.json_table(top["settings"], "settings"),
            calibration_source=self.str_(
                top["calibration_source"], "calibration_source", optional=True
            ),
            calibration=self.digests(top["calibration"], "calibration"),
            started_utc=self.str_(top["started_utc"], "started_utc", optional=True),
            stopped_utc=self.str_(top["stopped_utc"], "stopped_utc", optional=True),
            t_start_ns=self.int_(top["t_start_ns"], "t_start_ns", optional=True),
            t_stop_ns=self.int_(top["t_stop_ns"], "t_stop_ns", optional=True),
            counts=counts,
            refused_poses=refused,
            files=self.digests(top["files"], "files"),
            image=self.json_table(top["image"], "image"),
            gt=gt,
            repaired=repaired,
        )
