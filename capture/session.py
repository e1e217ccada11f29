"""The session recorder: raw frames, raw tracker samples and synchronised poses, crash-safe.

Owner's view::

    with SessionRecorder(out, T_sensor_cam, calibration_dir=calib, devices=...) as rec:
        rec.add_sample(tool_sample)                  # every raw tracker sample (tracker.csv)
        rec.add_synced(synced_frame, gt=truth)       # or add_frame(frame, t_ns, T_world_sensor)
        print(format_status(rec.status()))
    # leaving the block closes: complete, or interrupted with the reason of a failure
    # (an interrupt, Ctrl-C: complete, with how it was stopped)

Writing is off the capture path: `add_frame` only enqueues (a bounded queue, `queue_frames`
deep); `writer_threads` threads encode PNGs (low compression), write each file under a
temporary name, fsync and rename it, and then *commit* frames in index order: the checksum rows,
an fsync of the image folders, then the frames.csv / sync.csv / poses.tum rows and, for frames
with ground truth, the gt/poses.tum row (last, so that after a SIGKILL a gt row always has its
frame's sync row; after a power loss the reader leaves out rows past the indexed frames). So a
row exists only for a frame whose files are complete on disk, and a SIGKILL (or, with
`durable`, a power loss) at any instant leaves every indexed frame readable; a torn last line
is ignored by every reader. Each left PNG also carries its own row (a tEXt chunk, with the true
pose when there is one) so that `repair` can index frames whose row was never written.

Back-pressure is visible (`status().queue_depth`); when the queue stays full for `block_s`
`add_frame` raises `RecorderBehindError` rather than dropping a frame. A write error, a full
disk (or less than `min_free_bytes` left) stops the recording: the error is kept, raised by the
next `add_*` call and reported by `status()`, and `close()` marks the manifest interrupted with
the reason; every frame `add_frame` accepted is then either indexed or counted in the
manifest's `settings.frames_lost_on_failure`. tracker.csv is fsynced (with `durable`) at least
every `sync_interval_s` by `add_sample` itself, so that a camera stall does not hold back its
durability. A recording never overwrites: `open()` checks its inputs (the calibration folder)
and refuses an existing, non-empty folder (or a symbolic link) before it creates anything.

A recording ended by a stop signal (``close(stopped_by="SIGINT")``, or a `KeyboardInterrupt`
leaving the ``with`` block) is `complete` — every frame accepted is indexed, the digests are
taken — and says so: its reason reads "stopped early by SIGINT: 11 of 750 planned frames
recorded" (`planned_frames`: how many the owner meant to record; None: until stopped), and
``settings.stopped`` holds the same as data (`RecordingStop`, read back by `recording_stop`).

Lifecycle: created --open()--> recording --close()--> closing --> closed. `close()` ends in
`closed` whatever happens on the way: a fault it can work around (a file it cannot read back
for its digest, a failed fsync) makes the manifest `interrupted` with the reason; one it cannot
(the final manifest cannot be written, a writer thread stuck past `close_timeout_s`) is raised,
and raised again by every later `close()`, which never returns a stale manifest. A stuck
writer is named in the error and in the (interrupted) manifest, and the session's files are
not closed under it: the last writer to finish closes them. A recorder still recording when
the interpreter exits is closed then, `interrupted` with the reason (its writers are daemon
threads, so a forgotten `close()` never hangs the exit).
"""

from __future__ import annotations

import atexit
import collections
import contextlib
import dataclasses
import datetime
import hashlib
import json
import queue
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from arthromap import __version__
from capture import layout
from capture.diskio import DiskIO
from capture.manifest import Counts, FileDigest, Manifest, write_manifest
from capture.session_errors import (
    DiskWriteError,
    RecorderBehindError,
    SessionExistsError,
    SessionFormatError,
    SessionUsageError,
    WriterStuckError,
    stop_signal,
)
from hw.endoscope.source import LAYOUTS, StereoFrame
from hw.ndi.sample import ToolSample

_NOT_CLOSED = "the program exited without closing the recorder"
STOPPED = "stopped"  # the key, in the manifest's settings, of how a stop signal ended it


