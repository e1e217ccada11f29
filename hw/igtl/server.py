"""`IgtlServer`: an OpenIGTLink server that streams the newest message of each device to every
client that connects, and never blocks the code that posts them.

One server thread (``igtl-io``) owns every socket: it accepts clients, packs each message
once (pyigtl's classes, built by `hw.igtl.messages`) and sends it to every client without
blocking (non-blocking sockets under a selector). `post` only notes the newest message builder
of each device under a lock and wakes that thread, so that it returns at once whatever the
clients do; a builder replaced before the thread took it is never called (``superseded``).
pyigtl's own server is not used: it serves one client at a time from one shared queue, blocks
in ``sendall`` and takes over SIGINT and SIGTERM.

Flow control, per client: one waiting message per device. A client that reads slower than
the data comes gets the newest of each device and skips the ones in between (``skipped``);
when even that backlog exceeds `backlog_mb`, the oldest waiting messages are skipped too. A
client that accepts no byte for `stall_s` while messages wait is dropped (``stalled``), one
that closes or resets its connection (killed mid-message, say) is dropped
(``disconnected``); the messages it still had waiting are counted (``lost``).

A client that connects late gets the current state first: the newest message of every device,
oldest first. Devices named ``PREFIX<N>`` for a prefix in `retain` keep only their
``retain[PREFIX]`` highest-numbered ones in that state (older ones are let go, so that a long
run's memory stays flat: the state is packed once for every client, and each client's backlog
is bounded by `backlog_mb`). On `close()`, clients get up to `linger_s` to receive what is
waiting, then the server closes.
"""

from __future__ import annotations

import collections
import contextlib
import selectors
import socket
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hw.igtl.address import DEFAULT_PORT, LOCAL_HOST, format_address
from hw.igtl.errors import IgtlAddressError, IgtlServerError, IgtlUsageError
from hw.igtl.messages import transform_message

_SEND_ROUND_BYTES = 1 << 20  # per client per wake-up, so that one fast client cannot starve others
_LISTENER, _WAKE = "listener", "wake"

Builder = Callable[[], Any]  # → a pyigtl message (anything with `pack() -> bytes`)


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


