"""A recorded session as the devices of a live run (`replay_devices`, ``arthromap live
--replay SESSION [--speed X]``): its stereo frames (`capture.replay.ReplaySource`: their
recorded receipt times, device stamps, sequence numbers and drops) and its tracker samples
(``tracker.csv``: their recorded receipt times and frame numbers), played together at the
recorded pace scaled by `speed`, into the pipeline a live rig feeds — the synchroniser,
rectification from the session's own calibration, the sources, fusion, the chunk maps and the
report.

One clock (`ReplayClock`) maps recorded receipt times onto this host: ``host = origin_host +
(t − origin_recorded) / speed``, its origin the tracker's first recorded sample at the
replayed TSTART. Each sample is handed out, and each frame delivered, once its mapped time has
come; so the arrivals reach the synchroniser in the order and with the spacing the recorder
saw. They keep their *recorded* times (the synchroniser must see what the recorder's saw), and
the pipeline's timing figures map them onto this host (`Devices.host_ns`).

What the synchroniser does with them is what the recorder's did: the same handle, camera period,
time offset, wait and gap bounds (the session's manifest: `recorded_sync`), no advancing on the
host clock (`Devices.sync_clock` None: a recorder's synchroniser is driven by the arrivals
alone), and the camera's stream ends only once every tracker sample up to `max_wait_ns` past the
last frame has been handed out, as it had arrived before the recorder flushed. So each frame
gets the pose the recording gave it (the rows of ``sync.csv`` and ``poses.tum``, written with
9 significant digits: equal to that precision).

A simulated session with truth (gt/, and its rig in the manifest) is scored like a ``--sim``
run: the true depth, labels and pose of each frame, and the knee phantom of its look and seed.
A session without truth (a real recording, or ``record --sim --no-truth``) gets the maps and
report without scores.
"""

from __future__ import annotations

import dataclasses
import itertools
import statistics
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from capture import layout
from capture.replay import ReplaySource
from hw.endoscope.source import StereoFrame, StereoSource
from hw.ndi.sample import ToolSample
from hw.ndi.tracker import TrackerStats
from inference.live.devices import SOURCE_QUEUE, Devices, load_checked_calibration
from inference.live.errors import LiveUsageError

SYNC_SETTINGS = ("offset_ns", "max_wait_ns", "max_gap_ns")  # the manifest's settings.sync keys
# A replay's frames between the networks and fusion (`LiveConfig.fusion_queue`; a live rig's 1).
# Nobody waits on a replay's latency, and a chunk's close stalls fusion for 0.3-0.7 s here: with
# 4 frames queued, an 8 s session at load ~1 fused 184 and 187 of 197 frames at the recorded
# pace (177 and 185 with 1), at a p95 latency of 161-171 ms (125-188 with 1).
REPLAY_FUSION_QUEUE = 4
DEFAULT_MAX_WAIT_NS = 100_000_000  # `sync.synchronizer.Synchronizer`'s, for older manifests


class ReplayClock:
    """Recorded receipt times (ns) onto this host's `time.monotonic_ns`, at `speed` × the
    recorded pace; `start` sets the origin."""

    def __init__(self, speed: float) -> None:
        if not speed > 0:
            raise LiveUsageError(f"--speed must be > 0, got {speed}")
        self.speed = float(speed)
        self._origin: tuple[int, int] | None = None  # (recorded ns, host ns)

    def start(self, t_recorded_ns: int) -> None:
        self._origin = (int(t_recorded_ns), time.monotonic_ns())

    def host_ns(self, t_recorded_ns: int) -> int:
        """When the recorded time `t_recorded_ns` comes on this host."""
        if self._origin is None:
            raise LiveUsageError("ReplayClock.host_ns before start()")
        recorded, host = self._origin
        return host + round((int(t_recorded_ns) - recorded) / self.speed)

    def wait_for(self, t_recorded_ns: int, stop: threading.Event, timeout_s: float | None) -> bool:
        """Wait until `t_recorded_ns` comes (True), `timeout_s` passes or `stop` is set
        (False)."""
        remaining = (self.host_ns(t_recorded_ns) - time.monotonic_ns()) / 1e9
        if remaining <= 0:
            return True
        if timeout_s is not None and remaining > timeout_s:
            stop.wait(timeout_s)
            return False
        return not stop.wait(remaining)


