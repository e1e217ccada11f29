"""``arthromap record --sim``: the simulated rig (`hw.sim.rig`) recorded through the real NDI
driver, the synchroniser and the session recorder (`capture.rig_record.record_loop`), with the
bounds of its motion options.

Its own module because the simulated rig brings the knee phantom, the ray caster and Open3D:
a recording from real devices (`capture.rig_record`) never imports it.

Truth. A simulated session keeps the ground truth of every frame (gt/: depth, labels, the true
pose) and the rig's config, seed and look included, in the manifest (``devices.simulated_rig``,
from which the knee phantom is rebuilt to score maps). With ``truth=False`` (``record --sim
--no-truth``) it keeps neither: the session is laid out as a recording of real devices is
(``record --config``), with the tracker and a camera entry only, so that every reader treats it
as one.

Order: the calibration is read, the recorder opened (it checks that the session folder is new
and creates it), and only then is the rig powered up; the camera starts once the tracker has
delivered its first sample (see `capture.rig_record`).
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO

from capture.calib_files import load_calibration
from capture.manifest import Manifest
from capture.rig_record import StopSignals, record_loop
from capture.session import GroundTruth, RecorderConfig, SessionRecorder, format_status
from capture.session_errors import SessionFormatError
from hw.endoscope.source import StereoFrame, StereoSource
from hw.ndi.driver_process import TrackerProcess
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
SIM_START_MAX_S = 200.0  # the 200 s those bounds were measured over


def check_sim_motion(
    motion: str, view: int, amplitude_mm: float, speed_mm_s: float | None,
    position_noise_mm: float, rotation_noise_deg: float, start_s: float = 0.0,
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
    if not 0 <= start_s <= SIM_START_MAX_S:
        problems["start_s"] = f"must be in [0, {SIM_START_MAX_S:g}] s"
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
    stop: StopSignals | None = None,
    status: TextIO | None = sys.stderr,
    status_every_s: float = 1.0,
    first_sample_timeout_s: float = 10.0,
    truth: bool = True,
) -> Manifest:
    """Record `rig_config.n_frames` camera frames of the simulated rig into `out` (fewer when
    `stop` says a signal asked to stop: the manifest then says so); the camera starts once the
    tracker has delivered its first sample (within `first_sample_timeout_s`). `truth`: keep the
    ground truth and the rig's config (see the module docstring)."""
    if rig_config.n_frames is None:
        raise SessionFormatError("record_simulated: rig_config.n_frames must be set")
    calibration = load_calibration(calibration_dir)
    if calibration.T_sensor_cam is None:
        raise SessionFormatError(f"{calibration_dir}: no hand-eye (T_sensor_cam) calibration")
    rig = make_rig(rig_config)  # does no I/O until open()
    lag_s = rig_config.n_frames / rig_config.fps * (1 if rig_config.realtime else 20)
    synchronizer = Synchronizer(
        handle=rig.sensor_handle,
        offset_ns=calibration.time_offset_ns,
        camera_period_ns=rig.truth.camera_period_ns,
        buffer_capacity=max(1024, int(lag_s * 45)),
    )
    recorder = SessionRecorder(
        out, calibration.T_sensor_cam, config=recorder_config, calibration_dir=calibration_dir,
        devices=_devices(rig_config, rig.sensor_handle, truth), truth=truth,
        settings={"sync": {"offset_ns": calibration.time_offset_ns,
                           "max_wait_ns": synchronizer.max_wait_ns,
                           "max_gap_ns": synchronizer.max_gap_ns}},
        planned_frames=rig_config.n_frames,
    )  # fmt: skip
    # the driver's process starts before the rig's time zero: the camera's first frame is then
    # as early in the motion as with a driver in this process (the motion's timed events, a
    # sensor out of the field say, stay in the recording)
    tracker = TrackerProcess("the simulated Aurora's pty")
    with recorder, contextlib.closing(tracker):  # `out` is checked and created first
        tracker.spawn()
        with rig.open(camera=False):
            tracker.port = rig.tracker_path
            stopped = record_loop(
                tracker, synchronizer, recorder,
                start_camera=rig.start_camera, truth=_sim_truth if truth else None, stop=stop,
                status=status, status_every_s=status_every_s,
                first_sample_timeout_s=first_sample_timeout_s,
                tracker_name="the simulated tracker",
            )  # fmt: skip
        manifest = recorder.close(stopped_by=stopped)
    if status is not None:
        print(format_status(recorder.status()), file=status, flush=True)
    return manifest


def _devices(rig_config: RigConfig, sensor_handle: int, truth: bool) -> dict[str, Any]:
    """The manifest's ``devices``: the tracker and the camera, and with `truth` the rig's
    config (its knee's look and seed: the truth maps are scored against)."""
    devices: dict[str, Any] = {
        "tracker": {"driver": "hw.ndi.tracker", "sensor_handle": sensor_handle},
        "camera": {"source": "hw.endoscope.sim"},
    }
    return {"simulated_rig": rig_config.as_dict(), **devices} if truth else devices


def _sim_truth(camera: StereoSource, frame: StereoFrame) -> GroundTruth | None:
    try:
        return GroundTruth.from_frame_truth(camera.truth(frame.sequence))  # type: ignore[attr-defined]
    except KeyError:
        return None
