"""OpenIGTLink out of a live run (`IgtlOutput`, a `inference.live.pipeline.LiveOutput`) or out
of a tracker alone (`serve_samples`), for 3D Slicer's OpenIGTLinkIF, PLUS or any OpenIGTLink
client. The messages and their device names: `inference.outputs.igtl_messages`; poses go with
every frame and tool sample, images at most `image_hz` (default 5) a second, chunk maps as
they close (and the open chunk's, as the pipeline makes them).

One server thread (``igtl-io``) owns every socket: it accepts clients, packs each message
once (pyigtl's classes) and sends it to every client without blocking (non-blocking sockets
under a selector). The hooks only note the newest data of each device under a lock and wake
that thread, so that they return at once whatever the clients do. pyigtl's own server is not
used: it serves one client at a time from one shared queue, blocks in ``sendall`` and takes
over SIGINT and SIGTERM.

Flow control, per client: one waiting message per device. A client that reads slower than
the data comes gets the newest of each device and skips the ones in between (``skipped``);
when even that backlog exceeds `backlog_mb` (many chunk maps waiting), the oldest waiting
messages are skipped too. A client that accepts no byte for `stall_s` while messages wait is
dropped (``stalled``), one that closes or resets its connection (killed mid-message, say) is
dropped (``disconnected``); the messages it still had waiting are counted (``lost``).

A client that connects late gets the current state first: the last pose of the camera and of
each tool, the last images, and the last `retain_meshes` chunk maps (older maps are let go, so
that a long run's memory stays flat: the state is a few images and maps, packed once for
every client, and each client's backlog is bounded by `backlog_mb`). On `close()`, clients
get up to `linger_s` to receive what is waiting (the last chunk map), then the server closes.
"""

from __future__ import annotations

import collections
import contextlib
import selectors
import socket
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hw.ndi.sample import ToolSample
from inference.fusion.types import ChunkMap, LabelledGeometry, Prediction, RectifiedFrame
from inference.outputs.address import LOCAL_HOST, format_address
from inference.outputs.errors import OutputAddressError, OutputFailedError, OutputUsageError
from inference.outputs.igtl_messages import (
    CAMERA_DEVICE,
    DEPTH_DEVICE,
    LABELS_DEVICE,
    LEFT_DEVICE,
    chunk_device,
    image_message,
    mesh_message,
    tool_device,
    transform_message,
)

DEFAULT_PORT = 18944  # OpenIGTLink's registered port, Slicer's default
_SEND_ROUND_BYTES = 1 << 20  # per client per wake-up, so that one fast client cannot starve others
_LISTENER, _WAKE = "listener", "wake"


@dataclass(eq=False)  # compared by identity: its fields hold the waiting messages
class _Client:
    sock: socket.socket
    peer: str
    waiting: collections.OrderedDict[str, bytes] = field(default_factory=collections.OrderedDict)
    waiting_bytes: int = 0
    sending: memoryview | None = None
    since_s: float = 0.0  # monotonic s of the last byte accepted (or of becoming busy)
    sent: int = 0
    bytes_sent: int = 0
    skipped: int = 0
    received_bytes: int = 0

    @property
    def busy(self) -> bool:
        return self.sending is not None or bool(self.waiting)

    def summary(self, state: str) -> dict[str, Any]:
        """Its figures; `state` "open", or why it ended (its waiting messages are then lost)."""
        gone = state != "open"
        lost = len(self.waiting) + (self.sending is not None) if gone else 0
        return {"peer": self.peer, "state": state, "sent": self.sent, "skipped": self.skipped,
                "lost": lost, "bytes_sent": self.bytes_sent,
                "bytes_received": self.received_bytes}  # fmt: skip