@dataclass(frozen=True)
class ReplayTool:
    """A tool of the replayed tracker: its port handle."""

    handle: int


class ReplayTracker:
    """The session's tracker samples, each handed out (`get`) once its recorded receipt time
    comes on `clock`; the surface of the live tracker driver (`connect`, `tools`, `start`,
    `get`, `close`, `stats`, `port`). Samples up to the recorded time `end_ns` are handed out;
    once they all are, `passed_end` is set (the next `get` finds none left before it), and no
    later one comes, so a replay's figures are the same each time."""

    def __init__(self, samples: list[ToolSample], clock: ReplayClock, *, port: str,
                 end_ns: int) -> None:  # fmt: skip
        if not samples:
            raise LiveUsageError(f"{port}: no tracker sample to replay")
        self.samples, self.clock, self.port, self.end_ns = samples, clock, port, end_ns
        self.tools = [ReplayTool(h) for h in sorted({s.handle for s in samples})]
        self.stats = TrackerStats()
        self.priority = "replay"
        self.passed_end = threading.Event()
        self._next = 0
        self._closed = threading.Event()

    def connect(self) -> None:
        """Nothing to connect: the tools are those of the log."""

    def start(self) -> None:
        """The replayed TSTART: the clock's origin is the first sample's receipt."""
        self.clock.start(self.samples[0].t_ns)

    def get(self, timeout: float | None = None) -> ToolSample | None:
        """The next sample once its time has come; None after `timeout` s, after the last
        one, or once closed."""
        if self._next >= len(self.samples) or self.samples[self._next].t_ns > self.end_ns:
            self.passed_end.set()  # what the recorder had before it flushed is out
            self._closed.wait(timeout)
            return None
        sample = self.samples[self._next]
        if not self.clock.wait_for(sample.t_ns, self._closed, timeout):
            return None
        self._next += 1
        self.stats.samples += 1
        return sample

    def close(self) -> None:
        self._closed.set()
        self.passed_end.set()


class ReplayCamera(ReplaySource):
    """The session's frames (`ReplaySource`, read as fast as asked) each delivered once its
    recorded receipt time comes on `clock`; the stream ends after the last frame once
    `tracker_done` is set (the tracker samples the recorder had before it flushed)."""

    def __init__(self, session: Path, clock: ReplayClock, tracker_done: threading.Event) -> None:
        super().__init__(session, realtime=False, queue_size=SOURCE_QUEUE)
        self.clock, self.tracker_done = clock, tracker_done

    def _capture(self, stop: threading.Event) -> StereoFrame | None:
        frame = super()._capture(stop)
        if frame is None:
            while not stop.is_set() and not self.tracker_done.wait(0.05):
                pass
            return None
        return frame if self.clock.wait_for(frame.t_ns, stop, None) else None


@dataclass(frozen=True)
class ReplayTruth:
    """The recorded truth of one frame, as the simulated camera gives it: left-eye depth (mm,
    0 = none), labels and the true raw left camera pose (4×4, mm)."""

    left_depth_mm: np.ndarray
    left_labels: np.ndarray
    T_world_cam: np.ndarray


def recorded_sync(manifest: Any, frames: list[layout.FrameRecord], session: Path) -> dict[str, Any]:
    """The synchroniser's settings of the recording: ``offset_ns``, ``max_wait_ns``,
    ``max_gap_ns`` (the manifest's ``settings.sync``; the defaults where an older manifest
    lacks them), and ``camera_period_ns`` with where it came from (``period_from``): the
    manifest's rig (``simulated_rig.fps`` or ``rig_config.camera.fps``, as the recorder took
    it), else the frames' device stamps (median step per sequence number, taken as a whole
    frame rate)."""
    sync = manifest.settings.get("sync", {})
    settings: dict[str, Any] = {k: int(sync[k]) for k in SYNC_SETTINGS if k in sync}
    sim = manifest.devices.get("simulated_rig")
    rig = manifest.devices.get("rig_config")
    fps = None
    if isinstance(sim, dict) and "fps" in sim:
        fps, settings["period_from"] = float(sim["fps"]), "manifest devices.simulated_rig.fps"
    elif isinstance(rig, dict) and "fps" in rig.get("camera", {}):
        fps, settings["period_from"] = float(rig["camera"]["fps"]), "manifest rig_config"
    else:
        steps = [(b.t_device_ns - a.t_device_ns) / (b.sequence - a.sequence)
                 for a, b in itertools.pairwise(frames) if b.sequence > a.sequence]  # fmt: skip
        if not steps:
            raise LiveUsageError(f"{session}: too few frames to replay (the camera's period "
                                 "needs two)")  # fmt: skip
        fps = round(1e9 / statistics.median(steps))
        settings["period_from"] = f"frames.csv device stamps ({fps} fps)"
    settings["camera_period_ns"] = round(1e9 / fps)
    return settings


