"""V4L2 stereo capture: two devices paired by driver timestamp, or one side-by-side/top-bottom
device; MJPG or YUYV; the driver's buffer timestamp and sequence number kept on every frame.

Why our own thin ioctl layer rather than linuxpy or OpenCV:

- **OpenCV `CAP_V4L2`** gives the buffer timestamp (`CAP_PROP_POS_MSEC`) but never reads
  `v4l2_buffer.sequence`, so drops are invisible, and it hides the negotiation (a size the device
  does not offer is silently replaced). It cannot be the primary path.
- **linuxpy** reads both (`Frame.timestamp`, `Frame.frame_nb`) and is well done, but its system
  calls go through module-level functions (`linuxpy.ioctl.ioctl`, `mmap.mmap`, `select`) spread
  over several modules: testing against a fake kernel would mean patching a third-party package's
  internals, its API is still 0.x, and we use a dozen ioctls of it.
- **Here**, every system call goes through one `hw.endoscope.syscalls.Syscalls` object (open,
  ioctl, mmap, select, a wake-up pipe), the structs are ~200 lines of ctypes in `v4l2_abi`, and
  `hw.endoscope.fake_v4l2.FakeV4L2` answers at exactly that layer from the kernel's struct bytes.
  No dependency is added; the driver runs the same code against the fake and a real device.
  The OpenCV path stays as a plan B in `hw.endoscope.opencv` (drops inferred from timestamps).

Streaming is mmap with N buffers (default 4): DQBUF on a non-blocking fd after `select`, copy
out, QBUF back at once, so the driver never runs out of buffers because of a slow consumer (the
`StereoSource` queue absorbs that, dropping the oldest). Timestamps: `t_device_ns` is the buffer
timestamp (CLOCK_MONOTONIC on UVC, start of exposure where the flags say SOE; the same clock as
`time.monotonic_ns()`), `t_ns` the host time at dequeue. Drops are the gaps in the 32-bit
sequence counter (wrap-around handled), plus buffers the driver flags as erroneous
(V4L2_BUF_FLAG_ERROR: uvcvideo's transient transfer errors), counted apart, once each.

Errors: ENODEV and ENXIO mean the device is gone (`EndoscopeDisconnectedError`). EIO is *not*
a disconnect: uvcvideo reports a transient transfer error by flagging the buffer (counted and
skipped above), and an EIO from DQBUF means videobuf2 has put the queue in its error state
(`vb2_queue_error`), which lasts until STREAMOFF — every further DQBUF fails and `select`
reports an error at once, so counting it and going on would only spin. It is raised as an
`EndoscopeDeviceError` (errno EIO) that ends the stream; closing and reopening the device
recovers it. A payload that does not decode at all (an empty or corrupt MJPG buffer: the
driver cannot check compressed data) is one bad frame: the source counts it
(`EyeStats.corrupt_frames`), skips it and goes on, and the next frame's `dropped_before` covers
it. A payload that decodes to the wrong size, or a YUYV buffer shorter than its format (which
uvcvideo would have flagged as an error), means the format is not what was negotiated: an
`EndoscopeFrameError` that ends the stream.

Two devices are read by one thread selecting on both; frames are paired when their timestamps
differ by at most `max_skew_ns` (default: half a frame period); a frame whose partner cannot
come any more (the other eye has a later frame) is discarded and counted as unpaired. The pair
carries the left eye's sequence and timestamp and `eye_skew_ns = t_right - t_left`. From two
MJPG devices the pair also carries each eye's JPEG as it came (`StereoFrame.encoded`), which a
recorder keeps instead of encoding the decoded image again; a single MJPG device's frame
carries its one JPEG, which holds both eyes, and the layout that packs them.
"""

from __future__ import annotations

import collections
import contextlib
import ctypes
import errno
import threading
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from hw.endoscope import v4l2_abi as abi
from hw.endoscope.errors import (
    EndoscopeCorruptFrameError,
    EndoscopeDeviceError,
    EndoscopeDisconnectedError,
    EndoscopeFormatError,
    EndoscopeFrameError,
    EndoscopeTimeoutError,
    EndoscopeUsageError,
)
from hw.endoscope.source import LAYOUTS, StereoFrame, StereoSource, split_packed
from hw.endoscope.syscalls import LinuxSyscalls, Syscalls, errno_name

