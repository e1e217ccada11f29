"""A fake kernel with V4L2 capture devices, answering at the `Syscalls` choke point.

`FakeV4L2` implements `hw.endoscope.syscalls.Syscalls` and models what a UVC capture driver
(uvcvideo + videobuf2) does with the bytes of each ioctl argument: it decodes and encodes the
kernel structs itself, with `struct` at the offsets of `linux/videodev2.h` (64-bit), *not*
through the driver's ctypes classes, so a layout mistake in `v4l2_abi` shows up as a failing test.
Request numbers carry the argument size, and an unknown request (or a struct of the wrong size)
gets ENOTTY, as from the kernel.

Modelled: QUERYCAP; ENUM_FMT / ENUM_FRAMESIZES / ENUM_FRAMEINTERVALS; S_FMT / G_FMT negotiation
to the nearest offered size (an unknown fourcc falls back to the first format, as uvcvideo does),
EBUSY while buffers are allocated; S_PARM / G_PARM to the nearest offered rate; REQBUFS (MMAP),
QUERYBUF, mmap by offset cookie, QBUF / DQBUF (EAGAIN on a non-blocking fd when no buffer is done),
STREAMON / STREAMOFF; select on devices and pipes. Each sensor frame advances the driver's
sequence counter whether or not a buffer was free to take it, so a slow application sees
sequence gaps, as on real hardware. Timestamps are CLOCK_MONOTONIC with microsecond resolution
(a `struct timeval`). Faults: frames lost before the driver (sequence gap), buffers flagged
V4L2_BUF_FLAG_ERROR, corrupt or empty payloads, a DQBUF failing once with a given errno (the
buffer stays with the driver, as the kernel keeps it), munmap failing (`munmap_errno`), and the
device vanishing (ENODEV) after N frames or on `unplug()`. `open_fds()` is the fake's descriptor
table, for leak checks (the fake's counterpart of /proc/self/fd).

Pacing: `realtime=False` produces the next frame as soon as the application waits for one (a
virtual clock starting at `t0_ns`), `realtime=True` at the frame rate on the host's monotonic
clock.
"""

from __future__ import annotations

import errno
import fnmatch
import struct
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from hw.endoscope import v4l2_abi as abi

_PAGE = 4096
_FIRST_FD = 1000  # fake descriptors live apart from real ones

# Offsets in the kernel structs (64-bit), written out independently of v4l2_abi's ctypes.
_CAP = {"driver": (0, "16s"), "card": (16, "32s"), "bus_info": (48, "32s"), "version": (80, "I"),
        "capabilities": (84, "I"), "device_caps": (88, "I")}  # fmt: skip
_FMTDESC = {"index": (0, "I"), "type": (4, "I"), "flags": (8, "I"), "description": (12, "32s"),
            "pixelformat": (44, "I")}  # fmt: skip
_FORMAT = {"type": (0, "I"), "width": (8, "I"), "height": (12, "I"), "pixelformat": (16, "I"),
           "field": (20, "I"), "bytesperline": (24, "I"), "sizeimage": (28, "I"),
           "colorspace": (32, "I")}  # fmt: skip
_REQBUFS = {"count": (0, "I"), "type": (4, "I"), "memory": (8, "I"), "capabilities": (12, "I")}
_BUFFER = {"index": (0, "I"), "type": (4, "I"), "bytesused": (8, "I"), "flags": (12, "I"),
           "field": (16, "I"), "tv_sec": (24, "q"), "tv_usec": (32, "q"), "sequence": (56, "I"),
           "memory": (60, "I"), "offset": (64, "I"), "length": (72, "I")}  # fmt: skip
_PARM = {"type": (0, "I"), "capability": (4, "I"), "capturemode": (8, "I"),
         "numerator": (12, "I"), "denominator": (16, "I")}  # fmt: skip
_FRMSIZE = {"index": (0, "I"), "pixel_format": (4, "I"), "type": (8, "I"), "width": (12, "I"),
            "height": (16, "I")}  # fmt: skip
_FRMIVAL = {"index": (0, "I"), "pixel_format": (4, "I"), "width": (8, "I"), "height": (12, "I"),
            "type": (16, "I"), "numerator": (20, "I"), "denominator": (24, "I")}  # fmt: skip


