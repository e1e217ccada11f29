"""The live pipeline: devices → sync → rectify → depth, labels, pose → semantic TSDF → chunk maps,
while the camera moves. `LivePipeline.run` starts the devices and the stages, and closes them;
each stage is a module with one owner::

    tracker process ─ samples ─┐
                               ├─ ArrivalQueue (bounded) → SyncStage (this thread) ─┐
    camera thread ── frames ───┘                       (inference.live.sync_stage)  │
                                                  Slot: the skip point, keeps the newest ┘
                      InferenceStage (thread): rectify, nets (or truth), pose
                                                  Handoff (bounded: waits, no skip)
                      FusionStage (thread): semantic TSDF, chunks, the per-frame record
                                                  Handoff of closed chunks
                      OutputStage (thread): chunk PLY files, truth for scoring

Back-pressure has one outlet. The synchroniser hands each frame, with its pose, to the slot;
a frame still waiting there when the next arrives is replaced by it and counted ``busy``.
Everything after the slot waits rather than drops, so latency is bounded by one slot plus one
queued frame, and memory by the same. Frames lost before the synchroniser are counted where
they were lost. Every count lives in one locked record (`inference.live.counters`), whose
docstring states the identities that hold at the end of every run. onnxruntime and Open3D
release the interpreter lock, so inference and fusion overlap on two cores.

Outputs (`LiveOutput`: OpenIGTLink, a viewer) watch the run off the main path: each hook is
called from the stage that has the data — `on_sample` from the synchroniser's thread for every
tracker sample, `on_frame` from the fusion thread after each frame, `on_partial` from the fusion
thread at most every `partial_every_s` with the open chunk's map so far (only while an output
wants it), `on_chunk` from the output thread with each closed chunk — and must return at once
(queue the work, skip and count when behind), so that a slow output can never stall or drop
frames from the pipeline. `close()` ends each one and gives its figures for the report.

Stopping: at the end of the camera's stream, after `seconds`, on `stop()` (Ctrl-C), or on a
failure — a device that delivers nothing for `stall_s` (`DeviceStalledError`), a driver that
gives up, a stage that raises. The devices are closed first, so their drop counts are those of
the frames the run read (not of frames captured while it finished); then what the synchroniser
still holds goes through the slot, and each stage drains its input and ends its output. A
stage that raises counts the frames it lets go (``failed_inference``, ``failed_fusion``); the
others go on, so every path closes the last chunk and writes every chunk it can. `run` returns
a `LiveResult` whose `state` and `error` say what happened; the caller writes the report
(`inference.live.report`) either way.
"""

from __future__ import annotations

import resource
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, TextIO

import numpy as np

from capture.arrivals import forward_frames, forward_samples
from hw.endoscope.source import StereoSource
from hw.ndi.errors import NdiTimeoutError
from hw.ndi.sample import ToolSample
from inference.fusion.chunks import ChunkFuser, ChunkPolicy
from inference.fusion.depth_gate import DepthGate, GatedFusion
from inference.fusion.run_record import RunRecord, WrittenChunk
from inference.fusion.sources import DEPTH_SOURCES, POSE_SOURCES
from inference.fusion.types import ChunkMap, LabelledGeometry, Prediction, RectifiedFrame
from inference.fusion.volume import VolumeConfig
from inference.live.arrivals import ArrivalQueue
from inference.live.control import RunControl
from inference.live.counters import LiveCounters, LiveCounts
from inference.live.devices import Devices
from inference.live.errors import DeviceStalledError, LiveUsageError
from inference.live.fusion_stage import FusionStage
from inference.live.handoff import Handoff, Inferred, Slot
from inference.live.inference_stage import InferenceStage
from inference.live.output_stage import OutputStage
from inference.live.status import status_line
from inference.live.sync_stage import SyncStage
from inference.live.timings import StageTimes
from sync.synchronizer import Synchronizer

POSES = tuple(POSE_SOURCES)  # the sources of `inference.fusion.sources`, as offline
DEPTHS = tuple(DEPTH_SOURCES)


