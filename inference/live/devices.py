"""The devices of a live run, behind one small surface (`Devices`): the simulated rig served
from its render cache (`simulated_devices`), or the real one of a rig file (`rig_devices`).

Both give the tracker driver (in its own process, `hw.ndi.driver_process.TrackerProcess`), a
camera to switch on once the tracker delivers, the calibration, and for the simulation the
ground truth of each frame and the phantom to score maps against.

Simulated timing. The rig's camera runs on the frame grid of the tracker's power-up time, so
grid frame j always shows the trajectory at ``j·period`` (`hw.sim.rig`). The camera is switched
on at the grid frame `start_margin_s` after power-up, so the cache holds exactly the frames of
the run. The Aurora powers up only when the run is ready to connect to it (`Devices.power_up`,
after the models and Open3D are warmed up): the margin then covers the driver's start alone
(a third of a second; the run waits for that frame), not a loaded machine's warm-up too. Both
simulated devices run in real time: the Aurora in its own process (as a real device runs its
own firmware), raised in priority where allowed, the camera reading its frames from the cache
at 25 fps.
"""

from __future__ import annotations

import contextlib
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, TextIO

from capture.calib_files import RigCalibration, load_calibration, write_rig_truth
from hw.endoscope.source import StereoFrame, StereoSource
from hw.ndi.driver_process import TrackerProcess, raise_priority
from inference.live.errors import LiveUsageError

# The camera's first exposure after the tracker's power-up, s: it covers the driver's child
# process start, the connect flow, TSTART and the first sample (0.33 s measured, idle and with
# three busy processes on the 2 cores beside it; the Aurora's own interpreter start comes before
# its power-up); each live run waits out the rest.
START_MARGIN_S = 1.5
CAMERA_BUFFERS = 4  # as `hw.endoscope.v4l2`: a frame may be read up to 4 periods late
# The camera source's queue: frames wait there only while the synchroniser's thread is starved
# (a busy machine); the skip point, after the synchroniser, keeps the latency bounded.
SOURCE_QUEUE = 16


@dataclass
class Devices:
    """What a live run drives. `tracker`: a connected-on-demand driver (`connect`, `start`,
    `get`, `close`, `stats`, `tools`); `start_camera()`: switch the camera on, an open
    `StereoSource`; `sensor_handle`: the tool on the camera (None: the first the tracker
    reports); `calibration` with its `T_sensor_cam`; `truth(camera, frame)`: the simulator's
    `FrameTruth` of a frame (None for real devices); `truth_surface()`: the phantom to score
    maps against (None for real devices); `description` for the report; `close()` releases
    everything (idempotent); `first_frame_wait_s`, set by `start_camera`, how long until the
    camera's first frame is due (a simulated camera switched on ahead of its first frame);
    `power_up()`, called once right before the tracker connects, switches the devices on
    (the simulated Aurora: its power-up is the rig's time zero; real devices are on);
    `host_ns(t_ns)`: a device receipt time on this host's `time.monotonic_ns` (the identity:
    live devices stamp on it); `sync_clock`: the clock that advances the synchroniser while
    nothing arrives (None: the arrivals alone, as a recorder's; see
    `inference.live.sync_stage`); `sync`: `Synchronizer` settings to use instead of the
    defaults (``max_wait_ns``, ``max_gap_ns``: a replay uses its recording's)."""

    tracker: Any
    start_camera: Callable[[], StereoSource]
    sensor_handle: int | None
    calibration: RigCalibration
    camera_period_ns: int
    description: dict[str, Any]
    truth: Callable[[StereoSource, StereoFrame], Any] | None = None
    truth_surface: Callable[[], Any] | None = None
    closers: list[Callable[[], None]] = field(default_factory=list)
    first_frame_wait_s: float = 0.0  # set by start_camera: until the first exposure is due
    power_up: Callable[[], None] = lambda: None
    host_ns: Callable[[int], int] = int
    sync_clock: Callable[[], int] | None = time.monotonic_ns
    sync: dict[str, int] = field(default_factory=dict)

    def close(self) -> None:
        while self.closers:
            with contextlib.suppress(Exception):
                self.closers.pop()()

    def __enter__(self) -> Devices:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def simulated_devices(rig_config: Any, seconds: float, out: Path, *,
                      calibration_dir: Path | None = None, cache_root: Path | None = None,
                      start_margin_s: float = START_MARGIN_S,
                      progress: TextIO | None = sys.stderr) -> Devices:  # fmt: skip
    """The simulated rig `rig_config` (`hw.sim.rig.RigConfig`) for `seconds` of camera frames,
    its frames served from the render cache under `cache_root` (rendered first if needed, with
    a progress bar on `progress`). Calibration from `calibration_dir`, or the rig's true one,
    written to ``out/calibration``."""
    import dataclasses

    from hw.sim.render_cache import CachedRenderer, RenderCache
    from hw.sim.rig import SimulatedRig

    n_frames = max(1, round(seconds * rig_config.fps))
    rig_config = dataclasses.replace(
        rig_config, n_frames=n_frames, realtime=True, tracker_process=True,
        camera_buffers=CAMERA_BUFFERS, camera_queue_size=SOURCE_QUEUE,
    )  # fmt: skip
    first = math.ceil(start_margin_s * rig_config.fps)
    cache = RenderCache.ensure(rig_config, first, n_frames, cache_root, progress=progress)
    rig = SimulatedRig(rig_config, renderer=CachedRenderer(cache))
    try:
        calibration = _calibration(calibration_dir, out, rig)
    except BaseException:
        cache.close()
        raise

    def power_up() -> None:
        devices.closers.append(rig.close)
        rig.open(camera=False)
        devices.tracker = TrackerProcess(rig.tracker_path)
        priority = _raise_priority(rig.tracker.pid)  # type: ignore[union-attr]
        devices.description["tracker_simulator_priority"] = priority

    def start_camera() -> StereoSource:
        try:
            camera = rig.start_camera(first_frame=first)
        except RuntimeError as error:
            raise LiveUsageError(
                f"the tracker took more than {start_margin_s} s to start (the render cache "
                f"{cache.folder} starts there): {error}"
            ) from error
        assert camera.t0_ns is not None
        devices.first_frame_wait_s = max(0.0, (camera.t0_ns - rig.clock()) / 1e9)
        return camera

    def truth_surface() -> Any:
        from inference.fusion.evaluate import TruthSurface

        return TruthSurface.from_meshes(rig.phantom.meshes)

    devices = Devices(
        tracker=TrackerProcess("the simulated Aurora (not powered up)"),
        start_camera=start_camera,
        sensor_handle=rig.sensor_handle,
        calibration=calibration,
        camera_period_ns=rig.truth.camera_period_ns,
        description={
            "simulated_rig": rig_config.as_dict(),
            "render_cache": str(cache.folder),
            "calibration": str(calibration_dir or out / "calibration"),
        },
        truth=_sim_truth,
        truth_surface=truth_surface,
        closers=[cache.close],
        power_up=power_up,
    )
    return devices


