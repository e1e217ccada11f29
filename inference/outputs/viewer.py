"""A live 3D view of a run through the rerun SDK (`ViewerOutput`, a
`inference.live.pipeline.LiveOutput`): into a recording (``--viewer FILE.rrd``, opened with
``rerun FILE.rrd``) or to viewers that connect while it runs (``--viewer serve[:[HOST:]PORT]``,
a gRPC server on 127.0.0.1:9876 unless told otherwise: ``rerun rerun+http://HOST:PORT/proxy``).
rerun-sdk is an optional extra (``pip install 'arthromap[viewer]'``): its wheel is large.

What is logged, in the tracker's world frame in mm:

=============================  ==================  ==========================================
entity                         archetype           content
=============================  ==================  ==========================================
``/``                          AnnotationContext   the classes: names and the paper colours
``world/camera``               Transform3D         ``T_world_cam`` of each frame (the
                                                   rectified left camera's pose used for
                                                   fusion)
``world/camera/image``         Pinhole             the rectified intrinsics ``K`` (static)
``world/camera/image/rgb``     Image               the rectified left image (at most
                                                   `image_hz` a second, as depth and labels)
``world/camera/image/depth``   DepthImage          depth, mm (one unit a mm, as the world)
``world/camera/image/labels``  SegmentationImage   the class of each pixel
``world/trajectory/<k>``       LineStrips3D        the camera centres, `SEGMENT_FRAMES` a strip
``world/map/chunk_<NNN>``      Mesh3D              chunk N's map, in class colours, as it
                                                   closes (after its partial maps, when
                                                   `partial_maps`)
=============================  ==================  ==========================================

Timelines: ``host_time`` (the frame's host time, ``time.monotonic_ns()``, as a duration) and
``frame`` (the session's frame index); a chunk's map is logged at its last frame's.

The hooks queue the work for one thread (``viewer``) and return: at most `queue_frames` frames
wait (the oldest is skipped and counted beyond that); chunk maps always wait, a partial map is
replaced by a newer one of the same chunk. ``view_ms`` is that thread's CPU time per frame
(its wall time would count the waits for the interpreter lock that the pipeline holds).
"""

from __future__ import annotations

import array
import collections
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hw.ndi.sample import ToolSample
from inference.fusion.types import ChunkMap, LabelledGeometry, Prediction, RectifiedFrame
from inference.outputs.address import LOCAL_HOST, format_address, parse_address
from inference.outputs.errors import (
    OutputAddressError,
    OutputFailedError,
    OutputUsageError,
    ViewerUnavailableError,
)

SERVE = "serve"
DEFAULT_SERVE_PORT = 9876  # the rerun viewer's default
SERVE_MEMORY = "256MiB"  # what a served view keeps for viewers that connect late (the newest)
SEGMENT_FRAMES = 100
IMAGE_PLANE_MM = 5.0  # how far from the camera the viewer draws its image, mm
INSTALL_HINT = "pip install -e '.[viewer]' in the checkout (or pip install 'arthromap[viewer]')"


@dataclass(frozen=True)
class ViewerTarget:
    """Where the view goes: a recording `path`, or a server on (`host`, `port`)."""

    path: Path | None = None
    host: str = LOCAL_HOST
    port: int = DEFAULT_SERVE_PORT

    @classmethod
    def parse(cls, text: str, *, force: bool = False) -> ViewerTarget:
        """``FILE.rrd``, ``serve`` or ``serve:[HOST:]PORT``. A recording that exists is
        refused unless `force` (then it is replaced); nothing is opened here."""
        if text == SERVE or text.startswith(SERVE + ":"):
            if text == SERVE:
                return cls()
            host, port = parse_address(text[len(SERVE) + 1 :], "--viewer serve:")
            if port == 0:
                raise OutputUsageError(f"--viewer {text!r}: the port must be 1 … 65535")
            return cls(host=host, port=port)
        path = Path(text)
        if path.suffix != ".rrd":
            raise OutputUsageError(f"--viewer {text!r}: expected FILE.rrd, serve or "
                                   "serve:[HOST:]PORT")  # fmt: skip
        if path.exists() and not (force and path.is_file()):
            why = "is not a file" if not path.is_file() else "exists (use --force to replace it)"
            raise OutputUsageError(f"--viewer {path}: {why}")
        return cls(path=path)

    def __str__(self) -> str:
        return str(self.path) if self.path is not None else f"{SERVE}:{self.address}"

    @property
    def address(self) -> str:
        return format_address(self.host, self.port)