@dataclass(frozen=True)
class RecorderConfig:
    """Every setting of the recorder, with its default (saved in the manifest).

    `writer_threads` encode and write frames; `queue_frames` frames may wait for them;
    `add_frame` waits up to `block_s` on a full queue before refusing (`RecorderBehindError`).
    `png_compression` 0-9 (1: fast, ~2× smaller than raw) and zlib's `png_strategy`
    (`capture.layout.PNG_STRATEGIES`; "huffman": as small as "default" at 2-3× less CPU on
    endoscope images, the capture headroom of `bench/capture.py`). When `store_behind_frames`
    frames wait for the writers (0: never), the frames taken then are PNG-stored without
    compression (zlib level 0: as lossless, ~1.7× larger, ~4× cheaper to write) until fewer
    wait, so that a slow hour of the machine costs disk space rather than frames; the
    manifest's ``image.stored_uncompressed`` counts them. `durable`: fsync files and
    folders (power-loss safety); index files are fsynced every `sync_interval_s`, the manifest
    rewritten every `manifest_interval_s`. The recording stops when less than `min_free_bytes`
    are free. Ground truth is kept for `gt_eyes`, depth as uint16 PNG in 1/`depth_units_per_mm`
    mm (a depth beyond that range is written as 0, invalid). `close()` waits up to
    `close_timeout_s` for the writers to finish the queued frames before it reports them stuck.
    """

    writer_threads: int = 3  # two cores encode while a third waits on its fsync
    queue_frames: int = 32
    block_s: float = 1.0
    png_compression: int = 1
    png_strategy: str = "huffman"
    store_behind_frames: int = 8
    durable: bool = True
    sync_interval_s: float = 1.0
    manifest_interval_s: float = 2.0
    min_free_bytes: int = 64 * 1024 * 1024
    gt_eyes: tuple[str, ...] = ("left",)
    depth_units_per_mm: int = 256
    close_timeout_s: float = 60.0

    def __post_init__(self) -> None:
        checks = {
            "writer_threads": self.writer_threads >= 1,
            "queue_frames": self.queue_frames >= 1,
            "block_s": self.block_s >= 0,
            "png_compression": 0 <= self.png_compression <= 9,
            "png_strategy": self.png_strategy in layout.PNG_STRATEGIES,
            "store_behind_frames": self.store_behind_frames >= 0,
            "sync_interval_s": self.sync_interval_s >= 0,
            "manifest_interval_s": self.manifest_interval_s >= 0,
            "min_free_bytes": self.min_free_bytes >= 0,
            "gt_eyes": set(self.gt_eyes) <= set(layout.EYES),
            "depth_units_per_mm": 1 <= self.depth_units_per_mm <= 1000,
            "close_timeout_s": self.close_timeout_s > 0,
        }
        for name, ok in checks.items():
            if not ok:
                raise SessionUsageError(f"RecorderConfig.{name}: bad value {getattr(self, name)!r}")

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> RecorderConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise SessionUsageError(
                f"RecorderConfig: unknown keys {unknown}; known {sorted(known)}"
            )
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})

    def as_dict(self) -> dict[str, Any]:
        return {
            k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()
        }


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """Ground truth of one frame: depth (float32 mm, 0 = invalid) and labels (uint8 classes) by
    eye, and `T_world_cam`, the true pose (4×4 float64, mm) of the raw left camera (`cam`, not
    `rect`) at the frame's true exposure, or None. The recorder writes the pose to
    gt/poses.tum at the frame's sync time, beside the synchronised pose of poses.tum."""

    depth_mm: dict[str, np.ndarray] = field(default_factory=dict)
    labels: dict[str, np.ndarray] = field(default_factory=dict)
    T_world_cam: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.T_world_cam is None:
            return
        T = np.asarray(self.T_world_cam, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not np.allclose(T[3], [0, 0, 0, 1]):
            raise SessionUsageError(
                f"GroundTruth.T_world_cam must be a finite 4×4 transform, got {self.T_world_cam!r}"
            )
        object.__setattr__(self, "T_world_cam", T)

    @classmethod
    def from_frame_truth(cls, truth: Any) -> GroundTruth:
        """From the simulated endoscope's `FrameTruth` (depth, labels and ``T_world_cam`` at
        the true exposure ``t_exposure_ns``)."""
        return cls(
            depth_mm={"left": truth.left_depth_mm, "right": truth.right_depth_mm},
            labels={"left": truth.left_labels, "right": truth.right_labels},
            T_world_cam=truth.T_world_cam,
        )


@dataclass(frozen=True)
class RecordingStop:
    """How a stop signal ended a recording (the manifest's ``settings.stopped``): the `signal`
    (SIGINT, SIGTERM), the frames planned (None: it was to run until stopped) and those
    recorded, all indexed. `early`: it stopped short of the plan."""

    signal: str
    planned_frames: int | None
    recorded_frames: int

    @property
    def early(self) -> bool:
        return self.planned_frames is not None and self.recorded_frames < self.planned_frames

    def describe(self) -> str:
        if not self.early:
            plan = ("it was to record until stopped" if self.planned_frames is None
                    else f"of {self.planned_frames} planned")  # fmt: skip
            return f"stopped by {self.signal} after {self.recorded_frames} frames ({plan})"
        return (f"stopped early by {self.signal}: {self.recorded_frames} of "
                f"{self.planned_frames} planned frames recorded")  # fmt: skip

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _is_count(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def recording_stop(manifest: Manifest, session: str | Path) -> RecordingStop | None:
    """The `RecordingStop` in `manifest` (of the session folder `session`), or None when no
    signal stopped the recording; a `SessionFormatError` naming the field when it is not one."""
    value = manifest.settings.get(STOPPED)
    if value is None:
        return None
    keys = [f.name for f in dataclasses.fields(RecordingStop)]
    good = isinstance(value, dict) and sorted(value) == sorted(keys)
    if good:
        planned = value["planned_frames"]
        good = (isinstance(value["signal"], str) and _is_count(value["recorded_frames"])
                and (planned is None or _is_count(planned)))  # fmt: skip
    if not good:
        raise SessionFormatError(
            f"{Path(session) / layout.MANIFEST}: field settings.{STOPPED}: expected "
            f"{{signal: name, planned_frames: count or null, recorded_frames: count}}, got "
            f"{value!r:.80}"
        )
    return RecordingStop(**{key: value[key] for key in keys})


@dataclass(frozen=True)
class RecorderStatus:
    """A snapshot for the status line. `frames` are committed (indexed); `queue_depth` frames
    wait for the writers; `behind` is set once the queue has been full; `failure` is the
    message of the error that stopped the recording."""

    elapsed_s: float
    frames: int
    fps: float
    tracker_samples: int
    tracker_hz: float
    dropped: int
    refused: int
    queue_depth: int
    queue_capacity: int
    disk_free_bytes: int | None
    behind: bool
    failure: str | None


def format_status(status: RecorderStatus) -> str:
    free = "?" if status.disk_free_bytes is None else f"{status.disk_free_bytes / 2**30:.1f} GiB"
    line = (
        f"{status.elapsed_s:7.1f} s  frames {status.frames} ({status.fps:.1f} fps)  "
        f"tracker {status.tracker_hz:.1f} Hz  drops {status.dropped}  refused {status.refused}  "
        f"queue {status.queue_depth}/{status.queue_capacity}  disk {free} free"
    )
    if status.behind:
        line += "  WRITERS BEHIND"
    if status.failure:
        line += f"  STOPPED: {status.failure}"
    return line


@dataclass(eq=False)
class _Job:
    index: int
    frame: StereoFrame
    t_ns: int
    T_world_cam: np.ndarray | None
    reason: str
    gt: GroundTruth | None


def _utc_now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="milliseconds")


class SessionRecorder:
    """See the module docstring. `T_sensor_cam` (4×4, mm) is the hand-eye transform that turns
    synchronised sensor poses into camera poses; `calibration_dir` is copied into the session;
    `planned_frames`: the frames the owner means to record (None: until stopped), which a
    stopped recording's manifest compares with those recorded. `truth`: the session keeps
    ground truth (a simulated rig's): gt/ holds the depth and labels of `config.gt_eyes` and
    gt/poses.tum; without it (a real rig, ``record --sim --no-truth``) there is no gt/ folder
    at all and `add_frame` refuses ground truth."""

    def __init__(
        self,
        path: str | Path,
        T_sensor_cam: np.ndarray,
        *,
        config: RecorderConfig | None = None,
        calibration_dir: str | Path | None = None,
        devices: Mapping[str, Any] | None = None,
        settings: Mapping[str, Any] | None = None,
        planned_frames: int | None = None,
        disk: DiskIO | None = None,
        clock: Callable[[], int] = time.monotonic_ns,
        truth: bool = False,
    ) -> None:
        T = np.asarray(T_sensor_cam, dtype=np.float64)
        if T.shape != (4, 4) or not np.allclose(T[3], [0, 0, 0, 1]):
            raise SessionUsageError(f"T_sensor_cam must be a 4×4 transform, got {T!r}")
        if planned_frames is not None and not _is_count(planned_frames):
            raise SessionUsageError(
                f"planned_frames must be None or a count, got {planned_frames!r}"
            )
        self.path = Path(path)
        self.planned_frames = planned_frames
        self.T_sensor_cam = T
        self.truth = truth
        self._append_files = _APPEND_FILES + ((layout.GT_POSES_TUM,) if truth else ())
        self.config = config or RecorderConfig()
        self.calibration_dir = None if calibration_dir is None else Path(calibration_dir)
        self.disk = disk or DiskIO(durable=self.config.durable)
        self.clock = clock
        self._devices = dict(devices or {})
        self._settings = dict(settings or {})
        self._state = "created"
        self._queue: queue.Queue[_Job | None] = queue.Queue(self.config.queue_frames)
        self._threads: list[threading.Thread] = []
        self._fds: dict[str, int] = {}
        self._commit_lock = threading.Lock()
        self._tracker_lock = threading.Lock()
        self._manifest_lock = threading.Lock()
        self._done: dict[int, tuple[_Job, list[tuple[str, int, str]]]] = {}
        self._next_index = 0
        self._next_commit = 0
        self._failure: BaseException | None = None
        self._behind = False
        self._manifest = Manifest()
        self._counts = Counts()
        self._refused: collections.Counter[str] = collections.Counter()
        self._commit_times: collections.deque[int] = collections.deque(maxlen=64)
        self._sample_times: collections.deque[int] = collections.deque(maxlen=128)
        self._last_sync_ns = 0
        self._last_manifest_ns = 0
        self._last_free_ns = 0
        self._free: int | None = None
        self._tracker_count = 0  # under _tracker_lock (frames' counts are under _commit_lock)
        self._last_tracker_sync_ns = 0  # under _tracker_lock
        self._writers_lock = threading.Lock()
        self._writers_live: set[str] = set()  # writers not yet finished, under _writers_lock
        self._fds_orphaned = False  # close() left the fds to the last writer (_writers_lock)
        self._close_error: BaseException | None = None  # what a failed close() raised
        self._gt_poses = 0  # rows of gt/poses.tum, under _commit_lock
        self._stored_uncompressed = 0  # frames written at zlib level 0, under _commit_lock
        self._dirs: list[Path] = []

    # -- lifecycle ----------------------------------------------------------------------------
    def open(self) -> SessionRecorder:
        if self._state != "created":
            raise SessionUsageError(f"{self.path}: open() on a recorder that is {self._state}")
        if self.calibration_dir is not None and not self.calibration_dir.is_dir():
            raise SessionUsageError(f"{self.calibration_dir}: calibration folder not found")
        if self.path.is_symlink():
            raise SessionExistsError(
                f"{self.path}: a symbolic link; a recording never writes through one"
            )
        if self.path.exists() and (not self.path.is_dir() or any(self.path.iterdir())):
            raise SessionExistsError(
                f"{self.path}: exists and is not empty; a recording never overwrites a session"
            )
        self._state = "recording"
        try:
            self._create()
        except OSError as exc:
            self._state = "closed"
            self._close_fds()
            raise DiskWriteError(
                f"{self.path}: cannot create the session: {exc}", exc.errno
            ) from exc
        except BaseException:
            self._state = "closed"
            self._close_fds()
            raise
        self._threads = [
            threading.Thread(target=self._writer, name=f"session-writer-{i}", daemon=True)
            for i in range(self.config.writer_threads)
        ]
        self._writers_live = {thread.name for thread in self._threads}
        for thread in self._threads:
            thread.start()
        atexit.register(self._close_at_exit)
        return self

    def _close_at_exit(self) -> None:
        with contextlib.suppress(Exception):  # nothing left to report it to
            self.close(reason=_NOT_CLOSED)

    def _create(self) -> None:
        path = self.path
        path.mkdir(parents=True, exist_ok=True)
        self._dirs = [path / eye for eye in layout.EYES] + [path / layout.PACKED_DIR]
        for eye in self.config.gt_eyes if self.truth else ():
            self._dirs += [
                path / layout.GT_DIR / eye / "depth",
                path / layout.GT_DIR / eye / "labels",
            ]
        for folder in self._dirs:
            folder.mkdir(parents=True, exist_ok=False)
        if self.truth:
            (path / layout.GT_DIR).mkdir(exist_ok=True)
        calibration = self._copy_calibration()
        heads = {
            layout.FRAMES_CSV: ",".join(layout.FRAME_COLUMNS),
            layout.SYNC_CSV: ",".join(layout.SYNC_COLUMNS),
            layout.POSES_TUM: layout.POSES_TUM_HEADER,
            layout.TRACKER_CSV: ",".join(layout.TRACKER_COLUMNS),
            layout.CHECKSUMS_CSV: ",".join(layout.CHECKSUM_COLUMNS),
            layout.GT_POSES_TUM: layout.GT_POSES_TUM_HEADER,
        }
        for name in self._append_files:
            self._fds[name] = self.disk.open_append(path / name)
            self.disk.write_all(self._fds[name], (heads[name] + "\n").encode())
        if self.truth:  # gt/poses.tum's entry (the session's: below)
            self.disk.fsync_dir(path / layout.GT_DIR)
        now = self.clock()
        self._manifest = Manifest(
            software={"name": "arthromap", "version": __version__,
                      "python": sys.version.split()[0], "opencv": cv2.__version__},
            devices=self._devices,
            settings={"recorder": self.config.as_dict(),
                      "T_sensor_cam": self.T_sensor_cam.tolist(), **self._settings},
            calibration_source=None if self.calibration_dir is None else str(self.calibration_dir),
            calibration=calibration,
            started_utc=_utc_now(),
            t_start_ns=now,
            image={"format": "png", "png_compression": self.config.png_compression,
                   "png_strategy": self.config.png_strategy, "color": "bgr8",
                   "mjpg": "kept as sent: <eye>/NNNNNN.jpg, or stereo/NNNNNN.jpg from one device"},
            gt=None,
        )  # fmt: skip
        self._last_manifest_ns = self._last_sync_ns = self._last_tracker_sync_ns = now
        write_manifest(path, self._manifest, self.disk)

    def _copy_calibration(self) -> dict[str, FileDigest]:
        digests: dict[str, FileDigest] = {}
        target = self.path / layout.CALIBRATION_DIR
        target.mkdir()
        if self.calibration_dir is None:
            return digests
        for source in sorted(self.calibration_dir.rglob("*")):
            if not source.is_file() or source.is_symlink():
                continue
            rel = source.relative_to(self.calibration_dir)
            data = source.read_bytes()
            (target / rel).parent.mkdir(parents=True, exist_ok=True)
            self.disk.write_file_atomic(target / rel, data)
            digests[rel.as_posix()] = FileDigest(len(data), hashlib.sha256(data).hexdigest())
        self.disk.fsync_dir(target)
        return digests

    def close(self, reason: str | None = None, *, stopped_by: str | None = None) -> Manifest:
        """Finish: wait for the writers, fsync, and write the final manifest — `complete`, or
        `interrupted` with `reason` (or the failure's message) — and return it. `stopped_by`:
        the signal that ended the recording (SIGINT, SIGTERM), kept as a `RecordingStop` (and,
        without another reason, as the reason); the session stays complete. Idempotent: a
        later call returns the same manifest, or raises again what the first one raised (a
        `DiskWriteError` when the final manifest could not be written, a `WriterStuckError`
        naming a writer thread that did not finish within `close_timeout_s`)."""
        if self._state == "closed" and self._close_error is not None:
            raise self._close_error
        if self._state == "closing":
            raise SessionUsageError(f"{self.path}: close() while another close() is running")
        if self._state != "recording":
            return self._manifest
        self._state = "closing"
        atexit.unregister(self._close_at_exit)
        try:
            self._manifest = self._finish(reason, stopped_by)
        except BaseException as exc:
            self._close_error = exc
            raise
        finally:
            self._state = "closed"
        return self._manifest

    def _finish(self, reason: str | None, stopped_by: str | None) -> Manifest:
        stuck = self._stop_writers()
        errors = [str(error) for error in (self._failure, stuck) if error is not None]
        if errors:
            state, why = "interrupted", "; ".join(dict.fromkeys(errors))
        else:
            state, why = ("complete" if reason is None else "interrupted"), reason
        files: dict[str, FileDigest] = {}
        if stuck is None:  # the files are ours alone now
            try:
                for fd in self._fds.values():
                    self.disk.fsync(fd)
                self.disk.fsync_dir(self.path)
            except OSError as exc:
                state, why = "interrupted", why or f"fsync failed: {exc}"
            self._close_fds()
            if state == "complete":
                try:
                    files = {name: _digest(self.path / name) for name in self._append_files}
                except OSError as exc:
                    state, why = "interrupted", f"the files' digests could not be taken: {exc}"
        # a stuck writer may hold the lock, stuck in a system call: then counts are not moving
        locked = self._commit_lock.acquire(timeout=self.config.close_timeout_s)
        try:
            stop = None
            if stopped_by is not None:
                stop = RecordingStop(stopped_by, self.planned_frames, self._counts.frames)
                why = why or stop.describe()
            manifest = self._snapshot(state=state, reason=why, stopped_utc=_utc_now(),
                                      t_stop_ns=self.clock(), files=files, stop=stop)  # fmt: skip
        finally:
            if locked:
                self._commit_lock.release()
        try:
            with self._manifest_lock:
                write_manifest(self.path, manifest, self.disk)
        except OSError as exc:
            raise DiskWriteError(
                f"{self.path}: the final manifest could not be written ({exc}); the frames are "
                "kept: run `arthromap dataset repair` on it",
                exc.errno,
            ) from exc
        if stuck is not None:
            self._manifest = manifest
            raise stuck
        return manifest

    def _stop_writers(self) -> WriterStuckError | None:
        """Send the writers the stop token (they finish the queued frames first) and wait for
        them up to `close_timeout_s`; the error naming those still running, or None. A stuck
        writer stops the recording (what it or the others write later is never indexed) and
        is left the session's files to close when it ends."""
        timeout_s = self.config.close_timeout_s
        deadline = time.monotonic() + timeout_s
        try:
            self._queue.put(None, timeout=timeout_s)
            token_sent = True
        except queue.Full:  # no writer took a frame for close_timeout_s
            token_sent = False
        for thread in self._threads:
            thread.join(max(0.0, deadline - time.monotonic()))
        with self._writers_lock:
            live = sorted(self._writers_live)
            self._fds_orphaned = bool(live)
        if not live:
            return None
        error = WriterStuckError(
            f"{self.path}: writer thread {', '.join(live)} did not finish within {timeout_s:g} "
            "s of close() (a hung disk?); the session is interrupted, its files stay open until "
            "that thread ends, and the frames not yet indexed are lost"
        )
        self._fail(error)
        if not token_sent:  # make room for the token: the queued frames are lost anyway
            with contextlib.suppress(queue.Empty):
                while True:
                    self._queue.get_nowait()
            self._queue.put_nowait(None)
        return error

    def _close_fds(self) -> None:
        fds, self._fds = self._fds, {}
        for fd in fds.values():
            with contextlib.suppress(OSError):
                self.disk.close(fd)

    def __enter__(self) -> SessionRecorder:
        return self if self._state == "recording" else self.open()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: object) -> None:  # fmt: skip
        if exc is None:
            self.close()
        elif isinstance(exc, KeyboardInterrupt):  # Ctrl-C: what was recorded is complete
            self.close(stopped_by=stop_signal(exc))
        else:
            self.close(reason=f"{type(exc).__name__}: {exc}")

    @property
    def failure(self) -> BaseException | None:
        return self._failure

    # -- producer side ------------------------------------------------------------------------
    def _check_recording(self) -> None:
        if self._failure is not None:
            raise self._failure
        if self._state != "recording":
            raise SessionUsageError(f"{self.path}: the recorder is {self._state}")

    def add_sample(self, sample: ToolSample) -> None:
        """Append one raw tracker sample to tracker.csv (a line write: microseconds). With
        `durable`, tracker.csv is also fsynced here once every `sync_interval_s` (of `clock`),
        so that its samples become durable even while no frame commits (a camera stall)."""
        self._check_recording()
        line = layout.tracker_line(sample).encode()
        with self._tracker_lock:
            fd = self._fds[layout.TRACKER_CSV]
            try:
                self.disk.write_all(fd, line)
                self._tracker_count += 1
                self._sample_times.append(sample.t_ns)
                now = self.clock()
                if now - self._last_tracker_sync_ns >= self.config.sync_interval_s * 1e9:
                    self._last_tracker_sync_ns = now
                    self.disk.fsync(fd)
            except OSError as exc:
                message = f"{self.path / layout.TRACKER_CSV}: write failed: {exc}"
                self._fail(DiskWriteError(message, exc.errno))
                raise self._failure from exc  # type: ignore[misc]

    def add_frame(
        self,
        frame: StereoFrame,
        t_ns: int | None = None,
        T_world_sensor: np.ndarray | None = None,
        reason: object = "OK",
        gt: GroundTruth | None = None,
    ) -> int:
        """Queue one frame with its synchronised sensor pose at common-clock time `t_ns`
        (None: the frame's receipt time) or None with the refusal `reason`; its index. The
        arrays are checked here (`SessionUsageError` naming the field, its shape and dtype):
        uint8 BGR eyes (H, W, 3) of one shape, a finite 4×4 pose, and ground truth (H, W) of
        the frame's size, depth floating-point mm and labels uint8. A frame with `encoded`
        JPEGs (an MJPG camera's) is stored as those bytes (``.jpg``), any other as PNG."""
        self._check_recording()
        if gt is not None and not self.truth:
            raise SessionUsageError(f"{self.path}: add_frame: ground truth given for frame "
                                    f"{self._next_index}, but the session keeps none (a "
                                    "recorder opened with truth=False has no gt/)")  # fmt: skip
        _check_arrays(frame, T_world_sensor, gt)
        reason_name = getattr(reason, "name", str(reason))
        if T_world_sensor is None and reason_name == "OK":
            raise SessionUsageError("add_frame: no pose, but reason is OK")
        T_world_cam = None
        if T_world_sensor is not None:
            T_world_cam = np.asarray(T_world_sensor, dtype=np.float64) @ self.T_sensor_cam
            reason_name = "OK"
        job = _Job(self._next_index, frame, frame.t_ns if t_ns is None else int(t_ns),
                   T_world_cam, reason_name, gt)  # fmt: skip
        try:
            self._queue.put(job, timeout=self.config.block_s)
        except queue.Full:
            self._behind = True
            raise RecorderBehindError(
                f"{self.path}: the disk cannot keep up: {self.config.queue_frames} frames have "
                f"waited for the writers for {self.config.block_s} s (frame {job.index} refused)"
            ) from None
        if self._queue.qsize() >= self.config.queue_frames:
            self._behind = True
        self._next_index += 1
        return job.index

    def add_synced(self, synced: Any, gt: GroundTruth | None = None) -> int:
        """Queue a `sync.synchronizer.SyncedFrame`."""
        return self.add_frame(synced.frame, synced.t_ns, synced.T_world_sensor, synced.reason, gt)

    # -- status -------------------------------------------------------------------------------
    def status(self) -> RecorderStatus:
        now = self.clock()
        with self._commit_lock:
            counts = self._counts_now()
            times = list(self._commit_times)
            refused = sum(self._refused.values())
        with self._tracker_lock:
            samples = list(self._sample_times)
        start = self._manifest.t_start_ns or now
        return RecorderStatus(
            elapsed_s=(now - start) / 1e9,
            frames=counts.frames,
            fps=_rate(times),
            tracker_samples=counts.tracker_samples,
            tracker_hz=_rate(samples),
            dropped=counts.dropped_frames,
            refused=refused,
            queue_depth=self._queue.qsize(),
            queue_capacity=self.config.queue_frames,
            disk_free_bytes=self._free_bytes(now),
            behind=self._behind,
            failure=None if self._failure is None else str(self._failure),
        )

    def _free_bytes(self, now: int) -> int | None:
        if now - self._last_free_ns >= 500_000_000 or self._free is None:
            self._last_free_ns = now
            try:
                self._free = self.disk.free_bytes(self.path)
            except OSError:
                self._free = None
        return self._free

    # -- the writers --------------------------------------------------------------------------
    def _fail(self, error: BaseException) -> None:
        if self._failure is None:
            self._failure = error

    def _writer(self) -> None:
        """Write and commit queued frames until the stop token; after a failure, frames are
        only taken off the queue (close() counts them as lost: accepted minus indexed)."""
        try:
            while (job := self._queue.get()) is not None:
                if self._failure is not None:
                    continue
                try:
                    self._commit(job, self._write_files(job))
                except OSError as exc:
                    message = f"{self.path}: frame {job.index}: {exc}"
                    self._fail(DiskWriteError(message, exc.errno))
                except BaseException as exc:  # a bug: stop the recording, surface it to the owner
                    self._fail(exc)
        finally:
            self._writer_done()

    def _writer_done(self) -> None:
        with self._writers_lock:
            self._writers_live.discard(threading.current_thread().name)
            last = not self._writers_live
            close_fds = last and self._fds_orphaned
        if not last:
            self._queue.put(None)  # one stop token goes round: the next writer stops too
        if close_fds:  # close() found this writer stuck and left the files to it
            self._close_fds()

    def _encode(self, image: np.ndarray) -> bytes:
        ok, buffer = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION,
                                                  self.config.png_compression])  # fmt: skip
        if not ok:
            raise SessionUsageError(f"PNG encoding failed for an image {image.shape} {image.dtype}")
        return buffer.tobytes()

    def _write_files(self, job: _Job) -> list[tuple[str, int, str]]:
        frame = job.frame
        meta = {
            "index": job.index, "t_ns": frame.t_ns, "t_device_ns": frame.t_device_ns,
            "sequence": frame.sequence, "dropped_before": frame.dropped_before,
            "sync_t_ns": job.t_ns, "reason": job.reason,
            "pose": None if job.T_world_cam is None else list(layout.pose_fields(job.T_world_cam)),
            "gt_pose": None if job.gt is None or job.gt.T_world_cam is None
            else list(layout.pose_fields(job.gt.T_world_cam)),
        }  # fmt: skip
        if frame.encoded is not None and len(frame.encoded) == 1:
            meta["layout"] = frame.layout
        blobs: list[tuple[str, bytes]] = []
        text = json.dumps(meta, separators=(",", ":"))
        level = self.config.png_compression
        behind = self.config.store_behind_frames
        if behind and self._queue.qsize() >= behind:  # the writers fall behind: store
            level = 0
        if frame.encoded is not None and len(frame.encoded) == 1:  # one device, both eyes
            blobs.append((layout.frame_relpath(layout.PACKED_DIR, job.index, ".jpg"),
                          layout.jpeg_with_text(bytes(frame.encoded[0]), text)))  # fmt: skip
        elif frame.encoded is not None:  # an MJPG camera's own bytes: kept as they came
            for eye, jpeg in zip(layout.EYES, frame.encoded, strict=True):
                blobs.append((layout.frame_relpath(eye, job.index, ".jpg"),
                              layout.jpeg_with_text(bytes(jpeg), text)))  # fmt: skip
        else:
            for eye, image in (("left", frame.left), ("right", frame.right)):
                png = layout.encode_png(
                    np.ascontiguousarray(image), level, text, self.config.png_strategy
                )
                blobs.append((layout.frame_relpath(eye, job.index), png))
            if level == 0 < self.config.png_compression:
                with self._commit_lock:
                    self._stored_uncompressed += 1
        if job.gt is not None:
            scale = self.config.depth_units_per_mm
            for eye in self.config.gt_eyes:
                depth = job.gt.depth_mm.get(eye)
                if depth is not None:
                    units = _depth_units(depth, scale)
                    blobs.append((f"gt/{eye}/depth/{job.index:06d}.png", self._encode(units)))
                labels = job.gt.labels.get(eye)
                if labels is not None:
                    labels_png = layout.encode_png(
                        np.ascontiguousarray(labels, np.uint8),
                        level,
                        strategy=self.config.png_strategy,
                    )
                    blobs.append((f"gt/{eye}/labels/{job.index:06d}.png", labels_png))
        out = []
        for rel, data in blobs:
            self.disk.write_file_atomic(self.path / rel, data)
            out.append((rel, len(data), hashlib.sha256(data).hexdigest()))
        return out

    def _commit(self, job: _Job, files: list[tuple[str, int, str]]) -> None:
        with self._commit_lock:
            self._done[job.index] = (job, files)
            ready = []
            while self._next_commit in self._done:
                ready.append(self._done.pop(self._next_commit))
                self._next_commit += 1
            if not ready:
                return
            if self._failure is not None:
                return
            self._append_rows(ready)
            now = self.clock()
            if now - self._last_sync_ns >= self.config.sync_interval_s * 1e9:
                self._last_sync_ns = now
                for fd in self._fds.values():
                    self.disk.fsync(fd)
            free = self._free_bytes(now)
            if free is not None and free < self.config.min_free_bytes:
                limit = self.config.min_free_bytes / 2**20
                raise OSError(28, f"only {free / 2**20:.0f} MiB left on the disk (the recording "
                              f"stops below {limit:.0f} MiB)")  # fmt: skip
            due = now - self._last_manifest_ns >= self.config.manifest_interval_s * 1e9
            if due:
                self._last_manifest_ns = now
                snapshot = self._snapshot()
        if due:
            with self._manifest_lock:
                if self._state == "recording":
                    write_manifest(self.path, snapshot, self.disk)

    def _append_rows(self, ready: list[tuple[_Job, list[tuple[str, int, str]]]]) -> None:
        checksums = "".join(layout.checksum_line(*f) for _, files in ready for f in files)
        self.disk.write_all(self._fds[layout.CHECKSUMS_CSV], checksums.encode())
        for folder in self._dirs:  # the renamed files are durable before their rows
            self.disk.fsync_dir(folder)
        frames, syncs, tums, gt_tums = [], [], [], []
        counts = self._counts
        poses = dropped = gt_frames = 0
        for job, files in ready:
            f = job.frame
            frames.append(layout.frame_line(job.index, f.t_ns, f.t_device_ns, f.sequence,
                                            f.dropped_before))  # fmt: skip
            syncs.append(layout.sync_line(job.index, job.t_ns, job.reason, job.T_world_cam))
            if job.T_world_cam is not None:
                tums.append(layout.tum_line(job.t_ns, job.T_world_cam))
                poses += 1
            else:
                self._refused[job.reason] += 1
            if job.gt is not None and job.gt.T_world_cam is not None:
                gt_tums.append(layout.tum_line(job.t_ns, job.gt.T_world_cam))  # same stamp
            dropped += f.dropped_before
            gt_frames += any(rel.startswith("gt/") for rel, _, _ in files)
            self._commit_times.append(f.t_ns)
        self.disk.write_all(self._fds[layout.FRAMES_CSV], "".join(frames).encode())
        self.disk.write_all(self._fds[layout.SYNC_CSV], "".join(syncs).encode())
        if tums:
            self.disk.write_all(self._fds[layout.POSES_TUM], "".join(tums).encode())
        if gt_tums:  # last: a gt row always follows its frame's sync row
            self.disk.write_all(self._fds[layout.GT_POSES_TUM], "".join(gt_tums).encode())
            self._gt_poses += len(gt_tums)
        self._counts = dataclasses.replace(
            counts, frames=counts.frames + len(ready), poses=counts.poses + poses,
            dropped_frames=counts.dropped_frames + dropped, gt_frames=counts.gt_frames + gt_frames,
        )  # fmt: skip

    def _counts_now(self) -> Counts:
        with self._tracker_lock:
            return dataclasses.replace(self._counts, tracker_samples=self._tracker_count)

    def _snapshot(self, stop: RecordingStop | None = None, **changes: Any) -> Manifest:
        gt = None
        if self._counts.gt_frames or self._gt_poses:
            gt = {"eyes": list(self.config.gt_eyes),
                  "depth_units_per_mm": self.config.depth_units_per_mm,
                  "poses": self._gt_poses > 0, "pose_frames": self._gt_poses}  # fmt: skip
        settings = dict(self._manifest.settings)
        lost = self._next_index - self._counts.frames  # accepted by add_frame, never indexed
        if self._failure is not None and lost:
            settings["frames_lost_on_failure"] = lost
        if stop is not None:
            settings[STOPPED] = stop.as_dict()
        image = dict(self._manifest.image)
        if self._stored_uncompressed:
            image["stored_uncompressed"] = self._stored_uncompressed
        return self._manifest.with_(counts=self._counts_now(), refused_poses=dict(self._refused),
                                    gt=gt, settings=settings, image=image, **changes)  # fmt: skip


