"""The simulated rig: the stereo endoscope and the NDI Aurora run off one ground truth.

One trajectory ``T_world_cam(t)`` of the left camera and one host clock (`time.monotonic_ns`
unless another is injected) drive both simulated devices:

- **camera** (`hw.endoscope.sim.SimulatedEndoscope`, a `StereoSource`): renders the knee phantom
  at ``T_world_cam(t_exposure)``; frame k (= its sequence number) is exposed at
  ``t_exposure = t0 + k·period`` (25 fps), stamped by the device clock (offset, drift, jitter,
  see `DeviceClock`), received ``camera_latency_ns`` later, and occasionally dropped;
- **tracker** (`hw.ndi.sim.SimulatedAurora` on a pseudo-terminal, read with the real driver
  ``Tracker(rig.tracker_path)``): tool 0 is the EM sensor fixed near the camera tip. Its frame j
  is measured at ``t_measured = t0 + j·25 ms`` and reports, with Aurora-like noise,

      T_world_sensor = T_world_cam(t_measured − tracker_latency) @ inv(T_sensor_cam)

  (`SensorMotion`), so the tracker simulator itself knows nothing of cameras. Extra tools (other
  sensors, a reference) follow their own motions, with the same latency.

**One time origin.** `open` reads the clock once, ``t0``, and hands it to both simulators
explicitly: it is the endoscope's first exposure and the Aurora's power-up time, which is its
motion time zero and its frame counter's origin. Every motion is evaluated at ``(t − t0)/1e9`` s.
A device reset (a serial break, `rig.tracker.reset()`) restarts the tracker's frame counter at
the reset, as on the real device; `tracker_frame(frame, boot=...)` still knows each frame's time.

**Pacing.** The tracker is always real time: it is a real pty device, and a frame is measured
when the driver polls for it (40 Hz). The camera is either real time (``realtime=True``: each
frame is delivered at ``t_exposure + camera_latency`` on the clock; frames the renderer cannot
keep up with are lost, counted as `camera.overruns`) or *as fast as possible*
(``realtime=False``): the camera renders ahead of the clock as fast as the renderer allows, but
its frame times do not change: exposure, device time and receipt ``t_ns = t_exposure +
camera_latency`` stay on the shared clock's grid, so camera frames may arrive long before the
tracker frames of the same instant (even before that instant). Consumers pair the two streams by
time, never by arrival order. A source queue drops its oldest frame when the consumer falls
behind (counted in `dropped_before`); to keep every frame of a fast-as-possible run, set
``camera_queue_size`` to ``n_frames``.

**The tracker in its own process.** With ``tracker_process=True`` the simulated Aurora runs in
a child process (`hw.ndi.sim_process.AuroraProcess`), as a real device runs on its own
firmware: in one process its service thread, the driver's reader and the renderer share the
GIL and the tracker falls behind its 40 Hz. The child serves the same measurements (same model
config, seed and power-up time ``t0`` on the system-wide monotonic clock) and the rig computes
the tracker truth in this process. In-process (the default) keeps the `SimulatedAurora` object
itself at hand, for tests that reach into it.

**Camera start.** `open(camera=False)` powers the tracker up at ``t0`` and leaves the camera
off; `start_camera()` switches it on later (its first exposure at the next tick of the frame
grid ``t0 + j·period``, the motion's time zero still ``t0``), so that a recorder can connect
the tracker and see it deliver before the first frame is exposed: frames before the tracker's
first sample cannot get a pose.

Ground truth for scoring: `truth` (`RigTruth`: ``T_sensor_cam``, the stereo calibration, the
latencies and the camera clock), `T_world_cam(t_ns)` at any time, `camera_frame(sequence)` (true
exposure time and pose of every camera frame, delivered or not; depth and labels of recent
frames are in ``rig.camera.truth(sequence)``) and `tracker_frame(frame)` (true measurement time
and pose of every tracker frame).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from hw.endoscope.sim import ClockLog, DeviceClock, Renderer, SimulatedEndoscope
from hw.ndi.replies import HandleRecord
from hw.ndi.sim import FaultRates, SimulatedAurora
from hw.ndi.sim_model import FIRST_HANDLE, FRAME_PERIOD_NS, ModelConfig, SimTool, default_tools
from hw.ndi.sim_process import AuroraProcess
from hw.sim.camera import StereoRig, arthroscope_rig
from hw.sim.motion import Motion, SensorMotion, SweepMotion, make_pose
from hw.sim.phantom import LOOKS, Look, Phantom, knee_phantom
from hw.sim.render import StereoRenderer

MOTIONS = ("portal", "sweep")


@dataclass(frozen=True)
class RigConfig:
    """Every setting of the simulated rig, with its default: this is the one place they are
    written down.

    Scene: the knee's `look` and `seed`; the camera follows `motion` around suggested view
    `view`: ``"portal"`` is `Phantom.portal_motion` (a slow sweep of `amplitude_mm`, ~2.5 mm/s
    at 3 mm), ``"sweep"`` the same path with its translation sped up to an RMS speed of
    `speed_mm_s` (see `knee_trajectory`); the camera starts `start_s` seconds along that path
    (sessions of one knee, view and speed then differ in their motion, not only in time).

    Sensor: ``T_sensor_cam`` has the rotation `sensor_rotation_deg` (xyz Euler angles, degrees)
    and the translation `sensor_translation_mm` (the camera's optical centre in the sensor
    frame: a few mm behind and beside the tip).

    Camera: `fps`; its clock `camera_offset_ns` / `camera_drift_ppm` / `camera_jitter_ns` (see
    `DeviceClock`); `camera_latency_ns` from exposure to host receipt; random drops with
    `drop_probability` and forced ones at `drop_sequences`; `realtime` pacing or as fast as
    possible; `camera_buffers`, how many frame periods late a frame may still be delivered in
    real time (the driver's buffers; see `SimulatedEndoscope`); `n_frames` sensor frames (None:
    endless); the source's `camera_queue_size`; ground
    truth (depth, labels) kept for `truth_history` frames; `render_threads` (None: all cores).

    Tracker: `tracker_latency_ns` (the pose in a frame is that many ns older than the frame);
    Aurora-like noise `position_noise_mm` (RMS 3D) and `rotation_noise_deg` (RMS angle), 0 for
    exact poses; `sensor_missing_probability` per frame; `sensor_missing_s` (start, end) pairs
    of trajectory seconds with the sensor out of the field (empty: none); `extra_tools` more
    tools sweeping through the field (`hw.ndi.sim_model.default_tools`); `tracker_faults` as
    `FaultRates.parse` reads them (``"crc=0.01,split=0.05"``; empty: none); `tracker_process`
    runs the simulated Aurora in a child process (see the module docstring).
    """

    look: Look = "printed"
    seed: int = 0
    motion: str = "portal"
    view: int = 0
    amplitude_mm: float = 3.0
    speed_mm_s: float = 20.0
    start_s: float = 0.0

    sensor_rotation_deg: tuple[float, float, float] = (4.0, -7.0, 95.0)
    sensor_translation_mm: tuple[float, float, float] = (1.8, -2.4, -6.5)

    fps: float = 25.0
    camera_offset_ns: int = 3_700_000_000
    camera_drift_ppm: float = 40.0
    camera_jitter_ns: float = 1_000_000.0
    camera_latency_ns: int = 30_000_000
    drop_probability: float = 0.01
    drop_sequences: tuple[int, ...] = ()
    realtime: bool = True
    camera_buffers: int = 1
    n_frames: int | None = None
    camera_queue_size: int = 4
    truth_history: int = 64
    render_threads: int | None = None

    tracker_latency_ns: int = 15_000_000
    position_noise_mm: float = 0.5
    rotation_noise_deg: float = 0.3
    sensor_missing_probability: float = 0.0
    sensor_missing_s: tuple[float, ...] = ()
    extra_tools: int = 0
    tracker_faults: str = ""
    tracker_process: bool = False

    def __post_init__(self) -> None:
        def check(name: str, ok: bool, wanted: str) -> None:
            if not ok:
                raise ValueError(f"RigConfig.{name} must be {wanted}, got {getattr(self, name)!r}")

        check("look", self.look in LOOKS, f"one of {LOOKS}")
        check("motion", self.motion in MOTIONS, f"one of {MOTIONS}")
        check("view", self.view >= 0, ">= 0")
        check("amplitude_mm", self.amplitude_mm > 0, "> 0")
        check("speed_mm_s", self.speed_mm_s > 0, "> 0")
        check("start_s", math.isfinite(self.start_s) and self.start_s >= 0, "finite and >= 0")
        check("sensor_rotation_deg", len(self.sensor_rotation_deg) == 3, "3 angles")
        check("sensor_translation_mm", len(self.sensor_translation_mm) == 3, "3 values")
        check("fps", self.fps > 0, "> 0")
        check("camera_jitter_ns", self.camera_jitter_ns >= 0, ">= 0")
        check("camera_latency_ns", self.camera_latency_ns >= 0, ">= 0")
        check("drop_probability", 0 <= self.drop_probability < 1, "in [0, 1)")
        check("camera_buffers", self.camera_buffers >= 1, ">= 1")
        check("n_frames", self.n_frames is None or self.n_frames >= 0, "None or >= 0")
        check("camera_queue_size", self.camera_queue_size >= 1, ">= 1")
        check("truth_history", self.truth_history >= self.camera_queue_size,
              ">= camera_queue_size")  # fmt: skip
        check("tracker_latency_ns", self.tracker_latency_ns >= 0, ">= 0")
        check("position_noise_mm", self.position_noise_mm >= 0, ">= 0")
        check("rotation_noise_deg", self.rotation_noise_deg >= 0, ">= 0")
        check("sensor_missing_probability", 0 <= self.sensor_missing_probability < 1,
              "in [0, 1)")  # fmt: skip
        windows = self.sensor_missing_s
        check("sensor_missing_s", len(windows) % 2 == 0 and all(
            a < b for a, b in zip(windows[::2], windows[1::2], strict=False)),
            "(start, end) pairs of seconds, start < end")  # fmt: skip
        check("extra_tools", self.extra_tools >= 0, ">= 0")
        try:
            FaultRates.parse(self.tracker_faults)
        except ValueError as error:
            raise ValueError(f"RigConfig.tracker_faults: {error}") from error

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> RigConfig:
        """From a parsed TOML/YAML table; unknown keys are rejected, lists become tuples."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"RigConfig: unknown keys {unknown}; known: {sorted(known)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})

    def as_dict(self) -> dict[str, Any]:
        """The effective configuration, to be saved beside a recording."""
        return dataclasses.asdict(self)

    @property
    def T_sensor_cam(self) -> np.ndarray:
        rotation = Rotation.from_euler("xyz", self.sensor_rotation_deg, degrees=True)
        return make_pose(rotation, np.array(self.sensor_translation_mm))

    @property
    def camera_clock(self) -> DeviceClock:
        return DeviceClock(self.camera_offset_ns, self.camera_drift_ppm, self.camera_jitter_ns)