class IgtlServer:
    """An OpenIGTLink server on `address` (host, port; port 0: any free one, see `address`
    after `start`) streaming what is `post`ed (see the module docstring). `name` starts its
    error messages (the option that asked for it, ``--igtl``). No I/O until `start()`;
    `close()` ends it and returns its figures (idempotent)."""

    def __init__(self, address: tuple[str, int] = (LOCAL_HOST, DEFAULT_PORT), *,
                 backlog_mb: float = 64.0, stall_s: float = 5.0, linger_s: float = 2.0,
                 retain: Mapping[str, int] | None = None,
                 name: str = "OpenIGTLink server") -> None:  # fmt: skip
        host, port = address
        self.name = name
        if not 0 <= port <= 65535:
            raise IgtlUsageError(f"{name} {format_address(host, port)}: port out of range")
        for option, value in (("backlog_mb", backlog_mb), ("stall_s", stall_s)):
            if not value > 0:
                raise IgtlUsageError(f"{name}: {option} must be > 0, got {value}")
        retain = dict(retain or {})
        if linger_s < 0 or any(n < 0 for n in retain.values()):
            raise IgtlUsageError(f"{name}: linger_s and retain must be >= 0, got {linger_s} "
                                 f"and {retain}")  # fmt: skip
        self._requested = self._bound = (host, port)
        self._backlog_bytes = int(backlog_mb * 2**20)
        self._stall_s, self._linger_s, self._retain = stall_s, linger_s, retain
        self._lock = threading.Lock()
        self._pending: dict[str, Builder] = {}  # device → message builder, newest
        self._signalled = False
        self._closing = False
        self._superseded = 0  # builders replaced before the server thread took them
        # owned by the server thread
        # device → its newest message: packed bytes once a client wanted it, its builder before
        self._latest: dict[str, bytes | Builder] = {}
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
        self._cpu_s = 0.0  # the server thread's CPU time, once it ended

    # ----------------------------------------------------------------------- lifecycle
    def start(self) -> IgtlServer:
        """Listen on the address and start the server thread; `IgtlAddressError` when the
        address is in use or cannot be bound."""
        host, port = self._requested
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        try:
            listener = socket.create_server((host, port), family=family, backlog=8)
        except OSError as exc:
            raise IgtlAddressError(f"{self.name} {format_address(host, port)}: cannot listen "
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

    @property
    def clients_now(self) -> int:
        """How many clients are connected now (a snapshot, from any thread)."""
        return len(self._clients)

    def close(self) -> dict[str, Any]:
        """Stop: clients get up to `linger_s` for what waits, then every socket closes. The
        figures (see `figures`); `IgtlServerError` if the server thread failed (once: the
        figures say it after that)."""
        if self._figures is None:
            if self._thread is not None:
                with self._lock:
                    self._closing = True
                self._wake()
                self._thread.join()
            else:
                self._release()
            self._figures = self._figures_now()
            if self._failure is not None:
                where = format_address(*self.address)
                raise IgtlServerError(f"{self.name} {where}: the server failed: "
                                      f"{self._failure!r}") from self._failure  # fmt: skip
        return self._figures

    def __enter__(self) -> IgtlServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------------- posting
    def post(self, builders: Mapping[str, Builder]) -> None:
        """Make each device's builder its newest message (called by the server thread, once,
        when it takes it); returns at once. Nothing before `start` or after `close`."""
        with self._lock:
            if self._closing or self._thread is None:
                return
            for device, build in builders.items():
                self._superseded += device in self._pending
                self._pending[device] = build
            wake, self._signalled = not self._signalled, True
        if wake:
            self._wake()

    def post_transform(self, device: str, T: np.ndarray, t_ns: int) -> None:
        """TRANSFORM `device`: the 4×4 `T` (mm) at host time `t_ns` (`post`; `T` is copied,
        the caller may reuse its array)."""
        T = np.array(T, np.float64)
        self.post({device: lambda: transform_message(device, T, t_ns)})

    # ------------------------------------------------------------------------- figures
    def figures(self) -> dict[str, Any]:
        """What the server did: `clients` that connected, `dropped` (messages a client never
        got: `skipped` for newer ones, `lost` with a dropped client, `superseded` before they
        were packed), the clients dropped by reason, the messages and bytes sent, the server
        thread's CPU time (`cpu_s`, once closed), one summary per client and the server
        thread's `error` (None when it ran well)."""
        return self._figures if self._figures is not None else self._figures_now()

    def _figures_now(self) -> dict[str, Any]:
        per_client = [*self._finished, *(c.summary("open") for c in list(self._clients))]
        skipped = sum(c["skipped"] for c in per_client)
        lost = sum(c["lost"] for c in per_client)
        with self._lock:
            superseded = self._superseded
        return {
            "address": format_address(*self.address), "clients": self._connected,
            "dropped": skipped + lost + superseded, "skipped": skipped, "lost": lost,
            "superseded": superseded, "clients_dropped": dict(self._dropped),
            "messages_sent": sum(c["sent"] for c in per_client),
            "bytes_sent": sum(c["bytes_sent"] for c in per_client),
            "cpu_s": self._cpu_s, "per_client": per_client,
            "error": None if self._failure is None else repr(self._failure),
        }  # fmt: skip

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
            prefix = self._numbered_prefix(device)
            if prefix is not None:
                self._forget_old(prefix)
            if self._clients and device in self._latest:
                data = self._pack(device)
                for client in self._clients:
                    self._enqueue(client, device, data)

    def _numbered_prefix(self, device: str) -> str | None:
        """The prefix in `retain` of a device named ``PREFIX<N>``, or None."""
        for prefix in self._retain:
            if device.startswith(prefix) and device[len(prefix) :].isdigit():
                return prefix
        return None

    def _forget_old(self, prefix: str) -> None:
        numbered = sorted((d for d in self._latest if self._numbered_prefix(d) == prefix),
                          key=lambda d: int(d[len(prefix) :]))  # fmt: skip
        for device in numbered[: max(0, len(numbered) - self._retain[prefix])]:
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
