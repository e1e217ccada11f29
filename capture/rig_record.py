"""A recording from a rig: camera + tracker (through the real driver) → the synchroniser → the
session recorder, with a live status line. `record_devices` (``record --config RIG.toml``) runs
the real rig — an Aurora and V4L2 cameras as `capture.rig_config` describes them — and
`capture.sim_record.record_simulated` (``record --sim``) the simulated one (its own module: the
simulated rig brings Open3D, which a real recording never loads); both run the one loop,
`record_loop`.

The tracker's driver runs in its own process (`hw.ndi.driver_process.TrackerProcess`), as in
a live run: in this one, its serial reader shares the GIL with the image encoding (and the
simulated rig's renderer), and a starved reader polls the Aurora late (a 2 s simulated
recording beside three busy processes got 408 and 432 of its ~468 samples with the driver
in-process, 469 and 468 from its own process).

Two forwarder threads (one per device) put arrivals on one queue in arrival order; this thread
feeds the synchroniser (pure logic, not thread-safe) and the recorder. The camera's ground truth
(depth, labels, and the true camera pose at the frame's exposure) is fetched as each frame
arrives and written beside it (the pose to gt/poses.tum, at the frame's sync time).

Pacing (simulated rig): ``realtime=True`` runs the camera at 25 fps on the clock (frames the
renderer cannot keep up with are lost and counted); ``realtime=False`` renders every frame as
fast as the renderer can while keeping the frames' times on the clock's grid, for renderers
slower than real time (the ray-cast knee is ~0.3 s a pair on 2 cores): the tracker runs in real
time meanwhile, and the synchroniser's buffer is sized to hold the tracker samples of the whole
lag.

Start order: the recorder is opened first (it checks that the session folder is new and creates
it), then the tracker connects and starts tracking, and only once its first sample has arrived
(and gone to the synchroniser) is the camera switched on, so that no frame is exposed before the
tracker's first sample (those could only be refused, NO_SAMPLE_BEFORE). Every frame still goes
through the synchroniser and every refusal is counted.

Stopping: under `StopSignals` (the ``record`` command), the first SIGINT (Ctrl-C) or SIGTERM
asks the loop to stop at its next turn (within half a second): the frames pending in the
synchroniser are flushed, and the session closes `complete`, its manifest saying which signal
stopped it after how many of the planned frames. A second signal interrupts at once
(`RecordingStopped`); the recorder's ``with`` still closes the session.
"""

from __future__ import annotations

import queue
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from types import FrameType, TracebackType
from typing import Any, TextIO

from capture.arrivals import Arrival, forward_frames, forward_samples
from capture.calib_files import TIME_OFFSET_YAML, load_calibration
from capture.manifest import Manifest
from capture.rig_config import CALIBRATION
from capture.rig_config import RigFile as DeviceRigConfig
from capture.session import GroundTruth, RecorderConfig, SessionRecorder, format_status
from capture.session_errors import RecordingStopped, SessionFormatError
from hw.endoscope.source import StereoFrame, StereoSource
from hw.endoscope.syscalls import Syscalls
from hw.endoscope.v4l2 import V4L2StereoSource
from hw.ndi.driver_process import TrackerProcess
from hw.ndi.errors import NdiTimeoutError, NdiUsageError
from sync.synchronizer import Synchronizer

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopSignals:
    """While installed (``with StopSignals() as stop:``, in the main thread), SIGINT and
    SIGTERM ask a recording to stop instead of killing it: the first sets `signal` (its name),
    which `record_loop` reads at every turn; a second raises `RecordingStopped` at once. The
    handlers found are put back on the way out."""

    def __init__(self) -> None:
        self.signal: str | None = None
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> StopSignals:
        self._previous = {number: signal.signal(number, self._handle) for number in STOP_SIGNALS}
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:  # fmt: skip
        for number, handler in self._previous.items():
            signal.signal(number, handler)
        self._previous = {}

    def _handle(self, number: int, frame: FrameType | None) -> None:
        name = signal.Signals(number).name
        if self.signal is not None:
            raise RecordingStopped(name)
        self.signal = name