SUPPORTED_FORMATS = ("MJPG", "YUYV")
_SEQ_MOD = 1 << 32
_GONE = (errno.ENODEV, errno.ENXIO)  # not EIO: see the module docstring


@dataclass(frozen=True)
class CaptureFormat:
    """What to ask one device for: pixel format, frame size (the whole device frame: 2W×H for a
    side-by-side device) and rate."""

    pixel_format: str = "MJPG"
    width: int = 384
    height: int = 384
    fps: float = 25.0

    def __post_init__(self) -> None:
        if self.pixel_format not in SUPPORTED_FORMATS:
            raise EndoscopeUsageError(
                f"pixel_format must be one of {SUPPORTED_FORMATS}, got {self.pixel_format!r}"
            )
        if self.width <= 0 or self.height <= 0 or self.fps <= 0:
            raise EndoscopeUsageError(
                f"width, height and fps must be positive, got {self.width}x{self.height}"
                f" @ {self.fps}"
            )


@dataclass(frozen=True)
class NegotiatedFormat:
    """What the driver agreed to (VIDIOC_S_FMT / S_PARM answers)."""

    pixel_format: str
    width: int
    height: int
    bytesperline: int
    sizeimage: int
    fps: float


@dataclass(frozen=True)
class RawFrame:
    """One dequeued buffer, copied out of the driver's memory."""

    data: bytes = field(repr=False)
    t_ns: int  # host time at dequeue
    t_device_ns: int  # v4l2_buffer.timestamp
    sequence: int  # v4l2_buffer.sequence
    dropped_before: int  # buffers missed since the previous good frame of this device:
    # sequence gaps plus error buffers, so that sequence - previous.sequence - 1 == dropped_before
    flags: int


@dataclass(frozen=True)
class DeviceInfo:
    """A device as `arthromap camera list` shows it."""

    path: str
    driver: str
    card: str
    bus_info: str
    capture: bool
    formats: dict[str, list[tuple[int, int, tuple[float, ...]]]] = field(default_factory=dict)


def _ioctl_error(path: str, request: int, exc: OSError) -> EndoscopeDeviceError:
    """Our error for a failed ioctl, naming the device, the request and the errno; a
    disconnect for ENODEV/ENXIO."""
    name = abi.REQUEST_NAMES.get(request, hex(request))
    message = f"{name} failed: {errno_name(exc.errno)} ({exc.strerror or exc})"
    kind = EndoscopeDisconnectedError if exc.errno in _GONE else EndoscopeDeviceError
    return kind(path, message, exc.errno)


def _ioctl(sys: Syscalls, path: str, fd: int, request: int, arg: object) -> None:
    """One ioctl, with failures turned into our errors naming the device and the request."""
    try:
        sys.ioctl(fd, request, arg)  # type: ignore[arg-type]
    except OSError as exc:
        raise _ioctl_error(path, request, exc) from exc


def _text(raw: bytes) -> str:
    return raw.split(b"\0", 1)[0].decode("utf-8", "replace")