@dataclass(frozen=True)
class LiveConfig(GatedFusion):
    """One run: the `pose` and `depth` sources (`inference.live.inference_stage`); `seconds`
    from the first frame received (host time; None: until the stream ends or `stop`); the
    fusion `volume` (without the image colour: every map a live run writes or streams is in
    class colours, and Open3D's depth-only integrate costs ~30 % less,
    `inference.fusion.volume`), the `gate` of network depth (`inference.fusion.depth_gate`;
    None: none) and chunk `policy`; `stall_s`, how long the camera may deliver
    nothing (5 s: a camera's first frame can come a second or two after its stream starts, a
    busy host's later); `first_sample_timeout_s` for the tracker's first sample;
    `fusion_queue` frames between inference and fusion; Open3D and OpenCV `threads`, and
    onnxruntime's `onnx_threads`; `refine_pose`, `refine_depth`: the pose net's motions refined
    photometrically, the depth by stereo (`inference.runtime`); `status_every_s` between status
    lines; `partial_every_s` between partial maps for the outputs that want them."""

    pose: str = "tracker"
    depth: str = "network"
    seconds: float | None = None
    volume: VolumeConfig = field(default_factory=lambda: VolumeConfig(image_colour=False))
    gate: DepthGate | None = field(default_factory=DepthGate)
    policy: ChunkPolicy = field(default_factory=ChunkPolicy)
    stall_s: float = 5.0
    first_sample_timeout_s: float = 10.0
    fusion_queue: int = 1
    threads: int = 2
    onnx_threads: int = 2
    refine_pose: bool = True
    refine_depth: bool = True
    status_every_s: float = 1.0
    partial_every_s: float = 10.0

    def __post_init__(self) -> None:
        if self.pose not in POSES:
            raise LiveUsageError(f"--pose must be one of {POSES}, got {self.pose!r}")
        if self.depth not in DEPTHS:
            raise LiveUsageError(f"--depth must be one of {DEPTHS}, got {self.depth!r}")
        if self.seconds is not None and not self.seconds > 0:
            raise LiveUsageError(f"--seconds must be > 0, got {self.seconds}")
        for name in ("stall_s", "first_sample_timeout_s", "status_every_s", "partial_every_s"):
            if not getattr(self, name) > 0:
                raise LiveUsageError(f"LiveConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("fusion_queue", "threads", "onnx_threads"):
            if getattr(self, name) < 1:
                raise LiveUsageError(f"LiveConfig.{name} must be >= 1, got {getattr(self, name)}")

    @property
    def needs_nets(self) -> bool:
        return DEPTH_SOURCES[self.depth].needs_nets or POSE_SOURCES[self.pose].needs_nets

    @property
    def needs_truth(self) -> bool:
        return DEPTH_SOURCES[self.depth].needs_truth or POSE_SOURCES[self.pose].needs_truth


class LiveOutput(Protocol):
    """An observer of a live run (see the module docstring): every hook returns at once.
    `wants_partial`: whether it takes the open chunk's map at `partial_every_s`."""

    name: str
    wants_partial: bool

    def on_sample(self, sample: ToolSample) -> None: ...

    def on_frame(self, frame: RectifiedFrame, prediction: Prediction,
                 T_world_cam: np.ndarray | None) -> None: ...  # fmt: skip

    def on_partial(self, chunk_index: int, mesh: LabelledGeometry) -> None: ...

    def on_chunk(self, chunk: ChunkMap) -> None: ...

    def close(self) -> dict[str, Any]: ...


@dataclass
class LiveResult:
    """What a run did: `state` ("complete", "stopped" by the user, or "failed" with `error`),
    its `counts` (`inference.live.counters`), per-frame `timings` (`inference.live.timings`),
    `seconds` from the devices' start to the end, the written chunks, the per-frame record,
    the frames fusion `skipped` by reason, the devices' own figures (`tracker`, `camera`,
    `arrivals`), memory samples (s, MB) and the outputs' figures."""

    state: str
    error: str | None
    counts: LiveCounts
    timings: dict[str, Any]
    seconds: float
    record: RunRecord
    chunks: list[WrittenChunk]
    skipped: dict[str, list[int]]
    truth_files: dict[int, Path]
    memory_mb: list[tuple[float, float]]
    tracker: dict[str, Any]
    camera: dict[str, Any]
    arrivals: dict[str, int]
    outputs: dict[str, dict[str, Any]] = field(default_factory=dict)
    later_errors: list[str] = field(default_factory=list)

    def fail(self, error: str) -> None:
        """Mark the run failed by `error` (after the pipeline: a chunk that could not be
        pictured or scored); an earlier error stays the run's, this one is kept beside it."""
        if self.state == "failed":
            self.later_errors.append(error)
        else:
            self.state, self.error = "failed", error


class LivePipeline:
    """One live run over `devices` with `config`; `run()` does it (see the module docstring).
    `nets` is a `inference.runtime.frame_nets.FrameNets` when the config needs the networks;
    `chunk_written(chunk_map)` is the output stage's callback (it writes the chunk's files and
    returns the `WrittenChunk`); `truth_dir`, a folder for the simulated frames' truth of each
    chunk (`LiveResult.truth_files`), scored after the run."""

    def __init__(self, devices: Devices, config: LiveConfig, *, nets: Any = None,
                 rectifier: Any, chunk_written: Callable[[ChunkMap], WrittenChunk],
                 outputs: Sequence[LiveOutput] = (), truth_dir: Path | None = None,
                 status: TextIO | None = None) -> None:  # fmt: skip
        if config.needs_nets and nets is None:
            raise LiveUsageError(f"--depth {config.depth} --pose {config.pose} needs the models")
        if config.needs_truth and devices.truth is None:
            raise LiveUsageError("--depth gt and --pose gt need the simulated rig (--sim) or a "
                                 "replayed session with truth")  # fmt: skip
        T_sensor_cam = devices.calibration.T_sensor_cam
        if T_sensor_cam is None:
            raise LiveUsageError("the calibration has no hand-eye (T_sensor_cam)")
        # the depth gate's range, from the rectified camera (`inference.fusion.depth_gate`)
        config = config.gate_for_camera(float(rectifier.K[0, 0]), float(rectifier.baseline_mm))
        self.devices, self.config, self.nets = devices, config, nets
        self.rectifier = rectifier
        self.outputs = tuple(outputs)
        self.status = status
        self.control = RunControl()
        self.counters = LiveCounters()
        self.times = StageTimes()
        self.arrivals = ArrivalQueue()
        self.slot = Slot()
        to_fusion: Handoff[Inferred] = Handoff(config.fusion_queue)
        to_output: Handoff[ChunkMap] = Handoff()
        self.inference = InferenceStage(
            pose=config.pose, depth=config.depth, nets=nets, rectifier=rectifier,
            T_sensor_cam=T_sensor_cam, slot=self.slot, to_fusion=to_fusion,
            counters=self.counters, control=self.control,
        )  # fmt: skip
        self.fusion = FusionStage(
            config.fusion_volume, config.policy, config.fusion_gate, to_fusion=to_fusion,
            to_output=to_output,
            counters=self.counters, times=self.times, control=self.control,
            outputs=self.outputs, partial_every_s=config.partial_every_s, threads=config.threads,
        )  # fmt: skip
        self.output = OutputStage(
            to_output, chunk_written=chunk_written, record=self.fusion.record,
            counters=self.counters, control=self.control, outputs=self.outputs,
            truth_dir=truth_dir if devices.truth is not None else None,
        )  # fmt: skip
        self._sync: SyncStage | None = None
        self._memory: list[tuple[float, float]] = []

    def stop(self) -> None:
        """Finish the run: no new frames; what the synchroniser holds and what is past the
        skip point is still fused."""
        self.control.stop()

    def run(self) -> LiveResult:
        """Run until the stream ends, `seconds` pass, `stop()` or a failure; see the module
        docstring. Device and stage failures end up in the result, not raised."""
        stages = [threading.Thread(target=stage.run, name=f"live-{name}", daemon=True)
                  for name, stage in (("inference", self.inference), ("fusion", self.fusion),
                                      ("output", self.output))]  # fmt: skip
        for thread in stages:
            thread.start()
        state = "complete"
        camera: StereoSource | None = None
        readers: list[threading.Thread] = []
        started = time.monotonic()
        tracker: dict[str, Any] = {}
        camera_figures: dict[str, Any] = {}
        try:
            try:
                self._warm_up()
                camera, readers = self._start_devices()
                started = time.monotonic()
                assert self._sync is not None
                ended = self._sync.run(
                    seconds=self.config.seconds, stall_s=self.config.stall_s,
                    first_frame_wait_s=self.devices.first_frame_wait_s,
                    tick=lambda: self._tick(started), tick_every_s=self.config.status_every_s,
                )  # fmt: skip
                if ended == "stopped" and not self.control.failures:
                    state = "stopped"
            except KeyboardInterrupt:
                state = "stopped"
            except Exception as exc:  # a device failed: what it delivered is still fused
                self.control.fail(exc)
            self.control.stop()
            if camera is not None:  # its counts end where the run stopped reading
                camera.stop_capture()
            # the devices first: their drops are those of what the run read
            for reader in readers:
                reader.join(5)
            camera_figures = self._close_camera(camera)
            tracker = self._close_tracker()
            if self._sync is not None:
                self._sync.finish()
        finally:
            self.slot.close()
            for thread in stages:
                thread.join()
            outputs = self._close_outputs()
        failures = self.control.failures
        error = None
        if failures:
            state, error = "failed", _describe(failures[0])
        record = self.fusion.record
        record.chunks = self.output.chunks
        record.resolve(self.fusion.skipped)
        return LiveResult(
            state=state, error=error, counts=self.counters.snapshot(), timings=self.times.all(),
            seconds=time.monotonic() - started, record=record, chunks=self.output.chunks,
            skipped=self.fusion.skipped, truth_files=self.output.truth_files,
            memory_mb=self._memory, tracker=tracker, camera=camera_figures,
            arrivals={"peak_frames": self.arrivals.peak_frames,
                      "frames_dropped": self.arrivals.frames_dropped,
                      "samples_dropped": self.arrivals.samples_dropped},
            outputs=outputs, later_errors=[_describe(e) for e in failures[1:]],
        )  # fmt: skip

    def _tick(self, started: float) -> None:
        now = time.monotonic()
        self._memory.append((now - started, _rss_mb()))
        if self.status is not None and self._sync is not None:
            line = status_line(now - started, self.counters.snapshot(), self.times.latest(50),
                               chunk_frames=self.config.policy.max_frames,
                               tracker_silent_s=now - self._sync.last_sensor_sample)  # fmt: skip
            print(line, file=self.status, flush=True)

    def _warm_up(self) -> None:
        """Run every stage once on a blank frame before the devices start: the first call of
        the nets, the remap and Open3D's integration and meshing set up buffers and thread
        pools (hundreds of ms), which would otherwise stall the first live frames."""
        w, h = self.rectifier.size
        raw_h, raw_w = (int(v) for v in self.devices.calibration.image_size[::-1])
        blank = np.zeros((raw_h, raw_w, 3), np.uint8)
        left, right = self.rectifier.apply(blank, blank)
        depth = np.full((h, w), np.float32(self.config.fusion_volume.depth_max_mm / 2))
        probs = None
        if self.nets is not None:
            for _ in range(2):  # the second call runs the pose net too
                rgb = [np.ascontiguousarray(eye[..., ::-1]) for eye in (left, right)]
                probs = self.nets(*rgb).probs
            self.nets.reset()
        frame = RectifiedFrame(t_ns=0, index=0, left=left, right=right, K=self.inference.K,
                               baseline_mm=self.inference.baseline_mm)  # fmt: skip
        labels = np.ones((h, w), np.uint8)
        fuser = ChunkFuser(self.config.fusion_volume, self.config.policy, self.config.fusion_gate)
        fuser.add(frame, Prediction(depth_mm=depth, labels=labels, probs=probs), np.eye(4))
        fuser.finish()

    def _start_devices(self) -> tuple[StereoSource, list[threading.Thread]]:
        """Power up, then the tracker (connect, start, first sample), then the camera; the
        synchroniser's stage and the two arrival threads."""
        self.devices.power_up()
        tracker, config = self.devices.tracker, self.config
        tracker.connect()
        handle = self.devices.sensor_handle
        handles = [tool.handle for tool in tracker.tools]
        if handle is None:
            if not handles:
                raise LiveUsageError(f"the tracker on {tracker.port} reports no tool")
            handle = handles[0]
        elif handle not in handles:
            raise LiveUsageError(f"sensor handle {handle} is not a tool of the tracker on "
                                 f"{tracker.port} (handles: {handles})")  # fmt: skip
        synchronizer = Synchronizer(handle=handle,
                                    offset_ns=self.devices.calibration.time_offset_ns,
                                    camera_period_ns=self.devices.camera_period_ns,
                                    buffer_capacity=1024, **self.devices.sync)  # fmt: skip
        self._sync = SyncStage(synchronizer, self.arrivals, self.slot, self.counters,
                               self.control, outputs=self.outputs, host_ns=self.devices.host_ns,
                               advance_ns=self.devices.sync_clock)  # fmt: skip
        tracker.start()
        first = tracker.get(timeout=config.first_sample_timeout_s)
        if first is None:
            raise NdiTimeoutError(f"the tracker on {tracker.port} delivered no sample within "
                                  f"{config.first_sample_timeout_s} s of TSTART")  # fmt: skip
        self._sync.on_sample(first)
        camera = self.devices.start_camera()
        stop = self.control.stopping
        readers = [threading.Thread(target=forward_frames, name="live-camera", daemon=True,
                                    args=(camera, self.arrivals, stop, self.devices.truth)),
                   threading.Thread(target=forward_samples, name="live-tracker", daemon=True,
                                    args=(tracker, self.arrivals, stop))]  # fmt: skip
        for reader in readers:
            reader.start()
        return camera, readers

    def _close_camera(self, camera: StereoSource | None) -> dict[str, Any]:
        """Close the camera now and read its counts: the source's exact split of what the
        frames' `dropped_before` summed, and the frames it read and still held."""
        if camera is None:
            return {}
        try:
            camera.close()
        except Exception as exc:
            self.control.fail(exc)
        stats = camera.stats
        self.counters.set_drops("camera", stats.dropped_by_device)
        self.counters.set_drops("camera_queue", stats.dropped_by_consumer)
        sync = self._sync
        return {"delivered": stats.delivered, "unread_at_stop": stats.queued,
                "first_sequence": None if sync is None else sync.first_sequence,
                "last_sequence": None if sync is None else sync.last_sequence}  # fmt: skip

    def _close_tracker(self) -> dict[str, Any]:
        tracker = self.devices.tracker
        try:
            tracker.close()
        except Exception as exc:
            self.control.fail(exc)
        stats = tracker.stats
        return {"lost_by_driver": stats.lost, "lost_in_resets": stats.lost_in_resets,
                "queue_dropped": stats.queue_dropped, "polls": stats.polls,
                "samples": stats.samples, "priority": getattr(tracker, "priority", ""),
                "stats": stats.as_dict()}  # fmt: skip

    def _close_outputs(self) -> dict[str, dict[str, Any]]:
        figures = {}
        for output in self.outputs:
            try:
                figures[output.name] = output.close()
            except Exception as exc:
                self.control.fail(exc)
        return figures


def _describe(error: BaseException) -> str:
    text = str(error) or type(error).__name__
    return text if isinstance(error, DeviceStalledError) else f"{type(error).__name__}: {text}"


def _rss_mb() -> float:
    """The resident set size now, MB (Linux /proc; the peak where that is missing)."""
    try:
        with open("/proc/self/statm", encoding="ascii") as statm:
            pages = int(statm.read().split()[1])
        return pages * resource.getpagesize() / 2**20
    except (OSError, ValueError, IndexError):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