def load_rerun() -> Any:
    """The rerun SDK, or `ViewerUnavailableError` saying how to install it."""
    try:
        import rerun
    except ImportError as exc:
        raise ViewerUnavailableError(f"--viewer needs the rerun SDK, an optional extra: "
                                     f"{INSTALL_HINT}") from exc  # fmt: skip
    return rerun


@dataclass
class _Frame:
    frame: RectifiedFrame
    prediction: Prediction
    T_world_cam: np.ndarray | None
    images: bool  # whether its images are logged (see `image_hz`)


@dataclass
class _Map:
    index: int
    mesh: LabelledGeometry
    t_ns: int
    frame_index: int
    closed: bool


class ViewerOutput:
    """The live view of a run into `target` (a `ViewerTarget`, see the module docstring): the
    pose with every frame, the images at most `image_hz` a second of the frames' host time
    (None: with every frame; an image set costs about a ms to log, see bench/live.py), each
    chunk's map as it closes, and the open chunk's map too when `partial_maps` (the pipeline
    extracts those in its fusion thread, which costs it: ask for them when another output
    does anyway). No I/O until `start()`; `close()` flushes, ends it and returns its figures
    (idempotent)."""

    name = "viewer"

    def __init__(self, target: ViewerTarget, *, image_hz: float | None = 5.0,
                 partial_maps: bool = False, queue_frames: int = 4) -> None:  # fmt: skip
        if queue_frames < 1:
            raise OutputUsageError(f"ViewerOutput queue_frames must be >= 1, got {queue_frames}")
        if image_hz is not None and not image_hz > 0:
            raise OutputUsageError(f"ViewerOutput image_hz must be > 0 or None, got {image_hz}")
        self._image_period_ns = 0 if image_hz is None else round(1e9 / image_hz)
        self.wants_partial = partial_maps
        self._last_image_ns: int | None = None
        self.target = target
        self._queue_frames = queue_frames
        self._cond = threading.Condition()
        self._items: collections.deque[_Frame | _Map] = collections.deque()
        self._frames_waiting = 0
        self._closing = False
        self._last_frame = (0, 0)  # (t_ns, index) of the newest frame handed in
        self._counts = collections.Counter({"frames": 0, "images": 0, "frames_skipped": 0,
                                            "partials": 0, "partials_replaced": 0,
                                            "chunks": 0})  # fmt: skip
        self._view_ms = array.array("d")  # 8 bytes a frame
        self._rr: Any = None
        self._rec: Any = None
        self._thread: threading.Thread | None = None
        self._failure: BaseException | None = None
        self._figures: dict[str, Any] | None = None
        self._strip: list[np.ndarray] = []  # the camera centres of the trajectory's last strip
        self._posed = 0  # frames with a pose so far
        self._pinhole_logged = False
        self._file_open = False

    # ----------------------------------------------------------------------- lifecycle
    def start(self) -> ViewerOutput:
        """Load the SDK (`ViewerUnavailableError` without it), open the server (a recording
        file opens with the first data, so that it may go into the run's new folder), log the
        classes and start the thread."""
        rr = self._rr = load_rerun()
        self._rec = rr.RecordingStream("arthromap")
        self._log_classes()
        if self.target.path is None:
            self._rec.set_sinks(rr.GrpcServerSink(bind_ip=self.target.host, port=self.target.port,
                                                  server_memory_limit=SERVE_MEMORY))  # fmt: skip
            try:  # the SDK does not raise when it cannot listen; its first flush does
                self._rec.flush(timeout_sec=5.0)
            except RuntimeError as exc:
                raise OutputAddressError(f"--viewer {self.target}: cannot serve there (in "
                                         f"use?): {exc}") from exc  # fmt: skip
        self._thread = threading.Thread(target=self._run, name="viewer")
        self._thread.start()
        return self

    def close(self) -> dict[str, Any]:
        """Log what waits, flush, close the recording or the server; the figures (see
        `figures`); `OutputFailedError` if the thread failed."""
        if self._figures is None:
            if self._thread is not None:
                with self._cond:
                    self._closing = True
                    self._cond.notify()
                self._thread.join()
            self._figures = self.figures()
            if self._failure is not None:  # once: the figures say it after that
                raise OutputFailedError(f"--viewer {self.target}: {self._failure!r}") from (
                    self._failure
                )
        return self._figures

    def __enter__(self) -> ViewerOutput:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def figures(self) -> dict[str, Any]:
        """Frames logged (`frames`, `images` of them with their images) and skipped, maps
        logged (partial, closed), and ``view_ms``: the thread's CPU time per frame (mean, p95,
        max, n)."""
        if self._figures is not None:
            return self._figures
        with self._cond:
            counts, ms = dict(self._counts), np.asarray(self._view_ms)
        view_ms = {"mean": float(ms.mean()) if len(ms) else 0.0,
                   "p95": float(np.percentile(ms, 95)) if len(ms) else 0.0,
                   "max": float(ms.max()) if len(ms) else 0.0, "n": len(ms)}  # fmt: skip
        return {"target": str(self.target), **counts, "view_ms": view_ms,
                "error": None if self._failure is None else repr(self._failure)}  # fmt: skip

    # --------------------------------------------------------------------------- hooks
    def on_sample(self, sample: ToolSample) -> None:
        """Tool samples are not viewed (the camera's pose is, with each frame)."""

    def on_frame(self, frame: RectifiedFrame, prediction: Prediction,
                 T_world_cam: np.ndarray | None) -> None:  # fmt: skip
        with self._cond:
            if self._closing or self._thread is None:
                return
            self._last_frame = (frame.t_ns, frame.index)
            if self._frames_waiting >= self._queue_frames:
                oldest = next(i for i, item in enumerate(self._items) if isinstance(item, _Frame))
                del self._items[oldest]
                self._frames_waiting -= 1
                self._counts["frames_skipped"] += 1
            last = self._last_image_ns
            images = last is None or frame.t_ns - last >= self._image_period_ns
            if images:
                self._last_image_ns = frame.t_ns
            self._items.append(_Frame(frame, prediction, T_world_cam, images))
            self._frames_waiting += 1
            self._cond.notify()

    def on_partial(self, chunk_index: int, mesh: LabelledGeometry) -> None:
        self._post_map(_Map(chunk_index, mesh, *self._last_frame, closed=False))

    def on_chunk(self, chunk: ChunkMap) -> None:
        t_ns, index = self._last_frame
        if len(chunk.frames):
            t_ns, index = int(chunk.t_ns[-1]), chunk.frames[-1]
        self._post_map(_Map(chunk.index, chunk.mesh, t_ns, index, closed=True))

    def _post_map(self, item: _Map) -> None:
        with self._cond:
            if self._closing or self._thread is None:
                return
            for k, waiting in enumerate(self._items):
                if isinstance(waiting, _Map) and waiting.index == item.index and not waiting.closed:
                    del self._items[k]
                    self._counts["partials_replaced"] += 1
                    break
            self._items.append(item)
            self._cond.notify()

    # -------------------------------------------------------------------------- thread
    def _run(self) -> None:
        try:
            while True:
                with self._cond:
                    while not self._items and not self._closing:
                        self._cond.wait()
                    if not self._items:
                        break
                    item = self._items.popleft()
                    self._frames_waiting -= isinstance(item, _Frame)
                self._open_file()
                if isinstance(item, _Frame):
                    start = time.thread_time()
                    self._log_frame(item)
                    with self._cond:
                        self._view_ms.append((time.thread_time() - start) * 1e3)
                        self._counts["frames"] += 1
                        self._counts["images"] += item.images
                else:
                    self._log_map(item)
                    with self._cond:
                        self._counts["chunks" if item.closed else "partials"] += 1
            self._open_file()  # a run without a frame still leaves its recording
        except BaseException as exc:
            self._failure = exc
        finally:
            self._rec.flush()
            self._rec.disconnect()

    def _open_file(self) -> None:
        """The recording's file, with what was logged before it (the classes), on the first
        item: the run's folder (which may hold it) is made after `start`."""
        path = self.target.path
        if path is not None and not self._file_open:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._rec.set_sinks(self._rr.FileSink(path))
            self._file_open = True

    def _log_classes(self) -> None:
        from hw.classes import CLASS_COLOURS_BGR, CLASS_NAMES

        rr = self._rr
        self._class_rgb = np.ascontiguousarray(CLASS_COLOURS_BGR[:, ::-1], np.uint8)
        infos = [rr.AnnotationInfo(id=k, label=name, color=tuple(map(int, self._class_rgb[k])))
                 for k, name in enumerate(CLASS_NAMES)]  # fmt: skip
        self._rec.log("/", rr.AnnotationContext(infos), static=True)

    def _set_time(self, t_ns: int, index: int) -> None:
        self._rec.set_time("host_time", duration=np.timedelta64(t_ns, "ns"))
        self._rec.set_time("frame", sequence=index)

    def _log_frame(self, item: _Frame) -> None:
        rr, rec, frame, prediction = self._rr, self._rec, item.frame, item.prediction
        self._set_time(frame.t_ns, frame.index)
        if not self._pinhole_logged:
            rec.log("world/camera/image",
                    rr.Pinhole(image_from_camera=frame.K, resolution=frame.size,
                               camera_xyz=rr.ViewCoordinates.RDF,
                               image_plane_distance=IMAGE_PLANE_MM), static=True)  # fmt: skip
            self._pinhole_logged = True
        T = item.T_world_cam
        if T is not None:
            rec.log("world/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
            strip = self._posed // SEGMENT_FRAMES
            if self._posed and self._posed % SEGMENT_FRAMES == 0:  # from the last one's end
                self._strip = self._strip[-1:]
            self._strip.append(np.asarray(T[:3, 3], np.float32))
            self._posed += 1
            rec.log(f"world/trajectory/{strip:03d}", rr.LineStrips3D([np.stack(self._strip)]))
        if item.images:
            rec.log("world/camera/image/rgb", rr.Image(frame.left))
            rec.log("world/camera/image/depth", rr.DepthImage(prediction.depth_mm, meter=1.0))
            rec.log("world/camera/image/labels", rr.SegmentationImage(prediction.labels))

    def _log_map(self, item: _Map) -> None:
        rr, mesh = self._rr, item.mesh
        self._set_time(item.t_ns, item.frame_index)
        triangles = mesh.triangles if mesh.triangles is not None else np.zeros((0, 3), np.int32)
        labels = np.minimum(mesh.labels, len(self._class_rgb) - 1)
        self._rec.log(f"world/map/chunk_{item.index:03d}",
                      rr.Mesh3D(vertex_positions=mesh.vertices,
                                triangle_indices=triangles.astype(np.uint32),
                                vertex_normals=mesh.normals,
                                vertex_colors=self._class_rgb[labels]))  # fmt: skip