class V4L2Device:
    """One V4L2 capture device, streaming by mmap. Constructing does no I/O; `open()` opens,
    negotiates and maps; `start()` streams; `dequeue()` returns the next `RawFrame` or None when
    none is ready; `close()` is idempotent."""

    def __init__(
        self,
        path: str,
        fmt: CaptureFormat | None = None,
        *,
        syscalls: Syscalls | None = None,
        buffers: int = 4,
        strict_format: bool = True,
    ) -> None:
        if buffers < 2:
            raise EndoscopeUsageError(f"{path}: at least 2 buffers are needed, got {buffers}")
        self.path = path
        self.requested = fmt or CaptureFormat()
        self.sys: Syscalls = syscalls or LinuxSyscalls()
        self.n_buffers = buffers
        self.strict_format = strict_format
        self.format: NegotiatedFormat | None = None
        self.timestamp_flags = 0
        self.frames = 0
        self.dropped = 0  # sequence gaps: frames the driver never delivered
        self.error_buffers = 0  # buffers delivered with V4L2_BUF_FLAG_ERROR (not in `dropped`)
        self._fd: int | None = None
        self._maps: list[object] = []
        self._streaming = False
        self._last_sequence: int | None = None  # of the last buffer, good or flagged
        self._missed = 0  # buffers missed since the last good frame (its `dropped_before`)

    # -- lifecycle ----------------------------------------------------------------------------
    def fileno(self) -> int:
        if self._fd is None:
            raise EndoscopeUsageError(f"{self.path}: not open")
        return self._fd

    def open(self) -> V4L2Device:
        """Open, check the capabilities, negotiate `requested` and map the buffers; on failure
        everything is released. Refused on a device that is open already."""
        self.open_for_query()
        try:
            self._check_capabilities()
            self.format = self._negotiate()
            self._map_buffers()
        except BaseException:
            self.close()
            raise
        return self

    def start(self) -> None:
        """Queue every buffer and stream (the driver's sequence counter starts at 0)."""
        self._last_sequence, self._missed = None, 0
        for index in range(len(self._maps)):
            self._queue(index)
        _ioctl(self.sys, self.path, self.fileno(), abi.VIDIOC_STREAMON,
               ctypes.c_int(abi.BUF_TYPE_VIDEO_CAPTURE))  # fmt: skip
        self._streaming = True

    def close(self) -> None:
        """Stop streaming, unmap and free the buffers and close the device; idempotent. Every
        step is tried and the fd is closed whatever fails; a failed munmap is raised after."""
        fd, self._fd = self._fd, None
        if fd is None:
            return
        maps, self._maps = self._maps, []
        streaming, self._streaming = self._streaming, False
        unmap_failure: tuple[int, OSError] | None = None
        try:
            if streaming:
                with contextlib.suppress(OSError):  # gone already: nothing to stop
                    self.sys.ioctl(
                        fd, abi.VIDIOC_STREAMOFF, ctypes.c_int(abi.BUF_TYPE_VIDEO_CAPTURE)
                    )
            for index, mapping in enumerate(maps):
                try:
                    self.sys.munmap(mapping)
                except OSError as exc:
                    unmap_failure = unmap_failure or (index, exc)
            request = abi.v4l2_requestbuffers(
                count=0, type=abi.BUF_TYPE_VIDEO_CAPTURE, memory=abi.MEMORY_MMAP
            )
            with contextlib.suppress(OSError):  # gone, or still mapped: freed with the fd
                self.sys.ioctl(fd, abi.VIDIOC_REQBUFS, request)
        finally:
            self.sys.close(fd)
        if unmap_failure is not None:
            index, exc = unmap_failure
            raise EndoscopeDeviceError(
                self.path, f"munmap of buffer {index} failed: {exc}", exc.errno
            ) from exc

    def __enter__(self) -> V4L2Device:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- negotiation --------------------------------------------------------------------------
    def _check_capabilities(self) -> None:
        cap = abi.v4l2_capability()
        _ioctl(self.sys, self.path, self.fileno(), abi.VIDIOC_QUERYCAP, cap)
        caps = cap.device_caps if cap.capabilities & abi.CAP_DEVICE_CAPS else cap.capabilities
        if not caps & abi.CAP_VIDEO_CAPTURE:
            raise EndoscopeDeviceError(
                self.path, f"not a video capture device (device_caps={caps:#010x})"
            )
        if not caps & abi.CAP_STREAMING:
            raise EndoscopeDeviceError(
                self.path, f"does not support streaming I/O (device_caps={caps:#010x})"
            )

    def offered_formats(self) -> list[str]:
        """The fourccs of VIDIOC_ENUM_FMT, in the driver's order."""
        out = []
        for index in range(64):
            desc = abi.v4l2_fmtdesc(index=index, type=abi.BUF_TYPE_VIDEO_CAPTURE)
            try:
                self.sys.ioctl(self.fileno(), abi.VIDIOC_ENUM_FMT, desc)
            except OSError as exc:
                if exc.errno == errno.EINVAL:
                    break
                raise _ioctl_error(self.path, abi.VIDIOC_ENUM_FMT, exc) from exc
            out.append(abi.fourcc_str(desc.pixelformat))
        return out

    def _negotiate(self) -> NegotiatedFormat:
        want = self.requested
        offered = self.offered_formats()
        if want.pixel_format not in offered:
            raise EndoscopeFormatError(
                f"{self.path}: pixel format {want.pixel_format} is not offered; "
                f"the device offers {offered or 'none'}"
            )
        fmt = abi.v4l2_format(type=abi.BUF_TYPE_VIDEO_CAPTURE)
        fmt.fmt.pix.width = want.width
        fmt.fmt.pix.height = want.height
        fmt.fmt.pix.pixelformat = abi.fourcc(want.pixel_format)
        fmt.fmt.pix.field = abi.FIELD_NONE
        _ioctl(self.sys, self.path, self.fileno(), abi.VIDIOC_S_FMT, fmt)
        pix = fmt.fmt.pix
        got_format = abi.fourcc_str(pix.pixelformat)
        if got_format != want.pixel_format:
            raise EndoscopeFormatError(
                f"{self.path}: asked for pixel format {want.pixel_format}, "
                f"the driver set {got_format}"
            )
        if (pix.width, pix.height) != (want.width, want.height) and self.strict_format:
            raise EndoscopeFormatError(
                f"{self.path}: asked for size {want.width}x{want.height} {want.pixel_format}, "
                f"the driver offers {pix.width}x{pix.height} (pass strict_format=False to "
                f"accept it)"
            )
        bytesperline = pix.bytesperline or (pix.width * 2 if got_format == "YUYV" else 0)
        if got_format == "YUYV" and bytesperline < pix.width * 2:
            raise EndoscopeFormatError(
                f"{self.path}: YUYV bytesperline {bytesperline} < 2 x width {pix.width}"
            )
        fps = self._set_rate(want.fps)
        if abs(fps - want.fps) > 1e-3 * want.fps and self.strict_format:
            raise EndoscopeFormatError(
                f"{self.path}: asked for {want.fps:g} fps at {pix.width}x{pix.height}, "
                f"the driver set {fps:g} fps (pass strict_format=False to accept it)"
            )
        return NegotiatedFormat(got_format, pix.width, pix.height, bytesperline, pix.sizeimage, fps)

    def _set_rate(self, fps: float) -> float:
        parm = abi.v4l2_streamparm(type=abi.BUF_TYPE_VIDEO_CAPTURE)
        _ioctl(self.sys, self.path, self.fileno(), abi.VIDIOC_G_PARM, parm)
        capture = parm.parm.capture
        if capture.capability & abi.CAP_TIMEPERFRAME:
            capture.timeperframe.numerator = 1000
            capture.timeperframe.denominator = round(fps * 1000)
            _ioctl(self.sys, self.path, self.fileno(), abi.VIDIOC_S_PARM, parm)
        frac = parm.parm.capture.timeperframe
        if not frac.numerator or not frac.denominator:
            return fps  # the driver does not say: trust the request
        return frac.denominator / frac.numerator

    def _map_buffers(self) -> None:
        request = abi.v4l2_requestbuffers(
            count=self.n_buffers, type=abi.BUF_TYPE_VIDEO_CAPTURE, memory=abi.MEMORY_MMAP
        )
        _ioctl(self.sys, self.path, self.fileno(), abi.VIDIOC_REQBUFS, request)
        if request.count < 2:
            raise EndoscopeDeviceError(self.path, f"only {request.count} buffers granted")
        for index in range(request.count):
            buf = self._new_buffer(index)
            _ioctl(self.sys, self.path, self.fileno(), abi.VIDIOC_QUERYBUF, buf)
            try:
                self._maps.append(self.sys.mmap(self.fileno(), buf.length, buf.m.offset))
            except OSError as exc:
                raise EndoscopeDeviceError(
                    self.path, f"mmap of buffer {index} failed: {exc}", exc.errno
                ) from exc

    # -- streaming ----------------------------------------------------------------------------
    @staticmethod
    def _new_buffer(index: int = 0) -> abi.v4l2_buffer:
        return abi.v4l2_buffer(index=index, type=abi.BUF_TYPE_VIDEO_CAPTURE, memory=abi.MEMORY_MMAP)

    def _queue(self, index: int) -> None:
        _ioctl(self.sys, self.path, self.fileno(), abi.VIDIOC_QBUF, self._new_buffer(index))

    def dequeue(self) -> RawFrame | None:
        """The next good frame, or None when no buffer is ready (EAGAIN) or the one ready was
        flagged as erroneous by the driver (counted in `error_buffers`, and in the next good
        frame's `dropped_before`). A failed DQBUF is raised as it came (see the module
        docstring for which errnos are a disconnect)."""
        buf = self._new_buffer()
        try:
            self.sys.ioctl(self.fileno(), abi.VIDIOC_DQBUF, buf)
        except BlockingIOError:
            return None
        except OSError as exc:
            raise _ioctl_error(self.path, abi.VIDIOC_DQBUF, exc) from exc
        t_ns = time.monotonic_ns()
        if buf.index >= len(self._maps) or buf.bytesused > buf.length:
            raise EndoscopeDeviceError(
                self.path, f"DQBUF returned buffer {buf.index} with {buf.bytesused} bytes used"
            )
        failed = buf.flags & abi.BUF_FLAG_ERROR
        data = b"" if failed else bytes(memoryview(self._maps[buf.index])[: buf.bytesused])
        self._queue(buf.index)
        self.timestamp_flags = buf.flags & (
            abi.BUF_FLAG_TIMESTAMP_MASK | abi.BUF_FLAG_TSTAMP_SRC_MASK
        )
        gap = self._gap(buf.sequence)
        self.dropped += gap
        if failed:
            self.error_buffers += 1
            self._missed += gap + 1
            return None
        missed, self._missed = self._missed + gap, 0
        self.frames += 1
        t_device_ns = buf.timestamp.tv_sec * 1_000_000_000 + buf.timestamp.tv_usec * 1000
        return RawFrame(data, t_ns, t_device_ns, buf.sequence, missed, buf.flags)

    def _gap(self, sequence: int) -> int:
        last, self._last_sequence = self._last_sequence, sequence
        if last is None:
            return sequence  # the counter starts at 0 at STREAMON
        return (sequence - last - 1) % _SEQ_MOD

    @property
    def clock(self) -> str:
        """Which clock the driver stamps buffers with."""
        kind = self.timestamp_flags & abi.BUF_FLAG_TIMESTAMP_MASK
        return {
            abi.BUF_FLAG_TIMESTAMP_MONOTONIC: "CLOCK_MONOTONIC",
            abi.BUF_FLAG_TIMESTAMP_COPY: "copied",
        }.get(kind, "unknown")

    # -- decoding -----------------------------------------------------------------------------
    def decode(self, frame: RawFrame) -> np.ndarray:
        """The frame as uint8 BGR (H, W, 3). An MJPG payload that does not decode (empty,
        corrupt) is an `EndoscopeCorruptFrameError`; one of the wrong size or a short YUYV
        buffer an `EndoscopeFrameError`."""
        fmt = self.format
        assert fmt is not None
        where = f"{self.path}: frame sequence {frame.sequence}"
        if fmt.pixel_format == "MJPG":
            corrupt = f"{where}: {len(frame.data)} bytes do not decode as MJPG"
            try:
                image = cv2.imdecode(np.frombuffer(frame.data, np.uint8), cv2.IMREAD_COLOR)
            except cv2.error as exc:  # an empty buffer fails OpenCV's assertion
                raise EndoscopeCorruptFrameError(corrupt) from exc
            if image is None:
                raise EndoscopeCorruptFrameError(corrupt)
            if image.shape[:2] != (fmt.height, fmt.width):
                raise EndoscopeFrameError(
                    f"{where}: MJPG decodes to {image.shape[1]}x{image.shape[0]}, "
                    f"negotiated {fmt.width}x{fmt.height}"
                )
            return image
        need = fmt.bytesperline * (fmt.height - 1) + fmt.width * 2
        if len(frame.data) < need:
            raise EndoscopeFrameError(
                f"{where}: {len(frame.data)} bytes, YUYV {fmt.width}x{fmt.height} "
                f"(bytesperline {fmt.bytesperline}) needs {need}"
            )
        rows = np.frombuffer(frame.data, np.uint8, count=need)
        rows = np.lib.stride_tricks.as_strided(
            rows, (fmt.height, fmt.width * 2), (fmt.bytesperline, 1)
        )
        packed = np.ascontiguousarray(rows).reshape(fmt.height, fmt.width, 2)
        return cv2.cvtColor(packed, cv2.COLOR_YUV2BGR_YUYV)

    # -- description --------------------------------------------------------------------------
    def open_for_query(self) -> V4L2Device:
        """Open the device node only (no negotiation, no buffers): enough for `describe`. On a
        device that is open already it is an `EndoscopeUsageError` (close it first)."""
        if self._fd is not None:
            raise EndoscopeUsageError(f"{self.path}: open() on a device that is already open")
        try:
            self._fd = self.sys.open(self.path)
        except OSError as exc:
            raise EndoscopeDeviceError(
                self.path, f"cannot open: {exc.strerror or exc}", exc.errno
            ) from exc
        return self

    def describe(self) -> DeviceInfo:
        """Capabilities and every format, size and rate the device offers (works after `open`
        or `open_for_query`)."""
        cap = abi.v4l2_capability()
        _ioctl(self.sys, self.path, self.fileno(), abi.VIDIOC_QUERYCAP, cap)
        caps = cap.device_caps if cap.capabilities & abi.CAP_DEVICE_CAPS else cap.capabilities
        info = DeviceInfo(self.path, _text(cap.driver), _text(cap.card), _text(cap.bus_info),
                          bool(caps & abi.CAP_VIDEO_CAPTURE))  # fmt: skip
        if not info.capture:
            return info
        for code in self.offered_formats():
            sizes = []
            for index in range(256):
                size = abi.v4l2_frmsizeenum(index=index, pixel_format=abi.fourcc(code))
                try:
                    self.sys.ioctl(self.fileno(), abi.VIDIOC_ENUM_FRAMESIZES, size)
                except OSError:
                    break
                if size.type != abi.FRMSIZE_TYPE_DISCRETE:
                    sw = size.stepwise
                    sizes.append((sw.max_width, sw.max_height, ()))
                    break
                w, h = size.discrete.width, size.discrete.height
                sizes.append((w, h, self._rates(code, w, h)))
            info.formats[code] = sizes
        return info

    def _rates(self, code: str, width: int, height: int) -> tuple[float, ...]:
        rates = []
        for index in range(64):
            ival = abi.v4l2_frmivalenum(
                index=index, pixel_format=abi.fourcc(code), width=width, height=height
            )
            try:
                self.sys.ioctl(self.fileno(), abi.VIDIOC_ENUM_FRAMEINTERVALS, ival)
            except OSError:
                break
            frac = ival.discrete if ival.type == abi.FRMIVAL_TYPE_DISCRETE else ival.stepwise.min
            if frac.numerator:
                rates.append(frac.denominator / frac.numerator)
            if ival.type != abi.FRMIVAL_TYPE_DISCRETE:
                break
        return tuple(rates)


