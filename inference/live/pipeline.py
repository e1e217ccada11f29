"""The live pipeline: devices → sync → rectify → depth, labels, pose → semantic TSDF → chunk maps,
while the camera moves.

Stages and the threads they run in (the tracker driver has a process of its own,
`hw.ndi.driver_process`)::

    tracker process ─ samples ─┐
                               ├─ arrivals (arrival order) → sync (this thread) ─┐
    camera thread ── frames ───┘                                                 │
                                                     skip point: keep the newest ┘
                                  inference thread: rectify, nets (or truth), pose
                                                     bounded queue (waits: no skip)
                                  fusion thread: semantic TSDF, chunks
                                                     queue of closed chunks
                                  output thread: chunk PLY files

Back-pressure has one outlet. The synchroniser hands each frame, with its pose, to a one-frame
slot in front of the inference thread; a frame still waiting there when the next arrives is
replaced by it and counted (``dropped["busy"]``). Everything after the slot waits rather than
drops, so latency is bounded by one slot plus one queued frame, and memory by the same. Frames
lost before the slot are counted too, by where they were lost: by the camera (sequence gaps,
``camera``) or by the camera's own source queue (``camera_queue``, when this thread fell
behind). onnxruntime and Open3D release the interpreter lock, so inference and fusion overlap
on two cores; Python work per frame (sync, bookkeeping) is small.

Poses (`pose`): ``tracker`` — the synchronised tracker pose through hand-eye; ``network`` —
the pose net's relative motions chained from the first frame's tracker (or true) pose;
``gt`` — the simulator's truth. Depth and labels (`depth`): ``network`` or ``gt``. Frames are
fused in the rectified left camera: ``T_world_rect = T_world_cam · T_cam_rect``.

Outputs (`LiveOutput`: OpenIGTLink, a viewer) watch the run off the main path: each hook is
called from the stage that has the data — `on_sample` from the synchroniser's thread for every
tracker sample, `on_frame` from the fusion thread after each frame, `on_partial` from the fusion
thread at most every `partial_every_s` with the open chunk's map so far (only while an output
wants it, asked at each tick; the time it takes is timed as ``partial_map``), `on_chunk` from
the output thread with each closed chunk — and must return at once (queue the work, skip and
count when behind), so that a slow output can never stall or drop frames from the pipeline.
`close()` ends each one and gives its figures for the report (`LiveResult.outputs`).

Stopping: at the end of the camera's stream, after `seconds`, on `stop()` (Ctrl-C), or on a
failure — a device that delivers nothing for `stall_s` (`DeviceStalledError`), a driver that
gives up, a stage that raises. Each but the last hands over what the synchroniser still holds
and drains every frame past it, so each frame received is counted where it ended; a stage that
raises stops the stages at once (the frames in their queues are let go). Every path closes the
last chunk and returns a `LiveResult` whose `state` and `error` say what happened; the caller
writes the report (`inference.live.report`) either way.
"""

from __future__ import annotations

import array
import collections
import contextlib
import queue
import resource
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, TextIO

import numpy as np

from capture.arrivals import Arrival, forward_frames, forward_samples
from hw.endoscope.source import StereoSource
from hw.ndi.errors import NdiTimeoutError
from hw.ndi.sample import ToolSample
from inference.fusion.chunks import ChunkFuser, ChunkPolicy
from inference.fusion.run_record import RunRecord, WrittenChunk
from inference.fusion.types import ChunkMap, LabelledGeometry, Prediction, RectifiedFrame
from inference.fusion.volume import VolumeConfig
from inference.live.devices import Devices
from inference.live.errors import DeviceStalledError, LiveUsageError
from sync.synchronizer import SyncedFrame, Synchronizer

POSES = ("tracker", "network", "gt")
_NO_MESH = LabelledGeometry(np.zeros((0, 3), np.float32), np.zeros(0, np.uint8),
                            np.zeros((0, 3), np.uint8))  # fmt: skip
DEPTHS = ("network", "gt")
_POLL_S = 0.05


