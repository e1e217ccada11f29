"""A recording from a rig: camera + tracker (through the real driver) → the synchroniser → the
session recorder, with a live status line. `record_simulated` (``record --sim``) runs the
simulated rig, `record_devices` (``record --config RIG.toml``) the real one — an Aurora and
V4L2 cameras as `capture.rig_config` describes them; both run the one loop, `record_loop`.

Two forwarder threads (one per device) put arrivals on one queue in arrival order; this thread
feeds the synchroniser (pure logic, not thread-safe) and the recorder. The camera's ground truth
(depth, labels, and the true camera pose at the frame's exposure) is fetched as each frame
arrives and written beside it (the pose to gt/poses.tum, at the frame's sync time).

Pacing: ``realtime=True`` runs the camera at 25 fps on the clock (frames the renderer cannot keep
up with are lost and counted); ``realtime=False`` renders every frame as fast as the renderer
can while keeping the frames' times on the clock's grid, for renderers slower than real time
(the ray-cast knee is ~0.3 s a pair on 2 cores): the tracker runs in real time meanwhile, and the
synchroniser's buffer is sized to hold the tracker samples of the whole lag.

Start order: the rig powers the tracker up, the driver connects and starts tracking, and only
once its first sample has arrived (and gone to the synchroniser) is the camera switched on, so
that no frame is exposed before the tracker's first sample (those could only be refused,
NO_SAMPLE_BEFORE). Every frame still goes through the synchroniser and every refusal is
counted. With ``rig_config.tracker_process`` the simulated Aurora runs in its own process, as
a real device would, instead of competing with the driver and the renderer for the GIL.
"""

from __future__ import annotations

import queue
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO

from capture.calib_files import TIME_OFFSET_YAML, load_calibration
from capture.manifest import Manifest
from capture.rig_config import CALIBRATION
from capture.rig_config import RigConfig as DeviceRigConfig
from capture.session import GroundTruth, RecorderConfig, SessionRecorder, format_status
from capture.session_errors import SessionFormatError
from hw.endoscope.errors import EndoscopeEndOfStream, EndoscopeTimeoutError
from hw.endoscope.source import StereoFrame, StereoSource
from hw.endoscope.syscalls import Syscalls
from hw.endoscope.v4l2 import V4L2StereoSource
from hw.ndi.errors import NdiTimeoutError, NdiUsageError
from hw.ndi.tracker import Tracker
from hw.sim.rig import MOTIONS, RigConfig, SimulatedRig
from sync.synchronizer import Synchronizer

# Bounds of `record --sim`'s motion options (`check_sim_motion`): what an arthroscopist does.
SIM_SPEED_MAX_MM_S = 100.0  # a fast reposition; slow inspection is ~2-10 mm/s
SIM_TRACKER_NOISE_MAX = (5.0, 5.0)  # mm, deg: ten times the Aurora's 0.5 mm / 0.3°, a bad field
# The largest `amplitude_mm` per suggested view of the knee (`hw.sim.phantom.KNEE_VIEWPOINTS`)
# whose portal sweep stays 0.5 mm clear of the tissue, for seeds 0-3 (measured with Open3D's
# RaycastingScene.compute_distance over 200 s of the sweep, rounded down): beyond it the camera
# enters the meniscus or a condyle.
SIM_AMPLITUDE_MAX_MM = (6.0, 7.0, 9.0, 3.5, 6.0, 7.5)


def check_sim_motion(
    motion: str, view: int, amplitude_mm: float, speed_mm_s: float | None,
    position_noise_mm: float, rotation_noise_deg: float,
) -> dict[str, str]:  # fmt: skip
    """What is wrong with these `RigConfig` motion and noise settings for the knee (``record
    --sim``'s bounds above), by `RigConfig` field; empty when all are good. `speed_mm_s` only
    with ``motion="sweep"`` (None: the rig's default)."""
    problems: dict[str, str] = {}
    if motion not in MOTIONS:
        problems["motion"] = f"must be one of {', '.join(MOTIONS)}"
    views = len(SIM_AMPLITUDE_MAX_MM)
    if not 0 <= view < views:
        problems["view"] = f"must be one of the knee's suggested views 0..{views - 1}"
    elif not 0 < amplitude_mm <= SIM_AMPLITUDE_MAX_MM[view]:
        limit = SIM_AMPLITUDE_MAX_MM[view]
        problems["amplitude_mm"] = (f"must be > 0 and at most {limit:g} mm at view {view} (a "
                                    "wider sweep enters the tissue)")  # fmt: skip
    if speed_mm_s is not None and motion != "sweep":
        problems["speed_mm_s"] = "only for the sweep motion (portal is a fixed slow sweep)"
    elif speed_mm_s is not None and not 0 < speed_mm_s <= SIM_SPEED_MAX_MM_S:
        problems["speed_mm_s"] = f"must be > 0 and at most {SIM_SPEED_MAX_MM_S:g} mm/s"
    max_mm, max_deg = SIM_TRACKER_NOISE_MAX
    if not 0 <= position_noise_mm <= max_mm:
        problems["position_noise_mm"] = f"position noise must be in [0, {max_mm:g}] mm"
    if not 0 <= rotation_noise_deg <= max_deg:
        problems["rotation_noise_deg"] = f"rotation noise must be in [0, {max_deg:g}] degrees"
    return problems