def list_devices(
    syscalls: Syscalls | None = None, pattern: str = "/dev/video*"
) -> list[DeviceInfo]:
    """Every V4L2 device matching `pattern`, described (metadata-only nodes included, with
    `capture=False`). Devices that cannot be opened are skipped."""
    sys = syscalls or LinuxSyscalls()
    out = []
    for path in sys.glob(pattern):
        device = V4L2Device(path, syscalls=sys)
        try:
            device.open_for_query()
        except EndoscopeDeviceError:
            continue
        try:
            out.append(device.describe())
        except EndoscopeDeviceError:
            continue
        finally:
            device.close()
    return out


@dataclass
class EyeStats:
    """Per-device counters of a stereo source: `frames` dequeued good; `sequence_gaps` frames
    the driver never delivered; `error_buffers` delivered flagged as erroneous; `unpaired`
    good frames discarded for want of a partner (the other eye's frame missing or corrupt);
    `corrupt_frames` good buffers whose payload did not decode (skipped)."""

    frames: int = 0
    sequence_gaps: int = 0
    error_buffers: int = 0
    unpaired: int = 0
    corrupt_frames: int = 0


class V4L2StereoSource(StereoSource):
    """Stereo frames from two V4L2 devices (`left`, `right`) or one device whose frames hold
    both eyes (`right=None`, `layout` side-by-side: left eye in the left half; top-bottom: left
    eye on top).

    `fmt` is asked of each device (the whole frame of a single stereo device). `max_skew_ns`
    bounds the timestamp difference of a pair (default half a frame period). `stall_timeout_s`:
    a device that gives no frame for that long while streaming is an error.
    """

    _PENDING_MAX = 8

    def __init__(
        self,
        left: str,
        right: str | None = None,
        *,
        fmt: CaptureFormat | None = None,
        layout: str = "side-by-side",
        max_skew_ns: int | None = None,
        syscalls: Syscalls | None = None,
        buffers: int = 4,
        strict_format: bool = True,
        stall_timeout_s: float = 5.0,
        queue_size: int = 4,
    ) -> None:
        super().__init__(
            queue_size=queue_size, name=f"v4l2:{left}" + (f"+{right}" if right else "")
        )
        if layout not in LAYOUTS:
            raise EndoscopeUsageError(f"layout must be one of {LAYOUTS}, got {layout!r}")
        if right is not None and right == left:
            raise EndoscopeUsageError(f"left and right are the same device {left!r}")
        self.layout = layout
        self.sys: Syscalls = syscalls or LinuxSyscalls()
        fmt = fmt or CaptureFormat()
        paths = [left] if right is None else [left, right]
        self.devices = [
            V4L2Device(p, fmt, syscalls=self.sys, buffers=buffers, strict_format=strict_format)
            for p in paths
        ]
        self.max_skew_ns = max_skew_ns
        self.stall_timeout_s = stall_timeout_s
        self.eye_stats = [EyeStats() for _ in paths]
        self._pending: list[collections.deque[RawFrame]] = [collections.deque() for _ in paths]
        self._last_paired_sequence: int | None = None
        self._wake: tuple[int, int] | None = None
        self._last_frame_s = [0.0] * len(paths)

    @property
    def stereo_devices(self) -> int:
        return len(self.devices)

    def _open(self) -> None:
        self._wake = self.sys.pipe()
        for device in self.devices:
            device.open()
            fmt = device.format
            assert fmt is not None
            if len(self.devices) == 1:
                halves = fmt.width if self.layout == "side-by-side" else fmt.height
                if halves % 2:
                    raise EndoscopeFormatError(
                        f"{device.path}: a {self.layout} frame needs an even "
                        f"{'width' if self.layout == 'side-by-side' else 'height'}, got "
                        f"{fmt.width}x{fmt.height}"
                    )
        if self.max_skew_ns is None:
            fps = min(d.format.fps for d in self.devices if d.format is not None)
            self.max_skew_ns = round(0.5e9 / fps)
        now = time.monotonic()
        for device in self.devices:
            device.start()
        self._last_frame_s = [now] * len(self.devices)
        self._pending = [collections.deque() for _ in self.devices]
        self._last_paired_sequence = None

    def _wake_capture(self) -> None:
        if self._wake is not None:
            self.sys.write(self._wake[1], b"x")

    def _close(self) -> None:
        wake, self._wake = self._wake, None
        with contextlib.ExitStack() as closing:  # every close runs, whichever raises
            for device in self.devices:
                closing.callback(device.close)
            for fd in wake or ():
                closing.callback(self.sys.close, fd)

    def _capture(self, stop: threading.Event) -> StereoFrame | None:
        assert self._wake is not None
        fds = {device.fileno(): i for i, device in enumerate(self.devices)}
        frame = self._pair()  # frames drained at the last wake-up go out before waiting again
        if frame is not None:
            return frame
        while not stop.is_set():
            ready = self.sys.select([*fds, self._wake[0]], min(self.stall_timeout_s, 1.0))
            if self._wake[0] in ready:
                self.sys.read(self._wake[0], 64)
                return None
            now = time.monotonic()
            for fd in ready:
                eye = fds[fd]
                device = self.devices[eye]
                # at most the buffers the driver holds: frames completing while this loop
                # runs wait for the next wake-up, so a stream can never keep it from pairing
                for _ in range(device.n_buffers):
                    if (raw := device.dequeue()) is None:
                        break
                    self._last_frame_s[eye] = now
                    self._note(eye, raw)
                stats = self.eye_stats[eye]
                stats.frames, stats.sequence_gaps = device.frames, device.dropped
                stats.error_buffers = device.error_buffers
            for eye, last in enumerate(self._last_frame_s):
                if now - last > self.stall_timeout_s:
                    raise EndoscopeTimeoutError(
                        f"{self.devices[eye].path}: no frame for {now - last:.1f} s "
                        f"(stall_timeout_s={self.stall_timeout_s})"
                    )
            frame = self._pair()
            if frame is not None:
                return frame
        return None

    def _note(self, eye: int, raw: RawFrame) -> None:
        pending = self._pending[eye]
        pending.append(raw)
        while len(pending) > self._PENDING_MAX:
            pending.popleft()
            self.eye_stats[eye].unpaired += 1

    def _gap_since_emitted(self, sequence: int) -> int:
        """Frames of the (left) device between the last frame emitted and this one: the
        driver's drops and the frames discarded here (unpaired, or past `_PENDING_MAX`)."""
        last, self._last_paired_sequence = self._last_paired_sequence, sequence
        return sequence if last is None else (sequence - last - 1) % _SEQ_MOD

    def _decode(self, eye: int, raw: RawFrame) -> np.ndarray | None:
        """The eye's image, or None for a payload that does not decode (counted)."""
        try:
            return self.devices[eye].decode(raw)
        except EndoscopeCorruptFrameError:
            self.eye_stats[eye].corrupt_frames += 1
            return None

    def _pair(self) -> StereoFrame | None:
        if len(self.devices) == 1:
            while self._pending[0]:
                raw = self._pending[0].popleft()
                image = self._decode(0, raw)
                if image is not None:
                    return self._single(raw, image)
            return None
        lefts, rights = self._pending
        assert self.max_skew_ns is not None
        while lefts and rights:
            left, right = lefts[0], rights[0]
            skew = right.t_device_ns - left.t_device_ns
            if abs(skew) <= self.max_skew_ns:
                lefts.popleft()
                rights.popleft()
                images = (self._decode(0, left), self._decode(1, right))
                if images[0] is None or images[1] is None:
                    for eye, image in enumerate(images):
                        if image is not None:  # the intact partner of a corrupt frame
                            self.eye_stats[eye].unpaired += 1
                    continue
                gap = self._gap_since_emitted(left.sequence)
                as_sent = all(d.format and d.format.pixel_format == "MJPG" for d in self.devices)
                return StereoFrame(
                    left=images[0],
                    right=images[1],
                    t_ns=max(left.t_ns, right.t_ns),
                    t_device_ns=left.t_device_ns,
                    sequence=left.sequence,
                    dropped_before=gap,
                    eye_skew_ns=skew,
                    encoded=(left.data, right.data) if as_sent else None,
                )
            eye = 0 if skew > 0 else 1  # the older head can no longer find a partner
            self._pending[eye].popleft()
            self.eye_stats[eye].unpaired += 1
        return None

    def _single(self, raw: RawFrame, image: np.ndarray) -> StereoFrame:
        """The frame of a single stereo device, split into its eyes by `layout`."""
        left, right = split_packed(image, self.layout)
        as_sent = self.devices[0].format.pixel_format == "MJPG"  # type: ignore[union-attr]
        return StereoFrame(
            left=np.ascontiguousarray(left),
            right=np.ascontiguousarray(right),
            t_ns=raw.t_ns,
            t_device_ns=raw.t_device_ns,
            sequence=raw.sequence,
            dropped_before=self._gap_since_emitted(raw.sequence),
            encoded=(raw.data,) if as_sent else None,
            layout=self.layout if as_sent else None,
        )