@dataclass(frozen=True)
class LiveConfig:
    """One run: the `pose` and `depth` sources (see the module docstring); `seconds` of camera
    time (None: until the stream ends or `stop`); the fusion `volume` and chunk `policy`;
    `stall_s`, how long a device may deliver nothing; `first_sample_timeout_s` for the
    tracker's first sample; `fusion_queue` frames between inference and fusion; Open3D and
    OpenCV `threads`, and onnxruntime's `onnx_threads`; `status_every_s` between status
    lines; `partial_every_s` between partial maps for the outputs that want them."""

    pose: str = "tracker"
    depth: str = "network"
    seconds: float | None = None
    volume: VolumeConfig = field(default_factory=VolumeConfig)
    policy: ChunkPolicy = field(default_factory=ChunkPolicy)
    stall_s: float = 2.0
    first_sample_timeout_s: float = 10.0
    fusion_queue: int = 1
    threads: int = 2
    onnx_threads: int = 2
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
        return self.depth == "network" or self.pose == "network"

    @property
    def needs_truth(self) -> bool:
        return self.depth == "gt" or self.pose == "gt"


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
class _Job:
    """A synchronised frame on its way: the frame and its tracker pose, the simulator's truth
    (or None), and when it reached the synchroniser's output (host ns)."""

    synced: SyncedFrame
    truth: Any
    t_synced_ns: int


@dataclass
class _Fused:
    frame: RectifiedFrame
    prediction: Prediction
    T_world_cam: np.ndarray | None
    t_received_ns: int
    stage_ms: dict[str, float]


@dataclass
class LiveResult:
    """What a run did: `state` ("complete", "stopped" by the user, or "failed" with `error`),
    its figures (`figures()`), the written chunks and the per-frame record for the report."""

    state: str
    error: str | None
    record: RunRecord
    chunks: list[WrittenChunk]
    counters: dict[str, Any]
    timings: dict[str, Any]
    memory_mb: list[tuple[float, float]]
    tracker: dict[str, Any]
    skipped: dict[str, list[int]]
    truth_files: dict[int, Path]
    outputs: dict[str, dict[str, Any]] = field(default_factory=dict)


