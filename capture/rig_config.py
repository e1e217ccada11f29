"""The rig file of `arthromap record --config RIG.toml`: which tracker port and camera devices to
open, how, and the synchroniser's settings. Strict: frozen dataclasses read with `tomllib`, every
key checked for its type, unknown keys refused (naming the key and the file), and every default
written down once — here, or where the driver keeps it (`TrackerConfig`, `CaptureFormat`,
`Synchronizer`), which the fields below take theirs from. `capture/rigs/example.toml` shows
every key.

    [tracker]  port (required), baud, mode ("bx"/"tx"), sensor_handle ("first" or a port handle),
               rom_files (paths relative to the rig file)
    [camera]   devices (required: one packed stereo device, or left and right), format, size
               ([width, height] of one device's whole frame), fps, layout
    [sync]     max_wait_ms, time_offset_ms ("calibration": the calibration folder's
               ``time_offset_ns``, 0 if it has none; or a number)
"""

from __future__ import annotations

import inspect
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import tomllib

from capture.errors import CaptureError
from hw.endoscope.source import LAYOUTS
from hw.endoscope.v4l2 import SUPPORTED_FORMATS, CaptureFormat
from hw.ndi.protocol import BAUD_CODES
from hw.ndi.tracker import TrackerConfig
from sync.synchronizer import Synchronizer

FIRST = "first"
CALIBRATION = "calibration"
_SYNC_MAX_WAIT_NS: int = inspect.signature(Synchronizer).parameters["max_wait_ns"].default


class RigFileError(CaptureError, ValueError):
    """A rig file is missing, not TOML, or holds a key or value it may not (the message names
    the file and the key)."""


@dataclass(frozen=True)
class TrackerSection:
    port: str
    baud: int = TrackerConfig.baud
    mode: str = TrackerConfig.mode
    sensor_handle: int | str = FIRST  # "first": the first handle the tracker reports
    rom_files: tuple[Path, ...] = ()

    def driver_config(self) -> TrackerConfig:
        return TrackerConfig(baud=self.baud, mode=self.mode, rom_files=self.rom_files)

    @property
    def handle(self) -> int | None:
        """The synchroniser's `handle` (None: the first seen)."""
        return None if self.sensor_handle == FIRST else int(self.sensor_handle)


@dataclass(frozen=True)
class CameraSection:
    devices: tuple[str, ...]
    format: str = CaptureFormat.pixel_format
    size: tuple[int, int] = (2 * CaptureFormat.width, CaptureFormat.height)  # side by side
    fps: float = CaptureFormat.fps
    layout: str = LAYOUTS[0]

    def capture_format(self) -> CaptureFormat:
        return CaptureFormat(self.format, self.size[0], self.size[1], self.fps)


@dataclass(frozen=True)
class SyncSection:
    max_wait_ms: float = _SYNC_MAX_WAIT_NS / 1e6
    time_offset_ms: float | str = CALIBRATION

    @property
    def max_wait_ns(self) -> int:
        return round(self.max_wait_ms * 1e6)