@dataclass(frozen=True, eq=False)
class RigTruth:
    """What the rig really is: the hand-eye transform ``T_sensor_cam`` (4×4, mm), the stereo
    calibration, the camera's clock and frame period, the latencies (ns) and the tracker's frame
    period (after a plain TSTART)."""

    T_sensor_cam: np.ndarray
    stereo: StereoRig
    camera_clock: DeviceClock
    camera_period_ns: int
    camera_latency_ns: int
    tracker_latency_ns: int
    tracker_period_ns: int = FRAME_PERIOD_NS

    @property
    def T_cam_sensor(self) -> np.ndarray:
        return np.linalg.inv(self.T_sensor_cam)


@dataclass(frozen=True, eq=False)
class CameraFrameTruth:
    """One camera sensor frame (delivered or not): its true exposure time on the shared clock,
    the device's timestamp, and the true left-camera pose at exposure."""

    sequence: int
    t_exposure_ns: int
    t_device_ns: int
    delivered: bool
    T_world_cam: np.ndarray


@dataclass(frozen=True, eq=False)
class TrackerFrameTruth:
    """One tool at one tracker frame: when the frame was measured (shared clock), the instant
    its pose describes (``t_pose_ns = t_measured_ns − tracker latency``), the true pose then
    (what a noiseless tracker reports) and the record the device sent (with noise)."""

    handle: int
    frame: int
    t_measured_ns: int
    t_pose_ns: int
    T_world_sensor: np.ndarray
    record: HandleRecord