class _Slot:
    """The skip point: holds one job; `put` replaces a waiting one and returns it."""

    def __init__(self) -> None:
        self._job: _Job | None = None
        self._cond = threading.Condition()

    def put(self, job: _Job) -> _Job | None:
        with self._cond:
            replaced, self._job = self._job, job
            self._cond.notify()
            return replaced

    @property
    def waiting(self) -> bool:
        with self._cond:
            return self._job is not None

    def take(self, timeout: float) -> _Job | None:
        with self._cond:
            if self._job is None:
                self._cond.wait(timeout)
            job, self._job = self._job, None
            return job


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
            raise LiveUsageError("--depth gt and --pose gt need the simulated rig (--sim)")
        self.devices, self.config, self.nets = devices, config, nets
        self.rectifier = rectifier
        self.chunk_written = chunk_written
        self.outputs = tuple(outputs)
        self.truth_dir = truth_dir if devices.truth is not None else None
        self.status = status
        T_cam_rect = np.eye(4)
        T_cam_rect[:3, :3] = np.asarray(rectifier.R1).T
        T_sensor_cam = devices.calibration.T_sensor_cam
        assert T_sensor_cam is not None
        self._T_sensor_rect = np.asarray(T_sensor_cam, np.float64) @ T_cam_rect
        self._T_cam_rect = T_cam_rect
        self._K = np.asarray(rectifier.K, np.float64)
        self._baseline_mm = float(rectifier.baseline_mm)
        self._stop = threading.Event()  # stop() or a failure: finish up
        self._input_done = threading.Event()  # no more frames will reach the slot
        self._slot = _Slot()
        self._to_fusion: queue.Queue[_Fused | None] = queue.Queue(config.fusion_queue)
        self._to_output: queue.Queue[ChunkMap | None] = queue.Queue()
        self._arrivals: queue.Queue[Arrival] = queue.Queue()
        self._failures: list[BaseException] = []
        # a stage thread failed (not a device): the stages stop without draining their queues
        self._stage_failed = threading.Event()
        self._lock = threading.Lock()
        self.counters: dict[str, Any] = {
            "frames_received": 0, "frames_synced": 0, "frames_inferred": 0, "frames_fused": 0,
            "samples": 0, "dropped": collections.Counter(),
            "refused_by_sync": collections.Counter(),
            "tracker_gaps": 0, "longest_tracker_gap_s": 0.0, "chunks": 0,
            "tracker_lost_at_ns": [],
        }  # fmt: skip
        # per frame, 8 bytes a value: an hour at 25 fps is a few MB a stage
        self.timings: dict[str, array.array[float]] = collections.defaultdict(
            lambda: array.array("d")
        )
        self._fusion_state = {"chunk": 0, "frames_in_chunk": 0, "blocks": 0, "capacity": 0}
        self._record = RunRecord()
        self._chunks: list[WrittenChunk] = []
        self._memory: list[tuple[float, float]] = []
        self._last_frame: dict[int, int] = {}  # tracker frame number per handle
        self._truths: dict[int, Any] = {}  # simulator truth of the frames in the synchroniser
        self._fuser_skipped: dict[str, list[int]] = {}
        self._chain: np.ndarray | None = None  # the network pose chain's current pose
        self._last_sensor_sample = time.monotonic()  # for the status line: a silent tracker
        self._truth_files: dict[int, Path] = {}  # chunk index → its frames' truth, for scoring

    def stop(self) -> None:
        """Finish the run: no new frames; what is past the skip point is still fused."""
        self._stop.set()

    # ------------------------------------------------------------------------------ run
    def run(self) -> LiveResult:
        """Run until the stream ends, `seconds` pass, `stop()` or a failure; see the module
        docstring. Device and stage failures end up in the result, not raised."""
        threads = [threading.Thread(target=self._guard, args=(f,), name=f"live-{n}", daemon=True)
                   for n, f in (("inference", self._inference_loop),
                                ("fusion", self._fusion_loop),
                                ("output", self._output_loop))]  # fmt: skip
        for thread in threads:
            thread.start()
        state, error = "complete", None
        camera: StereoSource | None = None
        readers: list[threading.Thread] = []
        started = time.monotonic()
        try:
            self._warm_up()
            synchronizer, camera, readers = self._start_devices()
            started = time.monotonic()
            try:
                self._sync_loop(synchronizer, started)
                if self._stop.is_set() and not self._failures:
                    state = "stopped"
            except Exception as exc:  # a device failed: what it delivered is still fused
                self._failures.append(exc)
            self._flush(synchronizer)
        except KeyboardInterrupt:
            state = "stopped"
        except Exception as exc:  # a device failed: reported, not raised
            self._failures.append(exc)
        finally:
            self._stop.set()
            self._input_done.set()
            for thread in threads:
                thread.join()
            for reader in readers:
                reader.join(5)
            if camera is not None:
                camera.close()
            tracker_stats = self._close_tracker()
            outputs = self._close_outputs()
        if self._failures:
            state, error = "failed", _describe(self._failures[0])
        self.counters["seconds"] = time.monotonic() - started
        if camera is not None:  # the source's exact split of what `dropped_before` summed
            stats = camera.stats
            self.counters["dropped"]["camera"] = stats.dropped_by_device
            self.counters["dropped"]["camera_queue"] = stats.dropped_by_consumer
        self._record.chunks = self._chunks
        self._record.resolve(self._fuser_skipped)
        return LiveResult(
            state=state, error=error, record=self._record, chunks=self._chunks,
            counters=self.counters, timings=dict(self.timings), memory_mb=self._memory,
            tracker=tracker_stats, skipped=self._fuser_skipped, truth_files=self._truth_files,
            outputs=outputs,
        )  # fmt: skip

    def _warm_up(self) -> None:
        """Run every stage once on a blank frame before the devices start: the first call of
        the nets, the remap and Open3D's integration and meshing set up buffers and thread
        pools (hundreds of ms), which would otherwise stall the first live frames."""
        w, h = self.rectifier.size
        raw_h, raw_w = (int(v) for v in self.devices.calibration.image_size[::-1])
        blank = np.zeros((raw_h, raw_w, 3), np.uint8)
        left, right = self.rectifier.apply(blank, blank)
        depth = np.full((h, w), np.float32(self.config.volume.depth_max_mm / 2))
        probs = None
        if self.nets is not None:
            for _ in range(2):  # the second call runs the pose net too
                probs = self.nets(np.ascontiguousarray(left[..., ::-1])).probs
            self.nets.reset()
        frame = RectifiedFrame(t_ns=0, index=0, left=left, right=right, K=self._K,
                               baseline_mm=self._baseline_mm)  # fmt: skip
        labels = np.ones((h, w), np.uint8)
        fuser = ChunkFuser(self.config.volume, self.config.policy)
        fuser.add(frame, Prediction(depth_mm=depth, labels=labels, probs=probs), np.eye(4))
        fuser.finish()

    def _start_devices(self) -> tuple[Synchronizer, StereoSource, list[threading.Thread]]:
        """Power up, then the tracker (connect, start, first sample), then the camera; the
        two arrival threads."""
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
                                    buffer_capacity=1024)  # fmt: skip
        tracker.start()
        first = tracker.get(timeout=config.first_sample_timeout_s)
        if first is None:
            raise NdiTimeoutError(f"the tracker on {tracker.port} delivered no sample within "
                                  f"{config.first_sample_timeout_s} s of TSTART")  # fmt: skip
        self._count_sample(first)
        for output in self.outputs:
            output.on_sample(first)
        synchronizer.on_sample(first)
        camera = self.devices.start_camera()
        arrivals, stop = self._arrivals, self._stop
        readers = [threading.Thread(target=forward_frames, name="live-camera", daemon=True,
                                    args=(camera, arrivals, stop, self.devices.truth)),
                   threading.Thread(target=forward_samples, name="live-tracker", daemon=True,
                                    args=(self.devices.tracker, arrivals, stop))]  # fmt: skip
        for reader in readers:
            reader.start()
        return synchronizer, camera, readers

    def _sync_loop(self, synchronizer: Synchronizer, started: float) -> None:
        config = self.config
        end = None if config.seconds is None else started + config.seconds
        last_frame = last_sample = last_status = time.monotonic()
        last_frame += self.devices.first_frame_wait_s  # the stall bound runs from then
        while not self._stop.is_set():
            now = time.monotonic()
            if end is not None and now > end:
                return
            if now - last_status >= config.status_every_s:
                last_status = now
                self._sample_memory(now - started)
                if self.status is not None:
                    print(self.status_line(now - started), file=self.status, flush=True)
            try:
                kind, item, truth = self._arrivals.get(timeout=_POLL_S)
            except queue.Empty:
                kind, item, truth = "idle", None, None
            now = time.monotonic()
            if kind == "error":
                raise item
            if kind == "end":
                return
            if kind == "sample":
                if item.handle == synchronizer.handle:
                    gap = now - last_sample
                    if gap > 4 * 0.025:
                        self.counters["tracker_gaps"] += 1
                    self.counters["longest_tracker_gap_s"] = max(
                        self.counters["longest_tracker_gap_s"], gap
                    )
                    last_sample = self._last_sensor_sample = now
                self._count_sample(item)
                for output in self.outputs:
                    output.on_sample(item)
                ready = synchronizer.on_sample(item)
            elif kind == "frame":
                last_frame = now
                self.counters["frames_received"] += 1
                self.counters.setdefault("first_frame_ns", item.t_ns)
                self.counters["last_frame_ns"] = item.t_ns
                self.counters["dropped"]["camera"] += item.dropped_before
                self._truths[item.sequence] = truth
                ready = synchronizer.on_frame(item)
            else:
                ready = synchronizer.advance(time.monotonic_ns())
            for synced in ready:
                self._hand_over(synced)
            if now - last_frame > config.stall_s:
                raise DeviceStalledError(f"the camera delivered no frame for {config.stall_s} s "
                                         "(stalled or unplugged)")  # fmt: skip

    def _flush(self, synchronizer: Synchronizer) -> None:
        """The frames the synchroniser still holds go through the slot, each waiting for the
        inference thread to take the one before (nothing more arrives to replace them)."""
        for synced in synchronizer.flush():
            while self._slot_busy() and not self._stage_failed.is_set():
                time.sleep(0.005)
            self._hand_over(synced)
        while self._slot_busy() and not self._stage_failed.is_set():
            time.sleep(0.005)

    def _hand_over(self, synced: SyncedFrame) -> None:
        self.counters["frames_synced"] += 1
        if synced.T_world_sensor is None:
            self.counters["refused_by_sync"][synced.reason.name.lower()] += 1
        truth = self._truths.pop(synced.frame.sequence, None)
        replaced = self._slot.put(_Job(synced, truth, time.monotonic_ns()))
        if replaced is not None:
            with self._lock:
                self.counters["dropped"]["busy"] += 1

    def _slot_busy(self) -> bool:
        return self._slot.waiting

    # ------------------------------------------------------------------------ arrivals
    def _count_sample(self, sample: Any) -> None:
        """Frames the tracker measured and this process never received: gaps in each tool's
        frame numbers, end to end (driver, process boundary and queues)."""
        self.counters["samples"] += 1
        last = self._last_frame.get(sample.handle)
        if last is not None:
            step = (sample.frame - last) & 0xFFFFFFFF
            if 1 < step < 1 << 31:
                self.counters["dropped"]["tracker"] += step - 1
                self.counters["tracker_lost_at_ns"].append(sample.t_ns)
        self._last_frame[sample.handle] = sample.frame

    # -------------------------------------------------------------------------- stages
    def _guard(self, loop: Callable[[], None]) -> None:
        try:
            loop()
        except BaseException as exc:
            self._failures.append(exc)
            self._stage_failed.set()
            self._stop.set()
            self._input_done.set()
            for q in (self._to_fusion, self._to_output):
                _put_nowait_dropping(q, None)

    def _inference_loop(self) -> None:
        try:
            while True:
                job = self._slot.take(_POLL_S)
                if job is None:
                    if self._input_done.is_set() and not self._slot_busy():
                        return
                    continue
                fused = self._infer(job)
                with self._lock:
                    self.counters["frames_inferred"] += 1
                while not self._put(self._to_fusion, fused):
                    if self._stage_failed.is_set():
                        return
        finally:
            if self._stage_failed.is_set():
                _put_nowait_dropping(self._to_fusion, None)
            else:
                self._to_fusion.put(None)

    def _fusion_loop(self) -> None:
        import open3d as o3d

        o3d.utility.set_max_threads(self.config.threads)
        fuser = ChunkFuser(self.config.volume, self.config.policy)
        self._fuser_skipped = fuser.skipped
        last_partial = time.monotonic()
        try:
            while True:
                item = self._to_fusion.get()
                if item is None:
                    break
                start = time.perf_counter()
                closed = fuser.add(item.frame, item.prediction, item.T_world_cam)
                done_ns = time.monotonic_ns()
                item.stage_ms["fusion"] = (time.perf_counter() - start) * 1e3
                self._record.add(item.frame, item.T_world_cam)
                with self._lock:
                    for name, ms in item.stage_ms.items():
                        self.timings[name].append(ms)
                    self.timings["latency"].append((done_ns - item.t_received_ns) / 1e6)
                    self.timings["done_s"].append(done_ns / 1e9)
                    self.counters["frames_fused"] = fuser.fused
                for output in self.outputs:
                    output.on_frame(item.frame, item.prediction, item.T_world_cam)
                for chunk in closed:
                    self._to_output.put(chunk)
                self._update_fusion_state(fuser)
                partial = [output for output in self.outputs if output.wants_partial]
                if partial and time.monotonic() - last_partial >= self.config.partial_every_s:
                    last_partial = time.monotonic()
                    mesh = fuser.partial_mesh()
                    with self._lock:
                        self.timings["partial_map"].append((time.monotonic() - last_partial) * 1e3)
                    if mesh is not None:
                        for output in partial:
                            output.on_partial(fuser.open_state()[0], mesh)
            last = fuser.finish()
            if last is not None:
                self._to_output.put(last)
        finally:
            self._to_output.put(None)

    def _output_loop(self) -> None:
        """Each closed chunk: its files (`chunk_written`: the PLY maps, cheap), the outputs'
        `on_chunk`, and for a simulated run its frames' true depth and poses spilled to
        `truth_dir` for scoring after the run; then its mesh and that depth are let go, so
        that a long run's memory stays flat. Pictures and scores wait for the end of the run:
        Open3D's ray casting holds the interpreter lock for hundreds of ms, which would stall
        every stage (and the simulated camera) if done now."""
        while (chunk := self._to_output.get()) is not None:
            written = self.chunk_written(chunk)
            for output in self.outputs:
                output.on_chunk(chunk)
            if self.truth_dir is not None:
                depth, poses = self._record.truth_of(chunk.frames)
                if poses:
                    path = self.truth_dir / f"chunk_{chunk.index:03d}.npz"
                    np.savez(path, depth_mm=np.stack(depth), T_world_cam=np.stack(poses))
                    self._truth_files[chunk.index] = path
            self._record.forget_depth(chunk.frames)
            written.mesh = _NO_MESH
            self._chunks.append(written)
            with self._lock:
                self.counters["chunks"] = len(self._chunks)

    def _infer(self, job: _Job) -> _Fused:
        """Rectify, predict and pose one frame."""
        frame, truth = job.synced.frame, job.truth
        ms: dict[str, float] = {"sync_wait": (job.t_synced_ns - frame.t_ns) / 1e6}
        start = time.perf_counter()
        left_bgr, right_bgr = self.rectifier.apply(frame.left, frame.right)
        depth_true = labels_true = T_true = None
        if truth is not None:
            depth_true = self.rectifier.depth(truth.left_depth_mm)
            labels_true = self.rectifier.labels(truth.left_labels)
            T_true = np.asarray(truth.T_world_cam) @ self._T_cam_rect
        T_tracker = None
        if job.synced.T_world_sensor is not None:
            T_tracker = job.synced.T_world_sensor @ self._T_sensor_rect
        rect = RectifiedFrame(
            t_ns=job.synced.t_ns, index=frame.sequence,
            left=np.ascontiguousarray(left_bgr[..., ::-1]),
            right=np.ascontiguousarray(right_bgr[..., ::-1]), K=self._K,
            baseline_mm=self._baseline_mm, T_world_cam=T_tracker, depth_mm=depth_true,
            labels=labels_true, T_world_cam_true=T_true,
        )  # fmt: skip
        ms["rectify"] = (time.perf_counter() - start) * 1e3
        prediction = self._predict(rect, ms)
        return _Fused(rect, prediction, self._pose(rect, prediction), frame.t_ns, ms)

    def _predict(self, frame: RectifiedFrame, ms: dict[str, float]) -> Prediction:
        if self.config.depth == "network":
            prediction = self.nets(frame.left)
            ms.update(prediction.net_ms)
            return prediction
        assert frame.depth_mm is not None and frame.labels is not None
        T_prev_cur = None
        if self.config.pose == "network":
            T_prev_cur, net_ms = self.nets.motion(frame.left)
            ms.update(net_ms)
        return Prediction(depth_mm=frame.depth_mm, labels=frame.labels, T_prev_cur=T_prev_cur)

    def _pose(self, frame: RectifiedFrame, prediction: Prediction) -> np.ndarray | None:
        if self.config.pose == "tracker":
            return frame.T_world_cam
        if self.config.pose == "gt":
            return frame.T_world_cam_true
        if self._chain is None or prediction.T_prev_cur is None:  # the chain's anchor
            anchor = frame.T_world_cam if frame.T_world_cam is not None else frame.T_world_cam_true
            self._chain = None if anchor is None else np.asarray(anchor, np.float64)
        else:
            self._chain = self._chain @ prediction.T_prev_cur
        return self._chain

    # ------------------------------------------------------------------------ helpers
    @staticmethod
    def _put(q: queue.Queue[Any], item: Any) -> bool:
        try:
            q.put(item, timeout=_POLL_S)
            return True
        except queue.Full:
            return False

    def _update_fusion_state(self, fuser: ChunkFuser) -> None:
        index, frames, blocks, capacity = fuser.open_state()
        self._fusion_state = {"chunk": index, "frames_in_chunk": frames, "blocks": blocks,
                              "capacity": capacity}  # fmt: skip

    def _sample_memory(self, t_s: float) -> None:
        self._memory.append((t_s, _rss_mb()))

    def _close_outputs(self) -> dict[str, dict[str, Any]]:
        figures = {}
        for output in self.outputs:
            try:
                figures[output.name] = output.close()
            except Exception as exc:
                self._failures.append(exc)
        return figures

    def _close_tracker(self) -> dict[str, Any]:
        tracker = self.devices.tracker
        try:
            tracker.close()
        except Exception as exc:
            self._failures.append(exc)
        stats = tracker.stats
        return {"lost_by_driver": stats.lost, "lost_in_resets": stats.lost_in_resets,
                "queue_dropped": stats.queue_dropped, "polls": stats.polls,
                "samples": stats.samples, "priority": getattr(tracker, "priority", ""),
                "stats": stats.as_dict()}  # fmt: skip

    def status_line(self, t_s: float) -> str:
        """One line: rates, per-stage ms, latency, drops, blocks and chunk progress."""
        with self._lock:
            c, timings = self.counters, {k: v[-50:] for k, v in self.timings.items()}
            dropped = dict(c["dropped"])
        done = timings.get("done_s", [])
        out_fps = (len(done) - 1) / (done[-1] - done[0]) if len(done) > 1 else 0.0
        span_s = (c.get("last_frame_ns", 0) - c.get("first_frame_ns", 0)) / 1e9
        in_fps = (c["frames_received"] - 1) / span_s if span_s > 0 else 0.0
        stages = " ".join(f"{name} {np.mean(timings[name]):.0f}"
                          for name in ("rectify", "depth", "seg", "pose", "fusion")
                          if timings.get(name))  # fmt: skip
        latency = timings.get("latency", [])
        p50, p95 = np.percentile(latency, [50, 95]) if latency else (0.0, 0.0)
        drops = " ".join(f"{k} {v}" for k, v in sorted(dropped.items()) if v) or "none"
        f = self._fusion_state
        silent_s = time.monotonic() - self._last_sensor_sample
        refused = sum(c["refused_by_sync"].values())
        trouble = (f" | no pose: {refused} frames" if refused else "") + (
            f" | TRACKER SILENT {silent_s:.1f} s" if silent_s > 0.5 else "")  # fmt: skip
        return (f"live {t_s:5.1f} s | in {in_fps:4.1f} fps | out {out_fps:4.1f} fps | "
                f"{stages} ms | latency p50 {p50:.0f} p95 {p95:.0f} ms | dropped {drops} | "
                f"blocks {f['blocks']}/{f['capacity']} | chunk {f['chunk']} "
                f"({f['frames_in_chunk']}/{self.config.policy.max_frames}) | "
                f"{c['chunks']} written{trouble}")  # fmt: skip


def _put_nowait_dropping(q: queue.Queue[Any], item: Any) -> None:
    """Put `item` even on a full queue (its oldest entry makes room): a failure's wake-up."""
    while True:
        try:
            q.put_nowait(item)
            return
        except queue.Full:
            with contextlib.suppress(queue.Empty):
                q.get_nowait()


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