class IgtlOutput:
    """An OpenIGTLink server on `address` (host, port; port 0: any free one, see `address`
    after `start`) streaming a live run (see the module docstring): poses with every frame,
    images at most `image_hz` a second of the frames' host time (None: with every frame; an
    image set costs a few ms to pack, checksum and send, see bench/live.py), each chunk's map
    as it closes, and the open chunk's map whenever the pipeline makes one when `partial_maps`
    (it extracts those in its fusion thread, which costs it). No I/O until `start()`;
    `close()` ends it and returns its figures (idempotent)."""

    name = "igtl"

    def __init__(self, address: tuple[str, int] = (LOCAL_HOST, DEFAULT_PORT), *,
                 image_hz: float | None = 5.0, partial_maps: bool = True,
                 backlog_mb: float = 64.0, stall_s: float = 5.0, linger_s: float = 2.0,
                 retain_meshes: int = 8) -> None:  # fmt: skip
        host, port = address
        if image_hz is not None and not image_hz > 0:
            raise OutputUsageError(f"IgtlOutput image_hz must be > 0 or None, got {image_hz}")
        self._image_period_ns = 0 if image_hz is None else round(1e9 / image_hz)
        self.wants_partial = partial_maps
        self._last_image_ns: int | None = None
        if not 0 <= port <= 65535:
            raise OutputUsageError(f"--igtl {format_address(host, port)}: port out of range")
        for option, value in (("backlog_mb", backlog_mb), ("stall_s", stall_s)):
            if not value > 0:
                raise OutputUsageError(f"IgtlOutput {option} must be > 0, got {value}")
        if linger_s < 0 or retain_meshes < 0:
            raise OutputUsageError(f"IgtlOutput linger_s and retain_meshes must be >= 0, got "
                                   f"{linger_s} and {retain_meshes}")  # fmt: skip
        self._requested = self._bound = (host, port)
        self._backlog_bytes = int(backlog_mb * 2**20)
        self._stall_s, self._linger_s, self._retain_meshes = stall_s, linger_s, retain_meshes
        self._lock = threading.Lock()
        self._pending: dict[str, Callable[[], Any]] = {}  # device → message builder, newest
        self._signalled = False
        self._closing = False
        self._superseded = 0  # data replaced before this output's thread took it
        self._samples_without_pose = 0
        # owned by the server thread
        # device → its newest message: packed bytes once a client wanted it, its builder before
        self._latest: dict[str, bytes | Callable[[], Any]] = {}
        self._clients: list[_Client] = []
        self._finished: list[dict[str, Any]] = []
        self._dropped = collections.Counter({"disconnected": 0, "stalled": 0})
        self._connected = 0
        self._failure: BaseException | None = None
        self._listener: socket.socket | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._selector: selectors.BaseSelector | None = None
        self._thread: threading.Thread | None = None
        self._figures: dict[str, Any] | None = None
        self._last_frame_ns = 0
        self._cpu_s = 0.0  # the server thread's CPU time, once it ended

    # ----------------------------------------------------------------------- lifecycle
    def start(self) -> IgtlOutput:
        """Listen on the address and start the server thread; `OutputAddressError` when the
        address is in use or cannot be bound."""
        host, port = self._requested
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        try:
            listener = socket.create_server((host, port), family=family, backlog=8)
        except OSError as exc:
            raise OutputAddressError(f"--igtl {format_address(host, port)}: cannot listen "
                                     f"({exc.strerror or exc})") from exc  # fmt: skip
        listener.setblocking(False)
        self._listener = listener
        self._bound = listener.getsockname()[:2]
        self._wake_r, self._wake_w = socket.socketpair()
        for end in (self._wake_r, self._wake_w):
            end.setblocking(False)
        self._selector = selectors.DefaultSelector()
        self._selector.register(listener, selectors.EVENT_READ, _LISTENER)
        self._selector.register(self._wake_r, selectors.EVENT_READ, _WAKE)
        self._thread = threading.Thread(target=self._serve, name="igtl-io")
        self._thread.start()
        return self

    @property
    def address(self) -> tuple[str, int]:
        """The (host, port) listened on (the real port when 0 was asked for)."""
        return self._bound

    def close(self) -> dict[str, Any]:
        """Stop: clients get up to `linger_s` for what waits, then every socket closes. The
        figures (see `figures`); `OutputFailedError` if the server thread failed."""
        if self._figures is None:
            if self._thread is not None:
                with self._lock:
                    self._closing = True
                self._wake()
                self._thread.join()
            else:
                self._release()
            self._figures = self._figures_now()
            if self._failure is not None:  # once: the figures say it after that
                where = format_address(*self.address)
                raise OutputFailedError(f"--igtl {where}: the server failed: "
                                        f"{self._failure!r}") from self._failure  # fmt: skip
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
        device = tool_device(sample.handle)
        self._post({device: lambda: transform_message(device, T, sample.t_ns)})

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
            self._post(items)

    def on_partial(self, chunk_index: int, mesh: LabelledGeometry) -> None:
        """POLYDATA ``MapChunk<chunk_index>``: the open chunk's map so far (its closed map
        replaces it under the same name)."""
        device, t_ns = chunk_device(chunk_index), self._last_frame_ns
        self._post({device: lambda: mesh_message(device, mesh, t_ns)})

    def on_chunk(self, chunk: ChunkMap) -> None:
        """POLYDATA ``MapChunk<index>``: the closed chunk's map, stamped with its last frame's
        host time."""
        device = chunk_device(chunk.index)
        t_ns = int(chunk.t_ns[-1]) if len(chunk.t_ns) else self._last_frame_ns
        self._post({device: lambda: mesh_message(device, chunk.mesh, t_ns)})

    # ------------------------------------------------------------------------- figures
    def figures(self) -> dict[str, Any]:
        """What the server did: `clients` that connected, `dropped` (messages a client never
        got: `skipped` for newer ones, `lost` with a dropped client, `superseded` before they
        were packed), the clients dropped by reason, the server thread's CPU time (`cpu_s`,
        once closed) and one summary per client."""
        return self._figures if self._figures is not None else self._figures_now()

    def _figures_now(self) -> dict[str, Any]:
        per_client = [*self._finished, *(c.summary("open") for c in list(self._clients))]
        skipped = sum(c["skipped"] for c in per_client)
        lost = sum(c["lost"] for c in per_client)
        with self._lock:
            superseded, without_pose = self._superseded, self._samples_without_pose
        return {
            "address": format_address(*self.address), "clients": self._connected,
            "dropped": skipped + lost + superseded, "skipped": skipped, "lost": lost,
            "superseded": superseded, "clients_dropped": dict(self._dropped),
            "messages_sent": sum(c["sent"] for c in per_client),
            "bytes_sent": sum(c["bytes_sent"] for c in per_client),
            "samples_without_pose": without_pose, "cpu_s": self._cpu_s,
            "per_client": per_client,
            "error": None if self._failure is None else repr(self._failure),
        }  # fmt: skip

    # ------------------------------------------------------------------ hook → thread
    def _post(self, items: dict[str, Callable[[], Any]]) -> None:
        with self._lock:
            if self._closing or self._thread is None:
                return
            for device, build in items.items():
                self._superseded += device in self._pending
                self._pending[device] = build
            wake, self._signalled = not self._signalled, True
        if wake:
            self._wake()

    def _wake(self) -> None:
        if self._wake_w is not None:
            with contextlib.suppress(BlockingIOError, OSError):
                self._wake_w.send(b"\0")

    # ---------------------------------------------------------------- server thread
    def _serve(self) -> None:
        assert self._selector is not None
        deadline = None
        try:
            while True:
                busy = any(c.busy for c in self._clients)
                timeout = self._stall_s if busy else None
                if deadline is not None:
                    timeout = max(0.0, deadline - time.monotonic())
                events = self._selector.select(timeout)
                self._take_pending()  # first: a client accepted now gets all posted before
                for key, mask in events:
                    if key.data == _LISTENER:
                        self._accept()
                    elif key.data == _WAKE:
                        with contextlib.suppress(BlockingIOError):
                            while key.fileobj.recv(4096):  # type: ignore[union-attr]
                                pass
                    elif key.data in self._clients:  # not dropped by an earlier event
                        self._on_ready(key.data, mask)
                self._drop_stalled()
                with self._lock:
                    closing = self._closing
                if closing and deadline is None:
                    deadline = time.monotonic() + self._linger_s
                    self._stop_listening()
                if deadline is not None and (
                    time.monotonic() >= deadline or not any(c.busy for c in self._clients)
                ):
                    return
        except BaseException as exc:
            self._failure = exc
        finally:
            self._cpu_s = time.thread_time()
            self._release()

    def _accept(self) -> None:
        assert self._listener is not None and self._selector is not None
        try:
            sock, peer = self._listener.accept()
        except (BlockingIOError, ConnectionAbortedError):
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        client = _Client(sock, format_address(*peer[:2]))
        self._clients.append(client)
        self._connected += 1
        self._selector.register(sock, selectors.EVENT_READ, client)
        for device in list(self._latest):  # the current state first
            self._enqueue(client, device, self._pack(device))

    def _take_pending(self) -> None:
        with self._lock:
            pending, self._pending, self._signalled = self._pending, {}, False
        for device, build in pending.items():
            self._latest.pop(device, None)  # re-inserted last: the state's order is by age
            self._latest[device] = build
            if device.startswith("MapChunk"):
                self._forget_old_maps()
            if self._clients and device in self._latest:
                data = self._pack(device)
                for client in self._clients:
                    self._enqueue(client, device, data)

    def _forget_old_maps(self) -> None:
        maps = sorted((d for d in self._latest if d.startswith("MapChunk")),
                      key=lambda d: int(d[len("MapChunk"):]))  # fmt: skip
        for device in maps[: max(0, len(maps) - self._retain_meshes)]:
            del self._latest[device]

    def _pack(self, device: str) -> bytes:
        latest = self._latest[device]
        if not isinstance(latest, bytes):  # packed once, for every client; the data let go
            latest = self._latest[device] = latest().pack()
        return latest

    def _enqueue(self, client: _Client, device: str, data: bytes) -> None:
        if not client.busy:
            client.since_s = time.monotonic()
        old = client.waiting.get(device)
        if old is not None:  # a newer one of the same device takes its place in the line
            client.skipped += 1
            client.waiting_bytes -= len(old)
        client.waiting[device] = data
        client.waiting_bytes += len(data)
        while client.waiting_bytes > self._backlog_bytes and len(client.waiting) > 1:
            _, oldest = client.waiting.popitem(last=False)
            client.waiting_bytes -= len(oldest)
            client.skipped += 1
        self._watch(client)

    def _watch(self, client: _Client) -> None:
        assert self._selector is not None
        events = selectors.EVENT_READ | (selectors.EVENT_WRITE if client.busy else 0)
        self._selector.modify(client.sock, events, client)

    def _on_ready(self, client: _Client, mask: int) -> None:
        if mask & selectors.EVENT_READ:
            try:
                data = client.sock.recv(65536)
            except BlockingIOError:
                data = None
            except OSError:
                data = b""
            if data == b"":
                self._drop(client, "disconnected")
                return
            client.received_bytes += len(data or b"")
        if mask & selectors.EVENT_WRITE:
            self._send(client)

    def _send(self, client: _Client) -> None:
        """Send on a writable socket: the message under way, or else the next one, and no
        more in this event. A message is so begun only when the socket has just said it has
        room, far more than a header: a header cut in two would lose pyigtl's client its place
        in the stream (it drops a header that does not arrive whole within 10 ms)."""
        budget = _SEND_ROUND_BYTES
        if client.sending is None and client.waiting:
            _, data = client.waiting.popitem(last=False)
            client.waiting_bytes -= len(data)
            client.sending = memoryview(data)
        while client.sending is not None and budget > 0:
            try:
                n = client.sock.send(client.sending[:budget])
            except BlockingIOError:
                break
            except OSError:
                self._drop(client, "disconnected")
                return
            client.since_s = time.monotonic()
            client.bytes_sent += n
            budget -= n
            client.sending = client.sending[n:]
            if not len(client.sending):
                client.sending = None
                client.sent += 1
        self._watch(client)

    def _drop_stalled(self) -> None:
        now = time.monotonic()
        for client in list(self._clients):
            if client.busy and now - client.since_s > self._stall_s:
                self._drop(client, "stalled")

    def _drop(self, client: _Client, reason: str) -> None:
        assert self._selector is not None
        self._selector.unregister(client.sock)
        client.sock.close()
        self._clients.remove(client)
        self._dropped[reason] += 1
        self._finished.append(client.summary(reason))

    def _stop_listening(self) -> None:
        if self._listener is not None and self._selector is not None:
            self._selector.unregister(self._listener)
            self._listener.close()

    def _release(self) -> None:
        """Close every socket (the server thread's last act, or `close()` without `start()`)."""
        for client in list(self._clients):
            with contextlib.suppress(OSError):
                client.sock.close()
            self._finished.append(client.summary("closed"))
        self._clients = []
        for sock in (self._listener, self._wake_r, self._wake_w):
            if sock is not None:
                sock.close()
        if self._selector is not None:
            self._selector.close()


def serve_samples(samples: Iterable[ToolSample],
                  address: tuple[str, int] = (LOCAL_HOST, DEFAULT_PORT),
                  **options: Any) -> dict[str, Any]:  # fmt: skip
    """Serve the tracker's `samples` (each tool as TRANSFORM ``Tool<handle>``,
    ``T_world_sensor`` in mm, stamped with the sample's host time) over OpenIGTLink on
    `address` until the iterator ends (or raises: Ctrl-C); `options` go to `IgtlOutput`.
    Returns the server's figures."""
    with IgtlOutput(address, **options) as output:
        for sample in samples:
            output.on_sample(sample)
    return output.figures()