def replay_devices(session: str | Path, speed: float = 1.0) -> Devices:
    """The recorded `session` as a live run's devices, played at `speed` × its pace (see the
    module docstring). Checked before anything plays: a session that cannot be read, has no
    frames or tracker samples, or no hand-eye calibration is a one-line error naming it."""
    from capture.dataset import Session

    session = Path(session)
    if not (session / layout.FRAMES_CSV).is_file():
        raise LiveUsageError(f"--replay {session}: not a recorded session (no "
                             f"{layout.FRAMES_CSV})")  # fmt: skip
    recorded = Session(session)
    frames = recorded.frames
    if not frames:
        raise LiveUsageError(f"--replay {session}: no frames recorded")
    settings = recorded_sync(recorded.manifest, frames, session)
    calibration = load_checked_calibration(session / layout.CALIBRATION_DIR)
    calibration = dataclasses.replace(calibration, time_offset_ns=settings.pop(
        "offset_ns", calibration.time_offset_ns))  # fmt: skip
    period_ns, period_from = settings.pop("camera_period_ns"), settings.pop("period_from")
    clock = ReplayClock(speed)
    end_ns = frames[-1].t_ns + settings.get("max_wait_ns", DEFAULT_MAX_WAIT_NS)
    tracker = ReplayTracker(layout.read_tracker_samples(session), clock,
                            port=str(session / layout.TRACKER_CSV), end_ns=end_ns)  # fmt: skip
    camera = ReplayCamera(session, clock, tracker.passed_end)
    truth_surface = _truth_surface(recorded)
    truth = None if truth_surface is None else _truth_of(recorded)
    handle = recorded.manifest.devices.get("tracker", {}).get("sensor_handle")
    description = {"replay": {
        "session": str(session), "speed": speed, "frames": len(frames),
        "recorded_utc": recorded.manifest.started_utc, "truth": truth is not None,
        "recorded_devices": {k: v for k, v in recorded.manifest.devices.items()
                             if k != "simulated_rig"},
        "simulated_rig": recorded.manifest.devices.get("simulated_rig"),
        "synchroniser": {**settings, "offset_ns": calibration.time_offset_ns,
                         "camera_period_ns": period_ns, "period_from": period_from},
    }}  # fmt: skip

    def start_camera() -> StereoSource:
        return camera.open()

    return Devices(
        tracker=tracker, start_camera=start_camera, sensor_handle=handle,
        calibration=calibration, camera_period_ns=period_ns, description=description,
        truth=truth, truth_surface=truth_surface, closers=[camera.close, tracker.close],
        host_ns=clock.host_ns, sync_clock=None, sync=settings,
    )  # fmt: skip


def _truth_surface(recorded: Any) -> Any:
    """`Devices.truth_surface` of a simulated session with truth: the knee phantom of its
    look and seed, built when asked (None: a session without truth)."""
    from inference.fusion.offline import simulated_truth

    has_rig = isinstance(recorded.manifest.devices.get("simulated_rig"), dict)
    if recorded.manifest.gt is None or not has_rig or not recorded.has_pose_gt.any():
        return None
    return lambda: simulated_truth(recorded)


def _truth_of(recorded: Any) -> Any:
    """`Devices.truth` of a session with truth: each frame's `ReplayTruth` (None where the
    frame has none)."""
    rows = {record.sequence: row for row, record in enumerate(recorded.frames)}

    def truth(camera: StereoSource, frame: StereoFrame) -> ReplayTruth | None:
        row = rows.get(frame.sequence)
        if row is None or not recorded.has_pose_gt[row]:
            return None
        depth, labels = recorded.gt_depth_mm(row), recorded.gt_labels(row)
        if depth is None or labels is None:
            return None
        return ReplayTruth(depth, labels, recorded.T_world_cam_gt[row])

    return truth