def sim_rig_config(
    seconds: float, *, look: str = "printed", seed: int = 0, realtime: bool = False,
    **overrides: Any,
) -> RigConfig:  # fmt: skip
    """The rig `arthromap record --sim` records: `seconds` of camera frames (25 fps), one
    ray-casting thread (a core left to the tracker and the writers on 2-core machines), the
    simulated Aurora in its own process; `overrides`: other `RigConfig` fields."""
    values: dict[str, Any] = dict(
        look=look, seed=seed, realtime=realtime, n_frames=round(seconds * 25.0),
        camera_queue_size=64, truth_history=256, render_threads=1, tracker_process=True,
    )  # fmt: skip
    values.update(overrides)
    return RigConfig(**values)


def record_simulated(
    out: str | Path,
    calibration_dir: str | Path,
    *,
    rig_config: RigConfig,
    recorder_config: RecorderConfig | None = None,
    make_rig: Callable[[RigConfig], SimulatedRig] = SimulatedRig,
    status: TextIO | None = sys.stderr,
    status_every_s: float = 1.0,
    first_sample_timeout_s: float = 10.0,
) -> Manifest:
    """Record `rig_config.n_frames` camera frames of the simulated rig into `out`; the camera
    starts once the tracker has delivered its first sample (within `first_sample_timeout_s`)."""
    if rig_config.n_frames is None:
        raise SessionFormatError("record_simulated: rig_config.n_frames must be set")
    calibration = load_calibration(calibration_dir)
    if calibration.T_sensor_cam is None:
        raise SessionFormatError(f"{calibration_dir}: no hand-eye (T_sensor_cam) calibration")
    rig = make_rig(rig_config)
    lag_s = rig_config.n_frames / rig_config.fps * (1 if rig_config.realtime else 20)
    synchronizer = Synchronizer(
        handle=rig.sensor_handle,
        offset_ns=calibration.time_offset_ns,
        camera_period_ns=rig.truth.camera_period_ns,
        buffer_capacity=max(1024, int(lag_s * 45)),
    )
    recorder = SessionRecorder(
        out, calibration.T_sensor_cam, config=recorder_config, calibration_dir=calibration_dir,
        devices={"simulated_rig": rig_config.as_dict(), "tracker": {"driver": "hw.ndi.tracker",
                 "sensor_handle": rig.sensor_handle}, "camera": {"source": "hw.endoscope.sim"}},
        settings={"sync": {"offset_ns": calibration.time_offset_ns,
                           "max_wait_ns": synchronizer.max_wait_ns,
                           "max_gap_ns": synchronizer.max_gap_ns}},
    )  # fmt: skip
    rig.open(camera=False)
    with rig, recorder:
        record_loop(
            Tracker(rig.tracker_path), synchronizer, recorder, start_camera=rig.start_camera,
            truth=_sim_truth, status=status, status_every_s=status_every_s,
            first_sample_timeout_s=first_sample_timeout_s, tracker_name="the simulated tracker",
        )  # fmt: skip
    if status is not None:
        print(format_status(recorder.status()), file=status, flush=True)
    return recorder.close()