def record_devices(
    out: str | Path,
    calibration_dir: str | Path,
    *,
    rig: DeviceRigConfig,
    seconds: float | None,
    recorder_config: RecorderConfig | None = None,
    syscalls: Syscalls | None = None,
    stop: StopSignals | None = None,
    status: TextIO | None = sys.stderr,
    status_every_s: float = 1.0,
    first_sample_timeout_s: float = 10.0,
) -> Manifest:
    """Record the real rig of `rig` (an Aurora on `rig.tracker.port`, V4L2 cameras) into `out`
    for `seconds` after the camera starts (None: until `stop` says a signal asked to stop, or
    Ctrl-C; either ends the session cleanly, and its manifest says so). `syscalls`: the kernel
    the cameras go through (tests pass a `FakeV4L2`). The effective rig configuration (defaults
    filled in, the offset used and where it came from) is saved in the session's manifest."""
    calibration_dir = Path(calibration_dir)
    calibration = load_calibration(calibration_dir)
    if calibration.T_sensor_cam is None:
        raise SessionFormatError(f"{calibration_dir}: no hand-eye (T_sensor_cam) calibration")
    offset_ns = rig.time_offset_ns(calibration.time_offset_ns)
    offset_from = (str(rig.path or "rig config") if rig.sync.time_offset_ms != CALIBRATION
                   else str(calibration_dir / TIME_OFFSET_YAML)
                   if (calibration_dir / TIME_OFFSET_YAML).is_file()
                   else f"{calibration_dir} (time_offset_ns, 0 when absent)")  # fmt: skip
    camera_period_ns = round(1e9 / rig.camera.fps)
    synchronizer = Synchronizer(
        handle=rig.tracker.handle, offset_ns=offset_ns, max_wait_ns=rig.sync.max_wait_ns,
        camera_period_ns=camera_period_ns, buffer_capacity=1024,
    )  # fmt: skip
    tracker = TrackerProcess(rig.tracker.port, rig.tracker.driver_config())
    devices = rig.camera.devices
    source = V4L2StereoSource(
        devices[0], devices[1] if len(devices) == 2 else None,
        fmt=rig.camera.capture_format(), layout=rig.camera.layout, syscalls=syscalls,
    )  # fmt: skip
    recorder = SessionRecorder(
        out, calibration.T_sensor_cam, config=recorder_config, calibration_dir=calibration_dir,
        devices={"rig_config": rig.as_dict(),
                 "tracker": {"driver": "hw.ndi.tracker", "port": rig.tracker.port,
                             "sensor_handle": rig.tracker.sensor_handle},
                 "camera": {"source": "hw.endoscope.v4l2", "devices": list(devices)}},
        settings={"sync": {"offset_ns": offset_ns, "offset_from": offset_from,
                           "max_wait_ns": synchronizer.max_wait_ns,
                           "max_gap_ns": synchronizer.max_gap_ns}},
        planned_frames=None if seconds is None else round(seconds * rig.camera.fps),
    )  # fmt: skip

    def start_camera() -> StereoSource:
        handles = [tool.handle for tool in tracker.tools]
        wanted = rig.tracker.handle
        if wanted is not None and wanted not in handles:
            where = rig.path or "rig config"
            raise NdiUsageError(f"{where}: [tracker] sensor_handle {wanted} is not a tool of "
                                f"{rig.tracker.port} (handles: {handles})")  # fmt: skip
        return source.open()

    with recorder:  # opened first: `out` is checked and created before a device is touched
        try:
            stopped = record_loop(
                tracker, synchronizer, recorder, start_camera=start_camera, seconds=seconds,
                stop=stop, status=status, status_every_s=status_every_s,
                first_sample_timeout_s=first_sample_timeout_s,
                tracker_name=f"the tracker on {rig.tracker.port}",
            )  # fmt: skip
        finally:
            source.close()
        manifest = recorder.close(stopped_by=stopped)
    if status is not None:
        print(format_status(recorder.status()), file=status, flush=True)
    return manifest


def record_loop(
    tracker: TrackerProcess,
    synchronizer: Synchronizer,
    recorder: SessionRecorder,
    *,
    start_camera: Callable[[], StereoSource],
    truth: Callable[[StereoSource, StereoFrame], GroundTruth | None] | None = None,
    seconds: float | None = None,
    stop: StopSignals | None = None,
    status: TextIO | None = sys.stderr,
    status_every_s: float = 1.0,
    first_sample_timeout_s: float = 10.0,
    tracker_name: str = "the tracker",
) -> str | None:
    """The recording loop of every rig: connect and start `tracker`, wait for its first sample,
    then `start_camera()` (an open `StereoSource`, closed by its owner), and feed every sample
    and frame, in arrival order, to `synchronizer` and `recorder` until the camera's stream ends,
    `seconds` after the camera started, or `stop` says a signal asked to stop; then flush the
    synchroniser. Returns the name of that signal (None: the recording ran its course), for the
    owner to close the recorder with. `truth(camera, frame)`: ground truth to store beside each
    frame. The tracker is closed on the way out."""
    events: queue.Queue[Arrival] = queue.Queue()
    done = threading.Event()

    def stop_asked() -> str | None:
        return None if stop is None else stop.signal

    threads: list[threading.Thread] = []
    truths: dict[int, GroundTruth | None] = {}
    stopped: str | None = None
    try:
        tracker.connect()
        tracker.start()
        deadline = time.monotonic() + first_sample_timeout_s
        first = None
        while first is None and (stopped := stop_asked()) is None:
            left = deadline - time.monotonic()
            if left <= 0:
                raise NdiTimeoutError(f"{tracker_name} delivered no sample within "
                                      f"{first_sample_timeout_s} s of TSTART")  # fmt: skip
            first = tracker.get(timeout=min(0.2, left))
        if first is not None:
            recorder.add_sample(first)
            synchronizer.on_sample(first)  # no frame is pending yet: nothing to release
            camera = start_camera()
            end_s = None if seconds is None else time.monotonic() + seconds
            threads = [threading.Thread(target=forward_frames, args=(camera, events, done, truth),
                                        name="record-camera"),
                       threading.Thread(target=forward_samples, args=(tracker, events, done),
                                        name="record-tracker")]  # fmt: skip
            for thread in threads:
                thread.start()
            last_status = time.monotonic()
            while (stopped := stop_asked()) is None and (end_s is None
                                                         or time.monotonic() < end_s):  # fmt: skip
                try:
                    kind, item, frame_truth = events.get(timeout=0.5)
                except queue.Empty:
                    kind = "idle"
                if kind == "error":
                    raise item
                if kind == "end":
                    break
                if kind == "sample":
                    recorder.add_sample(item)
                    ready = synchronizer.on_sample(item)
                elif kind == "frame":
                    ready = synchronizer.on_frame(item)
                    truths[item.sequence] = frame_truth
                else:
                    ready = []
                for synced in ready:
                    recorder.add_synced(synced, gt=truths.pop(synced.frame.sequence, None))
                if status is not None and time.monotonic() - last_status >= status_every_s:
                    last_status = time.monotonic()
                    print(format_status(recorder.status()), file=status, flush=True)
        for synced in synchronizer.flush():
            recorder.add_synced(synced, gt=truths.pop(synced.frame.sequence, None))
    finally:
        done.set()
        for thread in threads:
            thread.join()
        tracker.close()
        truths.clear()
    return stopped
