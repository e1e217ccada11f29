"""The one choke point between the V4L2 driver and the kernel.

Every system call the driver makes goes through a `Syscalls` object: `open`, `close`, `ioctl`,
`mmap`/`munmap`, `select`, a self-pipe to wake a blocked `select`, and `glob` to find devices.
`LinuxSyscalls` forwards them to the OS; `hw.endoscope.fake_v4l2.FakeV4L2` answers them as a
V4L2 capture driver would, from the same struct bytes. Failures are `OSError` with the kernel's
errno, exactly as the `os`/`fcntl` functions raise them; the driver turns them into
`hw.endoscope` errors naming the device and the request.
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import glob as _glob
import mmap
import os
import select as _select
from collections.abc import Sequence
from typing import Any, Protocol


class Syscalls(Protocol):
    def open(self, path: str) -> int:
        """Open a device read-write and non-blocking; the fd."""
        ...

    def close(self, fd: int) -> None: ...

    def ioctl(self, fd: int, request: int, arg: ctypes.Structure | ctypes.c_int) -> None:
        """Run `request` on `fd` with `arg` (a ctypes object, read and written in place)."""
        ...

    def mmap(self, fd: int, length: int, offset: int) -> Any:
        """Map a driver buffer (shared, read-write); an object with the buffer protocol."""
        ...

    def munmap(self, mapping: Any) -> None: ...

    def select(self, fds: Sequence[int], timeout_s: float | None) -> list[int]:
        """The fds of `fds` that are readable (or in error) within `timeout_s`."""
        ...

    def pipe(self) -> tuple[int, int]: ...

    def write(self, fd: int, data: bytes) -> int: ...

    def read(self, fd: int, size: int) -> bytes: ...

    def glob(self, pattern: str) -> list[str]:
        """Device paths matching a shell pattern, sorted."""
        ...


class LinuxSyscalls:
    """The real kernel, through `os`, `fcntl`, `mmap` and `select`."""

    def open(self, path: str) -> int:
        return os.open(path, os.O_RDWR | os.O_NONBLOCK | os.O_CLOEXEC)

    def close(self, fd: int) -> None:
        os.close(fd)

    def ioctl(self, fd: int, request: int, arg: ctypes.Structure | ctypes.c_int) -> None:
        while True:
            try:
                fcntl.ioctl(fd, request, arg, True)
                return
            except InterruptedError:  # EINTR: retry, as libv4l2 does
                continue

    def mmap(self, fd: int, length: int, offset: int) -> mmap.mmap:
        return mmap.mmap(
            fd,
            length,
            flags=mmap.MAP_SHARED,
            prot=mmap.PROT_READ | mmap.PROT_WRITE,
            offset=offset,
        )

    def munmap(self, mapping: mmap.mmap) -> None:
        mapping.close()

    def select(self, fds: Sequence[int], timeout_s: float | None) -> list[int]:
        try:
            readable, _, errored = _select.select(list(fds), [], list(fds), timeout_s)
        except InterruptedError:
            return []
        return sorted(set(readable) | set(errored))

    def pipe(self) -> tuple[int, int]:
        read_fd, write_fd = os.pipe2(os.O_NONBLOCK | os.O_CLOEXEC)
        return read_fd, write_fd

    def write(self, fd: int, data: bytes) -> int:
        try:
            return os.write(fd, data)
        except BlockingIOError:  # the pipe is full: a wake-up is already pending
            return 0

    def read(self, fd: int, size: int) -> bytes:
        try:
            return os.read(fd, size)
        except BlockingIOError:
            return b""

    def glob(self, pattern: str) -> list[str]:
        return sorted(_glob.glob(pattern))


def errno_name(code: int | None) -> str:
    if code is None:
        return "?"
    return errno.errorcode.get(code, str(code))
