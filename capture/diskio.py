"""The one choke point of the recorder's file-system calls.

Every byte a recording writes goes through a `DiskIO`: atomic whole-file writes (temporary name,
write, fsync, rename), append-only files opened exclusively, fsync of files and folders, and the
free-space query. Tests swap in a subclass that fails at exactly this layer (`_write` raising
ENOSPC after a byte budget, as a full disk does), the way linuxpy's drivers are tested against a
fake `ioctl`.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

_O_CLOEXEC = getattr(os, "O_CLOEXEC", 0)


class DiskIO:
    """Plain POSIX calls. `durable=False` skips fsync (faster; safe against a killed process,
    not against power loss)."""

    def __init__(self, *, durable: bool = True) -> None:
        self.durable = durable

    # -- the lowest layer (what a fake overrides) ----------------------------------------------
    def _open(self, path: Path, flags: int, mode: int = 0o644) -> int:
        return os.open(path, flags | _O_CLOEXEC, mode)

    def _write(self, fd: int, data: memoryview) -> int:
        return os.write(fd, data)

    def _fsync(self, fd: int) -> None:
        os.fsync(fd)

    # -- what the recorder calls ---------------------------------------------------------------
    def write_all(self, fd: int, data: bytes) -> None:
        view = memoryview(data)
        while view:
            written = self._write(fd, view)
            view = view[written:]

    def write_file_atomic(self, path: Path, data: bytes) -> None:
        """`path` appears complete or not at all (a crash leaves at most a dot-named temp)."""
        tmp = path.with_name(f".{path.name}.tmp")
        fd = self._open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
        try:
            self.write_all(fd, data)
            if self.durable:
                self._fsync(fd)
        except BaseException:
            os.close(fd)
            _unlink_quietly(tmp)
            raise
        os.close(fd)
        try:
            os.replace(tmp, path)
        except BaseException:
            _unlink_quietly(tmp)
            raise

    def open_append(self, path: Path) -> int:
        """A new append-only file (it must not exist)."""
        return self._open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_EXCL)

    def open_existing_append(self, path: Path) -> int:
        """An existing file, for appending (repair)."""
        return self._open(path, os.O_WRONLY | os.O_APPEND)

    def fsync(self, fd: int) -> None:
        if self.durable:
            self._fsync(fd)

    def fsync_dir(self, path: Path) -> None:
        if not self.durable:
            return
        fd = os.open(path, os.O_RDONLY | _O_CLOEXEC)
        try:
            self._fsync(fd)
        finally:
            os.close(fd)

    def close(self, fd: int) -> None:
        os.close(fd)

    def free_bytes(self, path: Path) -> int:
        stats = os.statvfs(path)
        return stats.f_bavail * stats.f_frsize


def _unlink_quietly(path: Path) -> None:
    with contextlib.suppress(OSError):
        os.unlink(path)