# every session's append-only files (a session with truth adds gt/poses.tum)
_APPEND_FILES = (layout.FRAMES_CSV, layout.SYNC_CSV, layout.POSES_TUM, layout.TRACKER_CSV,
                 layout.CHECKSUMS_CSV)  # fmt: skip


def _described(array: np.ndarray) -> str:
    return f"{array.shape} {array.dtype}"


def _check_arrays(frame: StereoFrame, T_world_sensor: np.ndarray | None,
                  gt: GroundTruth | None) -> None:  # fmt: skip
    """`add_frame`'s boundary: a `SessionUsageError` naming the field, its shape and dtype."""
    left, right = np.asarray(frame.left), np.asarray(frame.right)
    if left.dtype != np.uint8 or left.ndim != 3 or left.shape[2] != 3:
        raise SessionUsageError(
            f"add_frame: frame.left must be a uint8 BGR image (H, W, 3), got {_described(left)}"
        )
    if right.dtype != np.uint8 or right.shape != left.shape:
        raise SessionUsageError(f"add_frame: frame.right must match frame.left, {left.shape} "
                                f"uint8, got {_described(right)}")  # fmt: skip
    if frame.encoded is not None:
        encoded = tuple(frame.encoded)
        if len(encoded) not in (1, 2) or not all(
            isinstance(b, (bytes, bytearray)) and b[:2] == b"\xff\xd8" for b in encoded
        ):
            heads = [bytes(b[:4]) if isinstance(b, (bytes, bytearray)) else type(b).__name__
                     for b in encoded]  # fmt: skip
            raise SessionUsageError("add_frame: frame.encoded must be the JPEG bytes as the "
                                    "camera sent them, (left, right) or (both eyes,), got "
                                    f"{heads!r}")  # fmt: skip
        if len(encoded) == 1 and frame.layout not in LAYOUTS:
            raise SessionUsageError(
                f"add_frame: frame.layout must say how the one JPEG packs the eyes "
                f"{LAYOUTS}, got {frame.layout!r}"
            )
    if T_world_sensor is not None:
        T = np.asarray(T_world_sensor)
        if (T.shape != (4, 4) or not np.issubdtype(T.dtype, np.number)
                or not np.all(np.isfinite(T)) or not np.allclose(T[3], [0, 0, 0, 1])):  # fmt: skip
            raise SessionUsageError(
                f"add_frame: T_world_sensor must be a finite 4×4 transform, got "
                f"{_described(T)}" + (f" {T.tolist()}" if T.shape == (4, 4) else "")
            )
    if gt is None:
        return
    size = left.shape[:2]
    for name, maps in (("depth_mm", gt.depth_mm), ("labels", gt.labels)):
        for eye, array in maps.items():
            where = f"gt.{name}[{eye!r}]"
            if eye not in layout.EYES:
                raise SessionUsageError(f"add_frame: {where}: no such eye (eyes: {layout.EYES})")
            values = np.asarray(array)
            if name == "depth_mm":
                kind, ok = "float mm", np.issubdtype(values.dtype, np.floating)
            else:
                kind, ok = "uint8", values.dtype == np.uint8
            if values.shape != size or not ok:
                raise SessionUsageError(
                    f"add_frame: {where} must be {kind} (H, W) at the frame's size {size}, "
                    f"got {_described(values)}"
                )


def _depth_units(depth_mm: np.ndarray, units_per_mm: int) -> np.ndarray:
    """Depth (mm) as uint16 PNG values in 1/`units_per_mm` mm, rounded; 0 (invalid) where the
    depth is not finite, negative, or beyond the uint16 range — never saturated to 65535."""
    scaled = np.asarray(depth_mm, np.float64) * units_per_mm + 0.5
    valid = np.isfinite(scaled) & (scaled >= 0) & (scaled < 65536)
    return np.where(valid, scaled, 0).astype(np.uint16)


def _digest(path: Path) -> FileDigest:
    data = path.read_bytes()
    return FileDigest(len(data), hashlib.sha256(data).hexdigest())


def _rate(times_ns: list[int]) -> float:
    if len(times_ns) < 2 or times_ns[-1] <= times_ns[0]:
        return 0.0
    return (len(times_ns) - 1) / ((times_ns[-1] - times_ns[0]) / 1e9)


__all__ = ["GroundTruth", "RecorderConfig", "RecorderStatus", "RecordingStop", "SessionRecorder",
           "format_status", "recording_stop"]  # fmt: skip
