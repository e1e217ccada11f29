"""A simulated stereo endoscope: a `StereoSource` rendering each frame from a ground-truth motion.

Frame `k` is exposed at host time ``t_exposure_ns = t0_ns + k·period_ns`` (exactly, on the host
clock: `time.monotonic_ns` unless `host_clock` says otherwise), rendered at the camera pose
``motion.pose_at((t_exposure_ns − t0_ns) / 1e9)``, and stamped by the device's own clock::

    t_device_ns = offset_ns + t_exposure_ns + drift_ppm·1e-6·(t_exposure_ns − t0_ns) + jitter

with ``jitter ~ N(0, jitter_ns²)`` (seeded). The host receives it ``latency_ns`` after exposure
(`t_ns`): exactly so when `realtime=False` (a virtual clock, as fast as possible), and at the
actual host-clock time of delivery when `realtime=True`, where the source sleeps until each
frame is due. Sequence numbers count every sensor frame; frames listed in `drop_sequences` or
drawn with `drop_probability` (seeded) are lost before delivery and leave a gap, as on a USB
camera; in real time a frame is delivered late while the driver's `buffers` can hold it (up to
that many frame periods late, as a V4L2 driver keeps frames for a slow reader) and lost beyond
that, as when a renderer is too slow for the frame rate (`overruns`).

Ground truth for every delivered frame (`FrameTruth`: pose, exposure time, device time, depth and
labels of both eyes) is kept for the last `truth_history` frames and looked up with
`truth(sequence)`; the clock truth of *every* frame, delivered or not, is `clock_log()`.

The renderer is anything with `render(T_world_cam) -> StereoRender` (`hw.sim.render.
StereoRenderer` is one); `SimulatedEndoscope.from_phantom(look=...)` builds the real one.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from hw.endoscope.errors import EndoscopeUsageError
from hw.endoscope.source import StereoFrame, StereoSource
from hw.sim.motion import Motion

_SEQ_MOD = 1 << 32


class EyeRender(Protocol):
    bgr: np.ndarray  # (H, W, 3) uint8
    depth_mm: np.ndarray  # (H, W) float32, 0 = no hit
    labels: np.ndarray  # (H, W) uint8


class StereoRender(Protocol):
    left: EyeRender
    right: EyeRender


class Renderer(Protocol):
    def render(self, T_world_cam: np.ndarray) -> StereoRender: ...


@dataclass(frozen=True)
class DeviceClock:
    """The simulated camera's clock: offset from the host clock (ns), drift (ppm) and Gaussian
    timestamp jitter (standard deviation, ns)."""

    offset_ns: int = 0
    drift_ppm: float = 0.0
    jitter_ns: float = 0.0

    def __post_init__(self) -> None:
        if self.jitter_ns < 0:
            raise EndoscopeUsageError(f"DeviceClock.jitter_ns must be >= 0, got {self.jitter_ns}")

    def ideal(self, t_host_ns: int, epoch_ns: int) -> int:
        """The device time of host time `t_host_ns` without jitter."""
        return round(self.offset_ns + t_host_ns + self.drift_ppm * 1e-6 * (t_host_ns - epoch_ns))


@dataclass(frozen=True, eq=False)
class FrameTruth:
    """What really happened for one delivered frame."""

    sequence: int
    t_exposure_ns: int  # host clock
    t_device_ns: int
    T_world_cam: np.ndarray
    left_depth_mm: np.ndarray
    right_depth_mm: np.ndarray
    left_labels: np.ndarray
    right_labels: np.ndarray


@dataclass(frozen=True)
class ClockLog:
    """Clock truth of every sensor frame so far (arrays of equal length, by sequence)."""

    sequence: np.ndarray
    t_exposure_ns: np.ndarray
    t_device_ns: np.ndarray
    delivered: np.ndarray  # bool


class SimulatedEndoscope(StereoSource):
    """See the module docstring. `n_frames` ends the stream after that many sensor frames
    (delivered or dropped; None: endless). `t0_ns` is the first exposure on the host clock
    (default: when opened); `epoch_ns` the motion's time zero (default: `t0_ns`), for a camera
    switched on after the scene started moving. `host_clock` is the host clock (ns, ticking in
    real time; default `time.monotonic_ns`): real-time pacing and receipt times read it."""

    def __init__(
        self,
        renderer: Renderer,
        motion: Motion,
        fps: float = 25.0,
        *,
        clock: DeviceClock | None = None,
        latency_ns: int = 30_000_000,
        drop_probability: float = 0.0,
        drop_sequences: Iterable[int] = (),
        seed: int = 0,
        realtime: bool = True,
        n_frames: int | None = None,
        t0_ns: int | None = None,
        epoch_ns: int | None = None,
        truth_history: int = 64,
        queue_size: int = 4,
        buffers: int = 1,
        host_clock: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        super().__init__(queue_size=queue_size, name="sim-endoscope")
        if fps <= 0:
            raise EndoscopeUsageError(f"fps must be positive, got {fps!r}")
        if not 0.0 <= drop_probability < 1.0:
            raise EndoscopeUsageError(f"drop_probability must be in [0, 1), got {drop_probability}")
        if latency_ns < 0:
            raise EndoscopeUsageError(f"latency_ns must be >= 0, got {latency_ns}")
        if buffers < 1:
            raise EndoscopeUsageError(f"buffers must be at least 1, got {buffers}")
        if truth_history < queue_size:
            raise EndoscopeUsageError(
                f"truth_history ({truth_history}) must cover the queue ({queue_size})"
            )
        self.renderer = renderer
        self.motion = motion
        self.fps = float(fps)
        self.period_ns = round(1e9 / fps)
        self.clock = clock or DeviceClock()
        self.latency_ns = int(latency_ns)
        self.drop_probability = float(drop_probability)
        self.drop_sequences = frozenset(int(s) for s in drop_sequences)
        self.seed = seed
        self.realtime = realtime
        self.n_frames = n_frames
        self.t0_ns = t0_ns
        self.epoch_ns = epoch_ns
        self.host_clock = host_clock
        self.buffers = int(buffers)
        self.overruns = 0
        jitter_seed, drop_seed = np.random.SeedSequence(seed).spawn(2)
        self._jitter_rng = np.random.default_rng(jitter_seed)
        self._drop_rng = np.random.default_rng(drop_seed)
        self._k = 0
        self._last_delivered: int | None = None
        self._truths: collections.OrderedDict[int, FrameTruth] = collections.OrderedDict()
        self._truth_history = truth_history
        self._log: list[tuple[int, int, int, bool]] = []
        self._log_lock = threading.Lock()

    @classmethod
    def from_phantom(
        cls, look: str = "printed", *, seed: int = 0, view: int = 0, threads: int | None = None,
        **kwargs: object,
    ) -> SimulatedEndoscope:  # fmt: skip
        """The simulated arthroscope in the synthetic knee (`hw.sim`), sweeping around suggested
        view `view`."""
        from hw.sim.camera import arthroscope_rig
        from hw.sim.phantom import knee_phantom
        from hw.sim.render import StereoRenderer

        phantom = knee_phantom(look=look, seed=seed)  # type: ignore[arg-type]
        renderer = StereoRenderer(phantom, arthroscope_rig(), seed=seed, threads=threads)
        return cls(renderer, phantom.portal_motion(view), seed=seed, **kwargs)  # type: ignore[arg-type]

    # -- truth --------------------------------------------------------------------------------
    def truth(self, sequence: int) -> FrameTruth:
        """Ground truth of a delivered frame among the last `truth_history`."""
        with self._log_lock:
            found = self._truths.get(sequence)
        if found is None:
            raise KeyError(
                f"{self.name}: no truth for sequence {sequence} (dropped, not yet rendered, "
                f"or older than the last {self._truth_history} frames)"
            )
        return found

    def clock_log(self) -> ClockLog:
        with self._log_lock:
            rows = list(self._log)
        array = np.array([r[:3] for r in rows], dtype=np.int64).reshape(-1, 3)
        return ClockLog(
            sequence=array[:, 0],
            t_exposure_ns=array[:, 1],
            t_device_ns=array[:, 2],
            delivered=np.array([r[3] for r in rows], dtype=bool),
        )

    # -- StereoSource hooks ---------------------------------------------------------------------
    def _open(self) -> None:
        if self.t0_ns is None:
            self.t0_ns = self.host_clock()

    def _sensor_frame(self, k: int, delivered: bool) -> tuple[int, int]:
        """Exposure and device time of sensor frame k; logged. Draws exactly one jitter and one
        drop sample per frame so that the streams do not depend on each other."""
        assert self.t0_ns is not None
        t_exposure = self.t0_ns + k * self.period_ns
        jitter = self._jitter_rng.normal(0.0, self.clock.jitter_ns) if self.clock.jitter_ns else 0
        t_device = self.clock.ideal(t_exposure, self.t0_ns) + round(jitter)
        with self._log_lock:
            self._log.append((k, t_exposure, t_device, delivered))
        return t_exposure, t_device

    def _capture(self, stop: threading.Event) -> StereoFrame | None:
        assert self.t0_ns is not None
        while True:
            k = self._k
            if self.n_frames is not None and k >= self.n_frames:
                return None
            self._k += 1
            drop_draw = self._drop_rng.random()
            dropped = k in self.drop_sequences or drop_draw < self.drop_probability
            if self.realtime and not dropped:
                due_ns = self.t0_ns + k * self.period_ns + self.latency_ns
                late_ns = self.host_clock() - due_ns
                if late_ns > self.buffers * self.period_ns:  # no buffer left: it moved on
                    self.overruns += 1
                    dropped = True
                elif late_ns < 0 and stop.wait(-late_ns / 1e9):
                    return None
            t_exposure, t_device = self._sensor_frame(k, not dropped)
            if dropped:
                continue
            return self._render(k, t_exposure, t_device)

    def _render(self, k: int, t_exposure: int, t_device: int) -> StereoFrame:
        assert self.t0_ns is not None
        epoch_ns = self.t0_ns if self.epoch_ns is None else self.epoch_ns
        T_world_cam = np.asarray(self.motion.pose_at((t_exposure - epoch_ns) / 1e9))
        view = self.renderer.render(T_world_cam)
        sequence = k % _SEQ_MOD
        truth = FrameTruth(
            sequence=sequence,
            t_exposure_ns=t_exposure,
            t_device_ns=t_device,
            T_world_cam=T_world_cam,
            left_depth_mm=view.left.depth_mm,
            right_depth_mm=view.right.depth_mm,
            left_labels=view.left.labels,
            right_labels=view.right.labels,
        )
        with self._log_lock:
            self._truths[sequence] = truth
            while len(self._truths) > self._truth_history:
                self._truths.popitem(last=False)
        last, self._last_delivered = self._last_delivered, k
        gap = k if last is None else k - last - 1
        t_ns = self.host_clock() if self.realtime else t_exposure + self.latency_ns
        return StereoFrame(
            left=view.left.bgr,
            right=view.right.bgr,
            t_ns=t_ns,
            t_device_ns=t_device,
            sequence=sequence,
            dropped_before=gap,
        )