@dataclass(frozen=True)
class RigFile:
    """A rig file, loaded (`path`: where from; None for one built in code). (The simulated
    rig's settings are `hw.sim.rig.RigConfig`.)"""

    tracker: TrackerSection
    camera: CameraSection
    sync: SyncSection = field(default_factory=SyncSection)
    path: Path | None = None

    def time_offset_ns(self, calibration_offset_ns: int) -> int:
        """The synchroniser's offset: the rig file's, or else the calibration folder's."""
        offset = self.sync.time_offset_ms
        return int(calibration_offset_ns) if offset == CALIBRATION else round(float(offset) * 1e6)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: paths as strings, tuples as lists."""

        def plain(value: Any) -> Any:
            if isinstance(value, Path):
                return str(value)
            if isinstance(value, tuple | list):
                return [plain(v) for v in value]
            if isinstance(value, dict):
                return {k: plain(v) for k, v in value.items()}
            return value

        return plain(asdict(self))


# --------------------------------------------------------------------------------- loading

_TYPES: dict[str, tuple[type, ...]] = {"int": (int,), "float": (int, float), "str": (str,)}
_NAMES = {"int": "an integer", "float": "a number", "str": "a string"}


def _is(value: Any, kind: str) -> bool:
    return not isinstance(value, bool) and isinstance(value, _TYPES[kind])


class _Table:
    """One table of a rig file, read key by key; `done()` refuses the keys nobody asked for."""

    def __init__(self, path: Path, name: str, values: Any, known: tuple[str, ...]) -> None:
        if not isinstance(values, dict):
            raise RigFileError(f"{path}: [{name}] must be a table, got {values!r}")
        self.path, self.name, self.values = path, name, values
        unknown = sorted(set(values) - set(known))
        if unknown:
            raise RigFileError(f"{path}: [{name}] unknown key {unknown[0]!r} "
                                 f"(known: {', '.join(known)})")  # fmt: skip

    def fail(self, key: str, message: str) -> RigFileError:
        return RigFileError(f"{self.path}: [{self.name}] {key}: {message}")

    def has(self, key: str) -> bool:
        return key in self.values

    def get(self, key: str, kind: str, *, required: bool = False) -> Any:
        if key not in self.values:
            if required:
                raise self.fail(key, "missing (required)")
            return None
        value = self.values[key]
        if not _is(value, kind):
            raise self.fail(key, f"must be {_NAMES[kind]}, got {value!r}")
        return value

    def get_list(self, key: str, kind: str, *, required: bool = False) -> list[Any] | None:
        if key not in self.values:
            if required:
                raise self.fail(key, "missing (required)")
            return None
        value = self.values[key]
        if not isinstance(value, list) or not all(_is(v, kind) for v in value):
            raise self.fail(key, f"must be a list, each {_NAMES[kind]}, got {value!r}")
        return value


def _defaults(cls: type) -> dict[str, Any]:
    return {f.name: f.default for f in fields(cls) if f.default is not MISSING}


def _section(cls: type, **given: Any) -> Any:
    return cls(**{k: v for k, v in given.items() if v is not None})


def _tracker(table: _Table, base: Path) -> TrackerSection:
    baud = table.get("baud", "int")
    if baud is not None and baud not in BAUD_CODES:
        raise table.fail("baud", f"{baud} is not an Aurora rate: {sorted(BAUD_CODES)}")
    mode = table.get("mode", "str")
    if mode is not None and mode not in ("bx", "tx"):
        raise table.fail("mode", f"must be 'bx' or 'tx', got {mode!r}")
    handle: int | str | None = None
    if table.has("sensor_handle"):
        handle = table.values["sensor_handle"]
        if not (_is(handle, "int") and handle > 0) and handle != FIRST:
            raise table.fail("sensor_handle", f"must be a port handle (a positive integer) or "
                                              f"{FIRST!r}, got {handle!r}")  # fmt: skip
    roms = table.get_list("rom_files", "str")
    rom_files = None
    if roms is not None:
        rom_files = tuple(p if p.is_absolute() else base / p for p in map(Path, roms))
        for rom in rom_files:
            if not rom.is_file():
                raise table.fail("rom_files", f"{rom} not found")
    return _section(TrackerSection, port=table.get("port", "str", required=True), baud=baud,
                    mode=mode, sensor_handle=handle, rom_files=rom_files)  # fmt: skip


def _camera(table: _Table) -> CameraSection:
    devices = table.get_list("devices", "str", required=True)
    assert devices is not None
    if len(devices) not in (1, 2) or len(set(devices)) != len(devices):
        raise table.fail("devices", f"one packed stereo device or two different ones (left, "
                                    f"right), got {devices!r}")  # fmt: skip
    fmt = table.get("format", "str")
    if fmt is not None and fmt not in SUPPORTED_FORMATS:
        raise table.fail("format", f"must be one of {SUPPORTED_FORMATS}, got {fmt!r}")
    size = table.get_list("size", "int")
    if size is not None and (len(size) != 2 or min(size) <= 0):
        raise table.fail("size", f"must be [width, height], positive, got {size!r}")
    fps = table.get("fps", "float")
    if fps is not None and fps <= 0:
        raise table.fail("fps", f"must be positive, got {fps!r}")
    layout = table.get("layout", "str")
    if layout is not None and layout not in LAYOUTS:
        raise table.fail("layout", f"must be one of {LAYOUTS}, got {layout!r}")
    return _section(CameraSection, devices=tuple(devices), format=fmt,
                    size=None if size is None else tuple(size),
                    fps=None if fps is None else float(fps), layout=layout)  # fmt: skip


def _sync(table: _Table) -> SyncSection:
    max_wait = table.get("max_wait_ms", "float")
    if max_wait is not None and max_wait < 0:
        raise table.fail("max_wait_ms", f"must be ≥ 0, got {max_wait!r}")
    offset: float | str | None = None
    if table.has("time_offset_ms"):
        offset = table.values["time_offset_ms"]
        if not _is(offset, "float") and offset != CALIBRATION:
            raise table.fail("time_offset_ms", f"must be a number (ms) or {CALIBRATION!r}, "
                                               f"got {offset!r}")  # fmt: skip
        offset = offset if offset == CALIBRATION else float(offset)
    return _section(SyncSection, max_wait_ms=None if max_wait is None else float(max_wait),
                    time_offset_ms=offset)  # fmt: skip


def load_rig_config(path: str | Path) -> RigFile:
    """Read and check a rig file; `RigFileError` names the file and the key on any problem."""
    path = Path(path)
    try:
        with path.open("rb") as handle:
            data = tomllib.load(handle)
    except FileNotFoundError:
        raise RigFileError(f"{path}: rig config file not found") from None
    except OSError as exc:
        raise RigFileError(f"{path}: cannot be read ({exc})") from exc
    except tomllib.TOMLDecodeError as exc:
        raise RigFileError(f"{path}: not valid TOML ({exc})") from exc
    root = _Table(path, "top level", data, ("tracker", "camera", "sync"))
    for name in ("tracker", "camera"):
        if not root.has(name):
            raise RigFileError(f"{path}: the [{name}] table is missing (required)")
    known = {cls: tuple(f.name for f in fields(cls))
             for cls in (TrackerSection, CameraSection, SyncSection)}  # fmt: skip
    return RigFile(
        tracker=_tracker(
            _Table(path, "tracker", data["tracker"], known[TrackerSection]), path.parent
        ),
        camera=_camera(_Table(path, "camera", data["camera"], known[CameraSection])),
        sync=_sync(_Table(path, "sync", data.get("sync", {}), known[SyncSection])),
        path=path,
    )


def default_values() -> dict[str, dict[str, Any]]:
    """The defaults of every optional key, by table (for docs and the example file's test)."""
    return {"tracker": _defaults(TrackerSection), "camera": _defaults(CameraSection),
            "sync": _defaults(SyncSection)}  # fmt: skip