def rig_devices(rig_file: Path, calibration_dir: Path, *, syscalls: Any = None) -> Devices:
    """The real rig of `rig_file` (`capture.rig_config`): the Aurora on its port through the
    driver process, the V4L2 camera(s); `syscalls` is the kernel the cameras go through
    (tests pass a `hw.endoscope.fake_v4l2.FakeV4L2`)."""
    from capture.rig_config import load_rig_config
    from hw.endoscope.v4l2 import V4L2StereoSource

    rig = load_rig_config(rig_file)
    calibration = load_checked_calibration(calibration_dir)
    # the rig file's [sync] section, as `record --config` reads it
    calibration = replace(
        calibration, time_offset_ns=rig.time_offset_ns(calibration.time_offset_ns)
    )
    devices = rig.camera.devices
    source = V4L2StereoSource(
        devices[0], devices[1] if len(devices) == 2 else None,
        fmt=rig.camera.capture_format(), layout=rig.camera.layout, syscalls=syscalls,
        queue_size=SOURCE_QUEUE,
    )  # fmt: skip
    return Devices(
        tracker=TrackerProcess(rig.tracker.port, rig.tracker.driver_config()),
        start_camera=source.open,
        sensor_handle=rig.tracker.handle,
        calibration=calibration,
        camera_period_ns=round(1e9 / rig.camera.fps),
        description={"rig_config": rig.as_dict(), "calibration": str(calibration_dir)},
        closers=[source.close],
        sync={"max_wait_ns": rig.sync.max_wait_ns},
    )


def _sim_truth(camera: StereoSource, frame: StereoFrame) -> Any:
    try:
        return camera.truth(frame.sequence)  # type: ignore[attr-defined]
    except KeyError:
        return None


def _calibration(calibration_dir: Path | None, out: Path, rig: Any) -> RigCalibration:
    if calibration_dir is not None:
        return load_checked_calibration(calibration_dir)
    return load_checked_calibration(write_rig_truth(out / "calibration", rig.truth))


def load_checked_calibration(calibration_dir: Path) -> RigCalibration:
    """The calibration of `calibration_dir`, refused without hand-eye (`T_sensor_cam`)."""
    calibration = load_calibration(calibration_dir)
    if calibration.T_sensor_cam is None:
        raise LiveUsageError(f"{calibration_dir}: no hand-eye calibration (T_sensor_cam): the "
                             "tracker's poses cannot be put on the camera")  # fmt: skip
    return calibration


def _raise_priority(pid: int | None) -> str:
    """The simulated Aurora gets the driver's priority (`raise_priority`): a device on its own
    firmware is never starved by the host; what was done, for the report."""
    return "in-process" if pid is None else raise_priority(pid)