def record_devices(
    out: str | Path,
    calibration_dir: str | Path,
    *,
    rig: DeviceRigConfig,
    seconds: float | None,
    recorder_config: RecorderConfig | None = None,
    syscalls: Syscalls | None = None,
    status: TextIO | None = sys.stderr,
    status_every_s: float = 1.0,
    first_sample_timeout_s: float = 10.0,
) -> Manifest:
    """Record the real rig of `rig` (an Aurora on `rig.tracker.port`, V4L2 cameras) into `out`
    for `seconds` after the camera starts (None: until Ctrl-C, which ends the session cleanly).
    `syscalls`: the kernel the cameras go through (tests pass a `FakeV4L2`). The effective rig
    configuration (defaults filled in, the offset used and where it came from) is saved in the
    session's manifest."""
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
    tracker = Tracker(rig.tracker.port, rig.tracker.driver_config())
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
    )  # fmt: skip

    def start_camera() -> StereoSource:
        handles = [tool.handle for tool in tracker.tools]
        wanted = rig.tracker.handle
        if wanted is not None and wanted not in handles:
            where = rig.path or "rig config"
            raise NdiUsageError(f"{where}: [tracker] sensor_handle {wanted} is not a tool of "
                                f"{rig.tracker.port} (handles: {handles})")  # fmt: skip
        return source.open()

    with recorder:
        try:
            record_loop(
                tracker, synchronizer, recorder, start_camera=start_camera, seconds=seconds,
                stop_on_interrupt=True, status=status, status_every_s=status_every_s,
                first_sample_timeout_s=first_sample_timeout_s,
                tracker_name=f"the tracker on {rig.tracker.port}",
            )  # fmt: skip
        finally:
            source.close()
    if status is not None:
        print(format_status(recorder.status()), file=status, flush=True)
    return recorder.close()


def _sim_truth(camera: StereoSource, frame: StereoFrame) -> GroundTruth | None:
    try:
        return GroundTruth.from_frame_truth(camera.truth(frame.sequence))  # type: ignore[attr-defined]
    except KeyError:
        return None


def record_loop(
    tracker: Tracker,
    synchronizer: Synchronizer,
    recorder: SessionRecorder,
    *,
    start_camera: Callable[[], StereoSource],
    truth: Callable[[StereoSource, StereoFrame], GroundTruth | None] | None = None,
    seconds: float | None = None,
    stop_on_interrupt: bool = False,
    status: TextIO | None = sys.stderr,
    status_every_s: float = 1.0,
    first_sample_timeout_s: float = 10.0,
    tracker_name: str = "the tracker",
) -> None:
    """The recording loop of every rig: connect and start `tracker`, wait for its first sample,
    then `start_camera()` (an open `StereoSource`, closed by its owner), and feed every sample
    and frame, in arrival order, to `synchronizer` and `recorder` until the camera's stream ends,
    `seconds` after the camera started, or (``stop_on_interrupt``) Ctrl-C; then flush the
    synchroniser. `truth(camera, frame)`: ground truth to store beside each frame. The tracker is
    closed on the way out; the recorder is left open for its owner to close."""
    events: queue.Queue[tuple[str, Any, Any]] = queue.Queue()
    stop = threading.Event()

    def camera_reader(camera: StereoSource) -> None:
        try:
            while not stop.is_set():
                try:
                    frame = camera.read(timeout=0.2)
                except EndoscopeTimeoutError:
                    continue
                except EndoscopeEndOfStream:
                    break
                events.put(("frame", frame, None if truth is None else truth(camera, frame)))
            events.put(("end", None, None))
        except BaseException as exc:
            events.put(("error", exc, None))

    def tracker_reader() -> None:
        try:
            while not stop.is_set():
                sample = tracker.get(timeout=0.1)
                if sample is not None:
                    events.put(("sample", sample, None))
        except BaseException as exc:
            events.put(("error", exc, None))

    threads: list[threading.Thread] = []
    truths: dict[int, GroundTruth | None] = {}
    try:
        tracker.connect()
        tracker.start()
        first = tracker.get(timeout=first_sample_timeout_s)
        if first is None:
            raise NdiTimeoutError(f"{tracker_name} delivered no sample within "
                                  f"{first_sample_timeout_s} s of TSTART")  # fmt: skip
        recorder.add_sample(first)
        synchronizer.on_sample(first)  # no frame is pending yet: nothing to release
        camera = start_camera()
        end_s = None if seconds is None else time.monotonic() + seconds
        threads = [threading.Thread(target=camera_reader, args=(camera,), name="record-camera"),
                   threading.Thread(target=tracker_reader, name="record-tracker")]  # fmt: skip
        for thread in threads:
            thread.start()
        last_status = time.monotonic()
        try:
            while end_s is None or time.monotonic() < end_s:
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
        except KeyboardInterrupt:
            if not stop_on_interrupt:
                raise
        for synced in synchronizer.flush():
            recorder.add_synced(synced, gt=truths.pop(synced.frame.sequence, None))
    finally:
        stop.set()
        for thread in threads:
            thread.join()
        tracker.close()
        truths.clear()