def _request(direction: int, number: int, size: int) -> int:
    """The kernel's _IOC(dir, 'V', nr, size), written out again so the fake does not trust the
    driver's struct sizes: a struct of the wrong size makes an unknown request (ENOTTY)."""
    return (direction << 30) | (size << 16) | (ord("V") << 8) | number


_R, _W, _RW = 2, 1, 3
_REQUESTS = {
    _request(_R, 0, 104): "VIDIOC_QUERYCAP",
    _request(_RW, 2, 64): "VIDIOC_ENUM_FMT",
    _request(_RW, 4, 208): "VIDIOC_G_FMT",
    _request(_RW, 5, 208): "VIDIOC_S_FMT",
    _request(_RW, 8, 20): "VIDIOC_REQBUFS",
    _request(_RW, 9, 88): "VIDIOC_QUERYBUF",
    _request(_RW, 15, 88): "VIDIOC_QBUF",
    _request(_RW, 17, 88): "VIDIOC_DQBUF",
    _request(_W, 18, 4): "VIDIOC_STREAMON",
    _request(_W, 19, 4): "VIDIOC_STREAMOFF",
    _request(_RW, 21, 204): "VIDIOC_G_PARM",
    _request(_RW, 22, 204): "VIDIOC_S_PARM",
    _request(_RW, 74, 44): "VIDIOC_ENUM_FRAMESIZES",
    _request(_RW, 75, 52): "VIDIOC_ENUM_FRAMEINTERVALS",
}

_DESCRIPTIONS = {"MJPG": "Motion-JPEG", "YUYV": "YUYV 4:2:2"}


def _get(buf: memoryview, layout: dict[str, tuple[int, str]], name: str) -> Any:
    offset, fmt = layout[name]
    return struct.unpack_from("<" + fmt, buf, offset)[0]


def _put(buf: memoryview, layout: dict[str, tuple[int, str]], **values: Any) -> None:
    for name, value in values.items():
        offset, fmt = layout[name]
        struct.pack_into("<" + fmt, buf, offset, value)


def _oserror(code: int, what: str) -> OSError:
    return OSError(code, f"{what}: {errno.errorcode.get(code, code)}")


@dataclass(frozen=True)
class FakeFormat:
    """One pixel format a fake device offers, with its discrete sizes and rates."""

    fourcc: str
    sizes: tuple[tuple[int, int], ...]
    fps: tuple[int, ...] = (25,)


