"""The output folders of ``arthromap calibrate``: written atomically, replaced only with
``--force`` and then only what the command itself wrote (what the calibration files hold is
defined in `capture.calib_files`).

Everything a command writes goes to a temporary folder beside the output, moved into place only
when it is complete: a failed run leaves nothing half-written. The output folder is checked
before the work starts (`check_output_dir`): it must be new or empty; with ``--force`` an
existing folder is taken, and only the entries the command writes (`Output`, by name, and by a
mark of its content where another command writes a file of the same name) are replaced; what
else it holds is kept, and an input is never replaced, nor a file by a folder.
"""

from __future__ import annotations

import contextlib
import fnmatch
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

from capture.errors import CalibrationError


@dataclass(frozen=True)
class Output:
    """A file (or, with `holds`, a folder) that a command writes into its output folder.
    `mark`: text that every such file of the command contains in its first 4 KiB, telling it from
    a file of the same name that another command wrote (None: the name says it); `holds`: the
    name patterns of what such a folder contains."""

    name: str
    mark: str | None = None
    holds: tuple[str, ...] = ()

    def written_by_us(self, path: Path) -> bool:
        """Whether the entry `path` (named `name`) is an earlier output of the command."""
        if self.holds:
            return path.is_dir() and not path.is_symlink() and all(
                child.is_file() and any(fnmatch.fnmatch(child.name, p) for p in self.holds)
                for child in path.iterdir()
            )  # fmt: skip
        if not path.is_file() or path.is_symlink():
            return False
        if self.mark is None:
            return True
        with path.open("rb") as handle:
            return self.mark.encode() in handle.read(4096)


def is_within(path: Path, folder: Path) -> bool:
    """Whether `path` is `folder` or lies inside it (symbolic links resolved)."""
    return Path(path).resolve().is_relative_to(Path(folder).resolve())


def check_output_dir(
    out: Path, force: bool, outputs: Sequence[Output], inputs: Iterable[Path | None] = ()
) -> None:
    """Raise a `CalibrationError` unless `outputs` may be written into the folder `out`: it is
    new or empty; or `force` is given and each of `outputs` it already holds is an earlier
    output of the command and neither is nor holds one of `inputs` (None entries are
    ignored). Reads only: call it before the work, and again when writing."""
    out = Path(out)
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise CalibrationError(f"--out {out}: exists and is not a folder (--force never "
                               "replaces a file with a folder)")  # fmt: skip
    if not out.exists() or not any(out.iterdir()):
        return
    if not force:
        raise CalibrationError(f"--out {out}: already exists and is not empty (use --force "
                               "to replace the files this command writes there)")  # fmt: skip
    given = [Path(p) for p in inputs if p is not None]
    for output in outputs:
        path = out / output.name
        if not (path.exists() or path.is_symlink()):
            continue
        for source in given:
            if is_within(source, path):
                raise CalibrationError(f"{path}: is (or holds) the input {source}; --force "
                                       "never replaces an input")  # fmt: skip
        if not output.written_by_us(path):
            raise CalibrationError(f"{path}: not written by this command; --force replaces "
                                   "only its own earlier outputs (move it away first)")  # fmt: skip


@contextlib.contextmanager
def atomic_output_dir(
    out: Path, force: bool, outputs: Sequence[Output], inputs: Iterable[Path | None] = (),
) -> Iterator[Path]:  # fmt: skip
    """Yield a temporary folder beside `out` for the command to write `outputs` into; when the
    block succeeds, it becomes `out` (when `out` is new) or its entries replace theirs in `out`
    (`force`: `check_output_dir`, checked again here). A failed block leaves `out` as it was."""
    out = Path(out)
    inputs = list(inputs)
    check_output_dir(out, force, outputs, inputs)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        yield tmp
        if not out.exists():
            tmp.rename(out)
            return
        check_output_dir(out, force, outputs, inputs)
        for output in outputs:
            entry, target = tmp / output.name, out / output.name
            if not entry.exists():
                continue
            if output.holds and target.exists():  # an earlier output folder: removed with tmp
                target.rename(tmp / f".old.{output.name}")
            os.replace(entry, target)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