def rms_speed_mm_s(motion: SweepMotion) -> float:
    """The RMS translational speed of a sweep, mm/s: ``sqrt(Σ (A_i·2π/P_i)² / 2)``, exact over
    a long time when the axes' periods are incommensurate."""
    velocity_amplitude = np.asarray(motion.amplitude_mm) * 2 * np.pi / np.asarray(motion.period_s)
    return float(np.sqrt(np.sum(velocity_amplitude**2) / 2))


def knee_trajectory(phantom: Phantom, config: RigConfig) -> SweepMotion:
    """The camera's trajectory `T_world_cam` for `config`: `Phantom.portal_motion` around
    suggested view ``config.view``, or for ``motion="sweep"`` the same path with its translation
    periods scaled so that the RMS speed is ``config.speed_mm_s`` (orientation unchanged);
    either started ``config.start_s`` seconds along it (`SweepMotion.started_at`)."""
    views = len(phantom.suggested_views())
    if config.view >= views:
        raise ValueError(f"RigConfig.view {config.view} is not one of the {views} suggested views")
    portal = phantom.portal_motion(config.view, config.amplitude_mm)
    path = portal
    if config.motion == "sweep":
        scale = rms_speed_mm_s(portal) / config.speed_mm_s
        path = dataclasses.replace(portal, period_s=tuple(p * scale for p in portal.period_s))
    return path.started_at(config.start_s) if config.start_s else path


