"""A recording from the simulated rig: camera + tracker (through the real driver) → the
synchroniser → the session recorder, with a live status line.

Two forwarder threads (one per device) put arrivals on one queue in arrival order; this thread
feeds the synchroniser (pure logic, not thread-safe) and the recorder. The camera's ground truth
(depth, labels) is fetched as each frame arrives and written beside it.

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

from capture.calib_files import load_calibration
from capture.manifest import Manifest
from capture.session import GroundTruth, RecorderConfig, SessionRecorder, format_status
from capture.session_errors import SessionFormatError
from hw.ndi.errors import NdiTimeoutError
from hw.ndi.tracker import Tracker
from hw.sim.rig import RigConfig, SimulatedRig
from sync.synchronizer import Synchronizer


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
    events: queue.Queue[tuple[str, Any, Any]] = queue.Queue()
    stop = threading.Event()

    def camera_reader() -> None:
        try:
            assert rig.camera is not None
            for frame in rig.camera:
                try:
                    truth = GroundTruth.from_frame_truth(rig.camera.truth(frame.sequence))
                except KeyError:
                    truth = None
                events.put(("frame", frame, truth))
                if stop.is_set():
                    break
            events.put(("end", None, None))
        except BaseException as exc:
            events.put(("error", exc, None))

    def tracker_reader(tracker: Tracker) -> None:
        try:
            while not stop.is_set():
                sample = tracker.get(timeout=0.1)
                if sample is not None:
                    events.put(("sample", sample, None))
        except BaseException as exc:
            events.put(("error", exc, None))

    threads: list[threading.Thread] = []
    truths: dict[int, GroundTruth | None] = {}
    rig.open(camera=False)
    with rig, recorder:
        tracker = Tracker(rig.tracker_path)
        try:
            tracker.connect()
            tracker.start()
            first = tracker.get(timeout=first_sample_timeout_s)
            if first is None:
                raise NdiTimeoutError(f"the simulated tracker delivered no sample within "
                                      f"{first_sample_timeout_s} s of TSTART")  # fmt: skip
            recorder.add_sample(first)
            synchronizer.on_sample(first)  # no frame is pending yet: nothing to release
            rig.start_camera()
            threads = [threading.Thread(target=camera_reader, name="record-camera"),
                       threading.Thread(target=tracker_reader, args=(tracker,),
                                        name="record-tracker")]  # fmt: skip
            for thread in threads:
                thread.start()
            last_status = time.monotonic()
            while True:
                try:
                    kind, item, truth = events.get(timeout=0.5)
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
                    truths[item.sequence] = truth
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
            stop.set()
            for thread in threads:
                thread.join()
            tracker.close()
            truths.clear()
    if status is not None:
        print(format_status(recorder.status()), file=status, flush=True)
    return recorder.close()