def index_pattern(n: int, width: int, height: int) -> np.ndarray:
    """A BGR frame that encodes its index `n`: gradients plus a bright bar at x = n mod width."""
    y, x = np.mgrid[0:height, 0:width]
    image = np.empty((height, width, 3), np.uint8)
    image[..., 0] = (x * 255 // max(width - 1, 1)).astype(np.uint8)
    image[..., 1] = (y * 255 // max(height - 1, 1)).astype(np.uint8)
    image[..., 2] = (n * 37) % 256
    image[:, n % width] = 255
    return image


@dataclass
class FakeCamera:
    """A fake V4L2 capture device and its fault plan. Frame `n` is the n-th sensor frame since
    STREAMON; the driver gives it sequence `n`.

    `frame_source(n, width, height)` → BGR image; `timestamp_offset_ns` shifts this device's
    exposure times (two eyes that are not genlocked), `timestamp_jitter_ns` adds seeded
    Gaussian noise; `lost_frames` never reach the driver; `error_frames` come back with
    V4L2_BUF_FLAG_ERROR; `corrupt_frames` carry a payload that does not decode (MJPG: zeros,
    YUYV: half the bytes); `empty_frames` come back with no bytes used; `dqbuf_errors` maps a
    frame to an errno that the DQBUF which would return it fails with, once (the buffer stays
    done, and the next DQBUF returns it); `disconnect_after` makes the device vanish after that
    many frames; `frame_count` makes the sensor stop after that many frames, the stream staying
    on (a test that must not outrun a slow consumer's queue bounds what it reads).
    """

    path: str
    formats: tuple[FakeFormat, ...] = (FakeFormat("MJPG", ((384, 384),)),)
    card: str = "Fake stereo endoscope"
    driver: str = "uvcvideo"
    frame_source: Callable[[int, int, int], np.ndarray] = index_pattern
    t0_ns: int = 1_000_000_000_000
    timestamp_offset_ns: int = 0
    timestamp_jitter_ns: int = 0
    timestamp_flags: int = abi.BUF_FLAG_TIMESTAMP_MONOTONIC | abi.BUF_FLAG_TSTAMP_SRC_SOE
    lost_frames: frozenset[int] = frozenset()
    error_frames: frozenset[int] = frozenset()
    corrupt_frames: frozenset[int] = frozenset()
    empty_frames: frozenset[int] = frozenset()
    dqbuf_errors: Mapping[int, int] = field(default_factory=dict)
    disconnect_after: int | None = None
    frame_count: int | None = None
    capture_capable: bool = True
    seed: int = 0


class _Buffer:
    def __init__(self, index: int, length: int) -> None:
        self.index = index
        self.length = length
        self.offset = index * length
        self.memory = bytearray(length)
        self.state = "dequeued"  # dequeued | queued | done
        self.mapped = 0
        self.bytesused = 0
        self.flags = 0
        self.sequence = 0
        self.t_ns = 0


class _DeviceState:
    def __init__(self, camera: FakeCamera) -> None:
        self.camera = camera
        first = camera.formats[0]
        self.fourcc = first.fourcc
        self.width, self.height = first.sizes[0]
        self.fps = first.fps[0]
        self.buffers: list[_Buffer] = []
        self.streaming = False
        self.gone = False
        self.frame_n = 0  # next sensor frame
        self.produced = 0  # sensor frames since STREAMON
        self.stream_host_ns = 0
        self.dqbuf_failed: set[int] = set()  # frames of `dqbuf_errors` whose DQBUF has failed
        self.rng = np.random.default_rng(camera.seed)

    # -- format helpers -------------------------------------------------------------------------
    def bytesperline(self) -> int:
        return self.width * 2 if self.fourcc == "YUYV" else 0

    def sizeimage(self) -> int:
        return self.width * self.height * 2  # YUYV exactly; MJPG: uvc's max frame size

    def period_ns(self) -> int:
        return round(1e9 / self.fps)

    @property
    def sensing(self) -> bool:
        """Whether the sensor has frames left to make in this stream (`frame_count`)."""
        limit = self.camera.frame_count
        return limit is None or self.frame_n < limit


class FakeV4L2:
    """A fake kernel holding `FakeCamera` devices; implements `Syscalls`."""

    def __init__(self, cameras: Sequence[FakeCamera] = (), *, realtime: bool = False) -> None:
        self.realtime = realtime
        self._cond = threading.Condition()
        self._devices: dict[str, _DeviceState] = {c.path: _DeviceState(c) for c in cameras}
        self._fds: dict[int, Any] = {}  # fd → _DeviceState | ("pipe-r"/"pipe-w", bytearray)
        self._next_fd = _FIRST_FD
        self.calls: list[str] = []  # names of the ioctls run, in order (for diagnostics)
        self.munmap_errno: int | None = None  # set: every munmap fails with it

    # -- test controls ----------------------------------------------------------------------------
    def unplug(self, path: str) -> None:
        with self._cond:
            self._devices[path].gone = True
            self._cond.notify_all()

    def device(self, path: str) -> _DeviceState:
        return self._devices[path]

    def open_fds(self) -> list[int]:
        """The descriptors open now (devices and pipe ends), sorted."""
        with self._cond:
            return sorted(self._fds)

    # -- Syscalls ---------------------------------------------------------------------------------
    def glob(self, pattern: str) -> list[str]:
        return sorted(p for p in self._devices if fnmatch.fnmatch(p, pattern))

    def open(self, path: str) -> int:
        with self._cond:
            dev = self._devices.get(path)
            if dev is None or dev.gone:
                raise FileNotFoundError(errno.ENOENT, "No such file or directory", path)
            return self._new_fd(dev)

    def close(self, fd: int) -> None:
        with self._cond:
            entry = self._fds.pop(fd, None)
            if entry is None:
                raise _oserror(errno.EBADF, f"close({fd})")
            if isinstance(entry, _DeviceState) and entry not in self._fds.values():
                # last close: the driver stops streaming and frees the queue
                entry.streaming = False
                entry.buffers = []

    def pipe(self) -> tuple[int, int]:
        with self._cond:
            data = bytearray()
            return self._new_fd(("pipe-r", data)), self._new_fd(("pipe-w", data))

    def write(self, fd: int, data: bytes) -> int:
        with self._cond:
            kind, buffer = self._fds[fd]
            if kind != "pipe-w":
                raise _oserror(errno.EBADF, f"write({fd})")
            buffer.extend(data)
            self._cond.notify_all()
            return len(data)

    def read(self, fd: int, size: int) -> bytes:
        with self._cond:
            kind, buffer = self._fds[fd]
            if kind != "pipe-r":
                raise _oserror(errno.EBADF, f"read({fd})")
            out = bytes(buffer[:size])
            del buffer[:size]
            return out

    def mmap(self, fd: int, length: int, offset: int) -> memoryview:
        with self._cond:
            dev = self._device_fd(fd, "mmap")
            for buf in dev.buffers:
                if buf.offset == offset and 0 < length <= buf.length:
                    buf.mapped += 1
                    return memoryview(buf.memory)[:length]
            raise _oserror(errno.EINVAL, f"mmap(offset={offset}, length={length})")

    def munmap(self, mapping: memoryview) -> None:
        if self.munmap_errno is not None:
            raise _oserror(self.munmap_errno, "munmap")
        mapping.release()

    def select(self, fds: Sequence[int], timeout_s: float | None) -> list[int]:
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self._cond:
            while True:
                ready = [fd for fd in fds if self._readable(fd)]
                if ready:
                    return ready
                now = time.monotonic()
                wait = None if deadline is None else deadline - now
                if wait is not None and wait <= 0:
                    return []
                due = self._next_due_s(fds)
                if due is not None:
                    wait = due - now if wait is None else min(wait, due - now)
                self._cond.wait(None if wait is None else max(wait, 0.0))

    def ioctl(self, fd: int, request: int, arg: Any) -> None:
        buf = memoryview(arg).cast("B")
        with self._cond:
            dev = self._device_fd(fd, "ioctl")
            name = _REQUESTS.get(request)
            if name is None or (request >> 16) & 0x3FFF != len(buf):
                raise _oserror(errno.ENOTTY, f"ioctl {request:#x}")
            self.calls.append(name)
            if dev.gone:
                raise _oserror(errno.ENODEV, name)
            getattr(self, "_" + name.lower())(dev, buf)

    # -- internals --------------------------------------------------------------------------------
    def _new_fd(self, entry: Any) -> int:
        fd = self._next_fd
        self._next_fd += 1
        self._fds[fd] = entry
        return fd

    def _device_fd(self, fd: int, what: str) -> _DeviceState:
        entry = self._fds.get(fd)
        if not isinstance(entry, _DeviceState):
            raise _oserror(errno.EBADF, f"{what}({fd})")
        return entry

    def _readable(self, fd: int) -> bool:
        entry = self._fds.get(fd)
        if entry is None:
            return True  # POLLNVAL
        if not isinstance(entry, _DeviceState):
            return entry[0] == "pipe-r" and bool(entry[1])
        dev = entry
        if dev.gone:
            return True  # POLLERR
        if not dev.streaming:
            return False
        self._advance(dev)
        return any(b.state == "done" for b in dev.buffers) or dev.gone

    def _next_due_s(self, fds: Sequence[int]) -> float | None:
        if not self.realtime:
            return None
        dues = []
        for fd in fds:
            dev = self._fds.get(fd)
            if isinstance(dev, _DeviceState) and dev.streaming and not dev.gone and dev.sensing:
                dues.append((dev.stream_host_ns + dev.frame_n * dev.period_ns()) / 1e9)
        return min(dues) if dues else None

    def _advance(self, dev: _DeviceState) -> None:
        """Let the sensor produce the frames that are due (realtime) or the next one a waiting
        application can take (as fast as possible)."""
        if self.realtime:
            now = time.monotonic_ns()
            while (
                not dev.gone
                and dev.sensing
                and dev.stream_host_ns + dev.frame_n * dev.period_ns() <= now
            ):
                self._produce(dev)
        else:
            while (
                not dev.gone
                and dev.sensing
                and not any(b.state == "done" for b in dev.buffers)
                and any(b.state == "queued" for b in dev.buffers)
            ):
                self._produce(dev)

    def _produce(self, dev: _DeviceState) -> None:
        cam = dev.camera
        if cam.disconnect_after is not None and dev.produced >= cam.disconnect_after:
            dev.gone = True
            self._cond.notify_all()
            return
        n = dev.frame_n
        dev.frame_n += 1
        dev.produced += 1
        if self.realtime:
            t_ns = dev.stream_host_ns + n * dev.period_ns()
        else:
            t_ns = cam.t0_ns + n * dev.period_ns()
        t_ns += cam.timestamp_offset_ns
        if cam.timestamp_jitter_ns:
            t_ns += round(dev.rng.normal(0.0, cam.timestamp_jitter_ns))
        queued = [b for b in dev.buffers if b.state == "queued"]
        if n in cam.lost_frames or not queued:
            return  # lost before the driver, or no buffer free: the sequence moves on anyway
        buf = queued[0]
        payload = b"" if n in cam.empty_frames else self._encode(dev, n)
        buf.memory[: len(payload)] = payload
        buf.bytesused = len(payload)
        buf.sequence = n & 0xFFFFFFFF
        buf.t_ns = t_ns
        buf.flags = cam.timestamp_flags | (abi.BUF_FLAG_ERROR if n in cam.error_frames else 0)
        buf.state = "done"
        self._cond.notify_all()

    def _encode(self, dev: _DeviceState, n: int) -> bytes:
        cam = dev.camera
        image = np.ascontiguousarray(cam.frame_source(n, dev.width, dev.height), dtype=np.uint8)
        if image.shape != (dev.height, dev.width, 3):
            image = cv2.resize(image, (dev.width, dev.height))
        if dev.fourcc == "YUYV":
            payload = cv2.cvtColor(image, cv2.COLOR_BGR2YUV_YUYV).tobytes()
            if n in cam.corrupt_frames:
                payload = payload[: len(payload) // 2]
        elif dev.fourcc == "MJPG":
            _, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])
            payload = jpeg.tobytes()
            if n in cam.corrupt_frames:
                payload = b"\x00" * len(payload)
        else:
            payload = image.tobytes()[: dev.sizeimage()]
        return payload[: dev.sizeimage()]

    def _offered(self, dev: _DeviceState, fourcc_value: int) -> FakeFormat | None:
        for fmt in dev.camera.formats:
            if abi.fourcc(fmt.fourcc) == fourcc_value:
                return fmt
        return None

    # -- ioctl handlers (named after the request) -------------------------------------------------
    def _vidioc_querycap(self, dev: _DeviceState, buf: memoryview) -> None:
        caps = abi.CAP_STREAMING | (abi.CAP_VIDEO_CAPTURE if dev.camera.capture_capable else 0)
        buf[:] = bytes(len(buf))
        _put(buf, _CAP, driver=dev.camera.driver.encode(), card=dev.camera.card.encode(),
             bus_info=b"usb-fake-1", version=(6 << 16) | (1 << 8),
             capabilities=caps | abi.CAP_DEVICE_CAPS, device_caps=caps)  # fmt: skip

    def _vidioc_enum_fmt(self, dev: _DeviceState, buf: memoryview) -> None:
        index = _get(buf, _FMTDESC, "index")
        if _get(buf, _FMTDESC, "type") != abi.BUF_TYPE_VIDEO_CAPTURE:
            raise _oserror(errno.EINVAL, "VIDIOC_ENUM_FMT type")
        if index >= len(dev.camera.formats):
            raise _oserror(errno.EINVAL, "VIDIOC_ENUM_FMT index")
        fmt = dev.camera.formats[index]
        desc = _DESCRIPTIONS.get(fmt.fourcc, fmt.fourcc).encode()
        flags = 1 if fmt.fourcc == "MJPG" else 0  # V4L2_FMT_FLAG_COMPRESSED
        _put(buf, _FMTDESC, flags=flags, description=desc, pixelformat=abi.fourcc(fmt.fourcc))

    def _vidioc_enum_framesizes(self, dev: _DeviceState, buf: memoryview) -> None:
        fmt = self._offered(dev, _get(buf, _FRMSIZE, "pixel_format"))
        index = _get(buf, _FRMSIZE, "index")
        if fmt is None or index >= len(fmt.sizes):
            raise _oserror(errno.EINVAL, "VIDIOC_ENUM_FRAMESIZES")
        width, height = fmt.sizes[index]
        _put(buf, _FRMSIZE, type=abi.FRMSIZE_TYPE_DISCRETE, width=width, height=height)

    def _vidioc_enum_frameintervals(self, dev: _DeviceState, buf: memoryview) -> None:
        fmt = self._offered(dev, _get(buf, _FRMIVAL, "pixel_format"))
        size = (_get(buf, _FRMIVAL, "width"), _get(buf, _FRMIVAL, "height"))
        index = _get(buf, _FRMIVAL, "index")
        if fmt is None or size not in fmt.sizes or index >= len(fmt.fps):
            raise _oserror(errno.EINVAL, "VIDIOC_ENUM_FRAMEINTERVALS")
        _put(buf, _FRMIVAL, type=abi.FRMIVAL_TYPE_DISCRETE, numerator=1,
             denominator=fmt.fps[index])  # fmt: skip

    def _fill_format(self, dev: _DeviceState, buf: memoryview) -> None:
        colorspace = 8 if dev.fourcc == "YUYV" else 7  # V4L2_COLORSPACE_SRGB / _JPEG
        _put(buf, _FORMAT, width=dev.width, height=dev.height,
             pixelformat=abi.fourcc(dev.fourcc), field=abi.FIELD_NONE,
             bytesperline=dev.bytesperline(), sizeimage=dev.sizeimage(),
             colorspace=colorspace)  # fmt: skip

    def _vidioc_g_fmt(self, dev: _DeviceState, buf: memoryview) -> None:
        if _get(buf, _FORMAT, "type") != abi.BUF_TYPE_VIDEO_CAPTURE:
            raise _oserror(errno.EINVAL, "VIDIOC_G_FMT type")
        self._fill_format(dev, buf)

    def _vidioc_s_fmt(self, dev: _DeviceState, buf: memoryview) -> None:
        if _get(buf, _FORMAT, "type") != abi.BUF_TYPE_VIDEO_CAPTURE:
            raise _oserror(errno.EINVAL, "VIDIOC_S_FMT type")
        if dev.buffers:
            raise _oserror(errno.EBUSY, "VIDIOC_S_FMT with buffers allocated")
        fmt = self._offered(dev, _get(buf, _FORMAT, "pixelformat")) or dev.camera.formats[0]
        want_w, want_h = _get(buf, _FORMAT, "width"), _get(buf, _FORMAT, "height")

        def distance(size: tuple[int, int]) -> int:  # uvcvideo's nearest-size metric
            w, h = size
            overlap = min(w, want_w) * min(h, want_h)
            return w * h + want_w * want_h - 2 * overlap

        dev.fourcc = fmt.fourcc
        dev.width, dev.height = min(fmt.sizes, key=distance)
        if dev.fps not in fmt.fps:
            dev.fps = fmt.fps[0]
        self._fill_format(dev, buf)

    def _parm(self, dev: _DeviceState, buf: memoryview) -> None:
        _put(buf, _PARM, capability=abi.CAP_TIMEPERFRAME, capturemode=0, numerator=1,
             denominator=dev.fps)  # fmt: skip

    def _vidioc_g_parm(self, dev: _DeviceState, buf: memoryview) -> None:
        self._parm(dev, buf)

    def _vidioc_s_parm(self, dev: _DeviceState, buf: memoryview) -> None:
        if _get(buf, _PARM, "type") != abi.BUF_TYPE_VIDEO_CAPTURE:
            raise _oserror(errno.EINVAL, "VIDIOC_S_PARM type")
        num, den = _get(buf, _PARM, "numerator"), _get(buf, _PARM, "denominator")
        fmt = self._offered(dev, abi.fourcc(dev.fourcc))
        if num and den and fmt is not None:
            dev.fps = min(fmt.fps, key=lambda f: abs(f - den / num))
        self._parm(dev, buf)

    def _vidioc_reqbufs(self, dev: _DeviceState, buf: memoryview) -> None:
        if _get(buf, _REQBUFS, "memory") != abi.MEMORY_MMAP:
            raise _oserror(errno.EINVAL, "VIDIOC_REQBUFS memory")
        if dev.streaming:
            raise _oserror(errno.EBUSY, "VIDIOC_REQBUFS while streaming")
        count = _get(buf, _REQBUFS, "count")
        length = -(-dev.sizeimage() // _PAGE) * _PAGE
        count = 0 if count == 0 else min(max(count, 2), 32)
        dev.buffers = [_Buffer(i, length) for i in range(count)]
        _put(buf, _REQBUFS, count=count, capabilities=1)  # V4L2_BUF_CAP_SUPPORTS_MMAP

    def _buffer(self, dev: _DeviceState, buf: memoryview, name: str) -> _Buffer:
        if _get(buf, _BUFFER, "type") != abi.BUF_TYPE_VIDEO_CAPTURE:
            raise _oserror(errno.EINVAL, f"{name} type")
        index = _get(buf, _BUFFER, "index")
        if index >= len(dev.buffers):
            raise _oserror(errno.EINVAL, f"{name} index {index}")
        return dev.buffers[index]

    def _fill_buffer(self, b: _Buffer, buf: memoryview) -> None:
        flags = b.flags & ~(abi.BUF_FLAG_QUEUED | abi.BUF_FLAG_DONE)
        if b.mapped:
            flags |= abi.BUF_FLAG_MAPPED
        if b.state == "queued":
            flags |= abi.BUF_FLAG_QUEUED
        sec, rest = divmod(b.t_ns, 1_000_000_000)
        _put(buf, _BUFFER, index=b.index, type=abi.BUF_TYPE_VIDEO_CAPTURE,
             bytesused=b.bytesused, flags=flags, field=abi.FIELD_NONE, tv_sec=sec,
             tv_usec=rest // 1000, sequence=b.sequence, memory=abi.MEMORY_MMAP,
             offset=b.offset, length=b.length)  # fmt: skip

    def _vidioc_querybuf(self, dev: _DeviceState, buf: memoryview) -> None:
        self._fill_buffer(self._buffer(dev, buf, "VIDIOC_QUERYBUF"), buf)

    def _vidioc_qbuf(self, dev: _DeviceState, buf: memoryview) -> None:
        b = self._buffer(dev, buf, "VIDIOC_QBUF")
        if _get(buf, _BUFFER, "memory") != abi.MEMORY_MMAP or b.state != "dequeued":
            raise _oserror(errno.EINVAL, f"VIDIOC_QBUF buffer {b.index} ({b.state})")
        b.state = "queued"
        b.flags = 0
        self._fill_buffer(b, buf)
        self._cond.notify_all()

    def _vidioc_dqbuf(self, dev: _DeviceState, buf: memoryview) -> None:
        if not dev.streaming:
            raise _oserror(errno.EINVAL, "VIDIOC_DQBUF while not streaming")
        if self.realtime:
            self._advance(dev)  # frames that fell due; as fast as possible, only select() waits
        if dev.gone:
            raise _oserror(errno.ENODEV, "VIDIOC_DQBUF")
        done = [b for b in dev.buffers if b.state == "done"]
        if not done:
            raise _oserror(errno.EAGAIN, "VIDIOC_DQBUF")
        b = min(done, key=lambda b: b.sequence)
        code = dev.camera.dqbuf_errors.get(b.sequence)
        if code is not None and b.sequence not in dev.dqbuf_failed:
            dev.dqbuf_failed.add(b.sequence)
            raise _oserror(code, "VIDIOC_DQBUF")
        b.state = "dequeued"
        self._fill_buffer(b, buf)

    def _vidioc_streamon(self, dev: _DeviceState, buf: memoryview) -> None:
        if struct.unpack_from("<i", buf, 0)[0] != abi.BUF_TYPE_VIDEO_CAPTURE:
            raise _oserror(errno.EINVAL, "VIDIOC_STREAMON type")
        if not dev.buffers:
            raise _oserror(errno.EINVAL, "VIDIOC_STREAMON without buffers")
        if not dev.streaming:
            dev.streaming = True
            dev.frame_n = 0
            dev.stream_host_ns = time.monotonic_ns()
        self._cond.notify_all()

    def _vidioc_streamoff(self, dev: _DeviceState, buf: memoryview) -> None:
        dev.streaming = False
        for b in dev.buffers:
            b.state = "dequeued"
