"""OpenIGTLink out of a live run: `IgtlOutput`, a `inference.live.pipeline.LiveOutput` on top
of the lab's OpenIGTLink endpoint (`hw.igtl.server.IgtlServer`: the listener, the clients,
the per-client flow control, the late clients' state; see its docstring), for 3D Slicer's
OpenIGTLinkIF, PLUS or any OpenIGTLink client (`arthromap tracker --igtl` serves a tracker
alone on the same server). The messages and their device names:
`inference.outputs.igtl_messages`; poses go with every frame and tool sample, images at most
`image_hz` (default 5) a second, chunk maps as they close (and the open chunk's, as the
pipeline makes them).

Each hook only posts the newest message builder of its devices to the server, which packs and
sends them from its own thread, so that the hooks return at once whatever the clients do. A
client that connects late gets the current state first: the last pose of the camera and of
each tool, the last images, and the last `retain_meshes` chunk maps (older maps are let go, so
that a long run's memory stays flat). On `close()`, clients get up to `linger_s` to receive
what is waiting (the last chunk map), then the server closes.

The server's errors (`hw.igtl.errors`) reach callers as this package's
(`inference.outputs.errors`), chained to them: a bad option is an `OutputUsageError`, an
address that cannot be listened on an `OutputAddressError`, a failed server thread an
`OutputFailedError` from `close()`.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import numpy as np

from hw.igtl.address import DEFAULT_PORT, LOCAL_HOST
from hw.igtl.errors import IgtlAddressError, IgtlServerError, IgtlUsageError
from hw.igtl.messages import image_message, tool_device, transform_message
from hw.igtl.server import IgtlServer
from hw.ndi.sample import ToolSample
from inference.fusion.types import ChunkMap, LabelledGeometry, Prediction, RectifiedFrame
from inference.outputs.errors import OutputAddressError, OutputFailedError, OutputUsageError
from inference.outputs.igtl_messages import (
    CAMERA_DEVICE,
    CHUNK_PREFIX,
    DEPTH_DEVICE,
    LABELS_DEVICE,
    LEFT_DEVICE,
    chunk_device,
    mesh_message,
)

__all__ = ["DEFAULT_PORT", "IgtlOutput"]


class IgtlOutput:
    """An OpenIGTLink server on `address` (host, port; port 0: any free one, see `address`
    after `start`) streaming a live run (see the module docstring): poses with every frame,
    images at most `image_hz` a second of the frames' host time (None: with every frame; an
    image set costs a few ms to pack, checksum and send, see bench/live.py), each chunk's map
    as it closes, and the open chunk's map whenever the pipeline makes one when `partial_maps`
    (it extracts those in its fusion thread, which costs it). `backlog_mb`, `stall_s` and
    `linger_s` go to the server (`hw.igtl.server.IgtlServer`). No I/O until `start()`;
    `close()` ends it and returns its figures (idempotent)."""

    name = "igtl"

    def __init__(self, address: tuple[str, int] = (LOCAL_HOST, DEFAULT_PORT), *,
                 image_hz: float | None = 5.0, partial_maps: bool = True,
                 backlog_mb: float = 64.0, stall_s: float = 5.0, linger_s: float = 2.0,
                 retain_meshes: int = 8) -> None:  # fmt: skip
        if image_hz is not None and not image_hz > 0:
            raise OutputUsageError(f"IgtlOutput image_hz must be > 0 or None, got {image_hz}")
        if retain_meshes < 0:
            raise OutputUsageError(f"IgtlOutput retain_meshes must be >= 0, got {retain_meshes}")
        try:
            self._server = IgtlServer(address, backlog_mb=backlog_mb, stall_s=stall_s,
                                      linger_s=linger_s, retain={CHUNK_PREFIX: retain_meshes},
                                      name="--igtl")  # fmt: skip
        except IgtlUsageError as exc:
            raise OutputUsageError(str(exc)) from exc
        self._image_period_ns = 0 if image_hz is None else round(1e9 / image_hz)
        self._partial_maps = partial_maps
        self._last_image_ns: int | None = None
        self._last_frame_ns = 0
        self._lock = threading.Lock()
        self._samples_without_pose = 0
        self._figures: dict[str, Any] | None = None

    # ----------------------------------------------------------------------- lifecycle
    def start(self) -> IgtlOutput:
        """Listen on the address and start the server thread; `OutputAddressError` when the
        address is in use or cannot be bound."""
        try:
            self._server.start()
        except IgtlAddressError as exc:
            raise OutputAddressError(str(exc)) from exc
        return self

    @property
    def address(self) -> tuple[str, int]:
        """The (host, port) listened on (the real port when 0 was asked for)."""
        return self._server.address

    @property
    def wants_partial(self) -> bool:
        """Whether the pipeline should make the open chunk's map for it now: with
        `partial_maps`, while a client is connected (the map costs the fusion thread; a
        client that connects later gets the closed maps at once, the open one's next)."""
        return self._partial_maps and self._server.clients_now > 0

    def close(self) -> dict[str, Any]:
        """Stop: clients get up to `linger_s` for what waits, then every socket closes. The
        figures (see `figures`); `OutputFailedError` if the server thread failed."""
        if self._figures is None:
            try:
                self._server.close()
            except IgtlServerError as exc:  # once: the figures say it after that
                self._figures = self._figures_now()
                raise OutputFailedError(str(exc)) from exc
            self._figures = self._figures_now()
        return self._figures

    def __enter__(self) -> IgtlOutput:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --------------------------------------------------------------------------- hooks
    def on_sample(self, sample: ToolSample) -> None:
        """TRANSFORM ``Tool<handle>``: the tool's ``T_world_sensor`` (mm), when it has one."""
        T = sample.T_world_sensor
        if T is None:
            with self._lock:
                self._samples_without_pose += 1
            return
        self._server.post_transform(tool_device(sample.handle), T, sample.t_ns)

    def on_frame(self, frame: RectifiedFrame, prediction: Prediction,
                 T_world_cam: np.ndarray | None) -> None:  # fmt: skip
        """TRANSFORM ``CameraToTracker`` (when posed) and IMAGE ``LeftRectified``, ``Depth``
        and ``Labels`` (at most `image_hz` a second of the frames' host time), stamped with
        the frame's host time."""
        t_ns = frame.t_ns
        self._last_frame_ns = t_ns
        items: dict[str, Callable[[], Any]] = {}
        if T_world_cam is not None:
            items[CAMERA_DEVICE] = lambda: transform_message(CAMERA_DEVICE, T_world_cam, t_ns)
        last = self._last_image_ns
        if last is None or t_ns - last >= self._image_period_ns:
            self._last_image_ns = t_ns
            items[LEFT_DEVICE] = lambda: image_message(LEFT_DEVICE, frame.left, t_ns)
            items[DEPTH_DEVICE] = lambda: image_message(DEPTH_DEVICE, prediction.depth_mm, t_ns)
            items[LABELS_DEVICE] = lambda: image_message(LABELS_DEVICE, prediction.labels, t_ns)
        if items:
            self._server.post(items)

    def on_partial(self, chunk_index: int, mesh: LabelledGeometry) -> None:
        """POLYDATA ``MapChunk<chunk_index>``: the open chunk's map so far (its closed map
        replaces it under the same name)."""
        device, t_ns = chunk_device(chunk_index), self._last_frame_ns
        self._server.post({device: lambda: mesh_message(device, mesh, t_ns)})

    def on_chunk(self, chunk: ChunkMap) -> None:
        """POLYDATA ``MapChunk<index>``: the closed chunk's map, stamped with its last frame's
        host time."""
        device = chunk_device(chunk.index)
        t_ns = int(chunk.t_ns[-1]) if len(chunk.t_ns) else self._last_frame_ns
        self._server.post({device: lambda: mesh_message(device, chunk.mesh, t_ns)})

    # ------------------------------------------------------------------------- figures
    def figures(self) -> dict[str, Any]:
        """The server's figures (`hw.igtl.server.IgtlServer.figures`: `clients` that
        connected, `dropped` messages — `skipped` for newer ones, `lost` with a dropped client,
        `superseded` before they were packed —, the clients dropped by reason, `cpu_s`, one
        summary per client) and `samples_without_pose`, the tool samples that had no pose to
        send."""
        return self._figures if self._figures is not None else self._figures_now()

    def _figures_now(self) -> dict[str, Any]:
        with self._lock:
            without_pose = self._samples_without_pose
        return {**self._server.figures(), "samples_without_pose": without_pose}