class SimulatedRig:
    """Both simulated devices off one trajectory and one clock; see the module docstring.

    Constructing it does no I/O and starts nothing; `open()` (or ``with``) builds the phantom
    and renderer if not given, reads the clock once (``t0_ns``), starts the tracker's pty and
    the camera's capture thread; `close()` stops both (idempotent, safe when half-opened).

    Overrides for tests and other scenes: `phantom` (default: ``knee_phantom(look, seed)``),
    `trajectory` (any `Motion` giving ``T_world_cam``; default: `knee_trajectory`), `renderer`
    (anything with ``render(T_world_cam)``; default: a `StereoRenderer` of the phantom through
    ``truth.stereo``), `extra_tools` (`SimTool`s after the sensor, instead of
    ``config.extra_tools`` default ones) and `clock` (ns, ticking in real time; the tracker
    driver stamps its samples with `time.monotonic_ns`, so only with the default clock are those
    stamps on the rig's clock).
    """

    def __init__(
        self,
        config: RigConfig | None = None,
        *,
        phantom: Phantom | None = None,
        trajectory: Motion | None = None,
        renderer: Renderer | None = None,
        extra_tools: Sequence[SimTool] | None = None,
        clock: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.config = config or RigConfig()
        self.clock = clock
        self.truth = RigTruth(
            T_sensor_cam=self.config.T_sensor_cam,
            stereo=arthroscope_rig(),
            camera_clock=self.config.camera_clock,
            camera_period_ns=round(1e9 / self.config.fps),
            camera_latency_ns=int(self.config.camera_latency_ns),
            tracker_latency_ns=int(self.config.tracker_latency_ns),
        )
        self._phantom = phantom
        self._trajectory = trajectory
        self._renderer = renderer
        if extra_tools is None:
            extra_tools = default_tools(self.config.extra_tools)
        self._extra_tools = tuple(extra_tools)
        self.tracker: SimulatedAurora | AuroraProcess | None = None
        self.camera: SimulatedEndoscope | None = None
        self._camera_args: dict[str, Any] | None = None
        self._t0_ns: int | None = None
        self._state = "created"

    # ------------------------------------------------------------------------- lifecycle

    @property
    def phantom(self) -> Phantom:
        """The scene (built on first use: about a second)."""
        if self._phantom is None:
            self._phantom = knee_phantom(self.config.look, self.config.seed)
        return self._phantom

    @property
    def trajectory(self) -> Motion:
        """``T_world_cam`` as a function of seconds since ``t0_ns``."""
        if self._trajectory is None:
            self._trajectory = knee_trajectory(self.phantom, self.config)
        return self._trajectory

    def open(self, *, camera: bool = True) -> SimulatedRig:
        """Power the tracker up at ``t0_ns`` and, unless `camera` is False, start the camera
        with its first exposure at ``t0_ns`` too (else `start_camera` does, later)."""
        if self._state != "created":
            raise RuntimeError(f"SimulatedRig.open() on a rig that is {self._state}")
        self._state = "opening"
        try:
            self._start()
            if camera:
                self._start_camera(self.t0_ns)
        except BaseException:
            self.close()
            raise
        self._state = "open"
        return self

    def start_camera(self, first_frame: int | None = None) -> SimulatedEndoscope:
        """Switch the camera on, after ``open(camera=False)``: its first exposure is the next
        tick of the frame grid ``t0_ns + j·period`` (the sensor runs from power-up; see
        `camera_first_frame`), or grid frame `first_frame` (a `RuntimeError` if that time has
        passed). Its frames show the trajectory at their exposure time since ``t0_ns``, like
        the tracker's."""
        if self._state != "open" or self.camera is not None:
            state = "camera already started" if self.camera is not None else self._state
            raise RuntimeError(f"SimulatedRig.start_camera() on a rig that is {state}")
        period = self.truth.camera_period_ns
        now_ticks = -(-(int(self.clock()) - self.t0_ns) // period)  # the next grid time, or now
        if first_frame is not None and first_frame < now_ticks:
            late_s = (now_ticks - first_frame) * period / 1e9
            raise RuntimeError(f"SimulatedRig.start_camera(first_frame={first_frame}): that "
                               f"frame's exposure passed {late_s:.2f} s ago")  # fmt: skip
        ticks = now_ticks if first_frame is None else first_frame
        return self._start_camera(self.t0_ns + ticks * period)

    @property
    def camera_first_frame(self) -> int:
        """The grid index j of the camera's first exposure (``t0_ns + j·period``): camera
        sequence k shows the trajectory at ``(j + k)·period`` s (`hw.sim.render_cache`)."""
        camera = self._opened_camera()
        assert camera.t0_ns is not None
        return (camera.t0_ns - self.t0_ns) // self.truth.camera_period_ns

    def _start(self) -> None:
        config, truth = self.config, self.truth
        trajectory = self.trajectory
        renderer = self._renderer
        if renderer is None:
            renderer = StereoRenderer(self.phantom, truth.stereo, seed=config.seed,
                                      threads=config.render_threads)  # fmt: skip
            renderer.prepare()  # before the devices start: the first cast stalls the GIL
        latency = truth.tracker_latency_ns
        sensor = SimTool(
            motion=SensorMotion(trajectory, truth.T_sensor_cam, latency),
            serial="3AC00001",
            missing_probability=config.sensor_missing_probability,
            missing_s=tuple(
                zip(config.sensor_missing_s[::2], config.sensor_missing_s[1::2], strict=True)
            ),
        )
        others = [
            dataclasses.replace(tool, motion=SensorMotion(tool.motion, np.eye(4), latency))
            for tool in self._extra_tools
        ]
        model = ModelConfig(
            tools=(sensor, *others),
            seed=config.seed,
            position_noise_mm=config.position_noise_mm,
            rotation_noise_deg=config.rotation_noise_deg,
        )
        if config.tracker_process and self.clock is not time.monotonic_ns:
            raise ValueError("RigConfig.tracker_process needs the default clock "
                             "(time.monotonic_ns, shared by both processes)")  # fmt: skip
        faults = FaultRates.parse(config.tracker_faults)
        if config.tracker_process:  # powered up once its interpreter has started: that is t0
            self.tracker = process = AuroraProcess(model, faults, seed=config.seed)
            process.start()  # close() stops it if anything below fails
            assert process.start_ns is not None
            t0_ns = process.start_ns  # the one time origin of both devices
        else:
            t0_ns = int(self.clock())  # the one time origin of both devices
            self.tracker = SimulatedAurora(
                model, faults, seed=config.seed, clock=self.clock, start_ns=t0_ns
            )
            self.tracker.start()
        self._camera_args = dict(
            renderer=renderer,
            motion=trajectory,
            fps=config.fps,
            clock=truth.camera_clock,
            latency_ns=truth.camera_latency_ns,
            drop_probability=config.drop_probability,
            drop_sequences=config.drop_sequences,
            seed=config.seed,
            realtime=config.realtime,
            n_frames=config.n_frames,
            epoch_ns=t0_ns,
            truth_history=config.truth_history,
            queue_size=config.camera_queue_size,
            buffers=config.camera_buffers,
            host_clock=self.clock,
        )
        self._t0_ns = t0_ns

    def _start_camera(self, first_exposure_ns: int) -> SimulatedEndoscope:
        assert self._camera_args is not None
        self.camera = SimulatedEndoscope(**self._camera_args, t0_ns=first_exposure_ns)
        self.camera.open()
        return self.camera

    def close(self) -> None:
        """Stop the camera and the tracker; idempotent. Truth accessors keep working."""
        if self._state == "closed":
            return
        self._state = "closed"
        if self.camera is not None:
            self.camera.close()
        if self.tracker is not None:
            self.tracker.stop()

    def __enter__(self) -> SimulatedRig:
        return self if self._state == "open" else self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------------ the devices

    @property
    def t0_ns(self) -> int:
        """The shared time origin: tracker power-up and motion time zero, and the first
        camera exposure unless the camera was started later (clock ns)."""
        if self._t0_ns is None:
            raise RuntimeError("the rig has not been opened: no time origin yet")
        return self._t0_ns

    @property
    def tracker_path(self) -> str:
        """The simulated Aurora's serial device, for ``Tracker(rig.tracker_path)``."""
        return self._opened_tracker().path

    @property
    def tracker_url(self) -> str:
        """A pyserial URL of the same device whose ``send_break()`` reaches the simulator."""
        return self._opened_tracker().url

    @property
    def sensor_handle(self) -> int:
        """The port handle of the EM sensor on the tip (tool 0)."""
        return FIRST_HANDLE

    @property
    def extra_handles(self) -> tuple[int, ...]:
        return tuple(FIRST_HANDLE + 1 + i for i in range(len(self._extra_tools)))

    def _opened_tracker(self) -> SimulatedAurora | AuroraProcess:
        if self.tracker is None:
            raise RuntimeError("the rig has not been opened: no tracker device yet")
        return self.tracker

    def _opened_camera(self) -> SimulatedEndoscope:
        if self.camera is None:
            raise RuntimeError("the rig has not been opened or its camera started: no camera yet")
        return self.camera

    # ------------------------------------------------------------------------------ truth

    def T_world_cam(self, t_ns: int | np.ndarray) -> np.ndarray:
        """The true left-camera pose at clock time(s) `t_ns`: (4, 4), or (N, 4, 4) for N times."""
        t = np.asarray(t_ns, dtype=np.int64)
        poses = np.asarray(self.trajectory.poses_at(np.atleast_1d(t - self.t0_ns) / 1e9))
        return poses[0] if t.ndim == 0 else poses

    def T_world_sensor(self, t_ns: int | np.ndarray) -> np.ndarray:
        """The true EM sensor pose at `t_ns` (no latency: where the sensor really is)."""
        return self.T_world_cam(t_ns) @ self.truth.T_cam_sensor

    def camera_clock_log(self) -> ClockLog:
        """Exposure and device times of every camera sensor frame so far, by sequence."""
        return self._opened_camera().clock_log()

    def camera_frame(self, sequence: int) -> CameraFrameTruth:
        """Truth of camera sensor frame `sequence` (delivered or dropped) once it is due.
        Builds the clock log: for all frames at once, use `camera_clock_log`."""
        log = self.camera_clock_log()
        if not 0 <= sequence < len(log.sequence) or log.sequence[sequence] != sequence:
            raise KeyError(f"simulated rig: camera frame {sequence} has not been captured yet "
                           f"({len(log.sequence)} so far)")  # fmt: skip
        t_exposure = int(log.t_exposure_ns[sequence])
        return CameraFrameTruth(
            sequence=sequence,
            t_exposure_ns=t_exposure,
            t_device_ns=int(log.t_device_ns[sequence]),
            delivered=bool(log.delivered[sequence]),
            T_world_cam=self.T_world_cam(t_exposure),
        )

    def tracker_frame(
        self, frame: int, handle: int | None = None, boot: int = -1
    ) -> TrackerFrameTruth:
        """Truth of tracker frame number `frame` (as in ``ToolSample.frame``) for `handle`
        (default: the sensor on the tip); `boot` picks the power-up it belongs to (the last)."""
        measured = self._opened_tracker().truth(
            self.sensor_handle if handle is None else handle, frame, boot
        )
        return TrackerFrameTruth(
            handle=measured.handle,
            frame=measured.frame,
            t_measured_ns=measured.t_ns,
            t_pose_ns=measured.t_ns - self.truth.tracker_latency_ns,
            T_world_sensor=measured.T_world_sensor,
            record=measured.record,
        )
