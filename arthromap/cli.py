"""The `arthromap` command: one parser, with subcommands contributed by the packages.

Each package that owns a command has a `cli` module with `register(subparsers)`. Those modules
import only argparse at module level; the work (and heavy imports such as torch or open3d) is
imported by the handler when the subcommand runs, so `arthromap --help` stays fast.

The edge (`docs/conventions.md`, Errors and Configuration and safety): `number` makes argparse
types that refuse a value out of range before any device or file is touched; `main` turns an
error of one of the packages' hierarchies (`ERROR_ROOTS`), OpenCV's or the system's that a
handler let through into one line on stderr and exit status 1, and exits quietly when the
reader of its output has gone away.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import math
import os
import signal
import sys
from collections.abc import Callable, Sequence
from typing import Any

from arthromap import __version__

# Packages that add subcommands, in the order `--help` lists them.
COMMAND_MODULES: tuple[str, ...] = (
    "hw.ndi.cli",
    "hw.endoscope.cli",
    "sync.cli",
    "capture.offset_cli",
    "capture.record_cli",
    "capture.export_cli",
    "capture.calibrate_cli",
    "inference.train.cli",
    "inference.evaluate.cli",
    "inference.export.cli",
    "inference.fusion.cli",
    "inference.live.cli",
)

# The root of each package's errors (module, class): `main` reports them in one line. Looked up
# in `sys.modules` only: an error of a module that was never imported cannot have been raised.
ERROR_ROOTS: tuple[tuple[str, str], ...] = (
    ("hw.ndi.errors", "NdiError"),
    ("hw.igtl.errors", "IgtlError"),
    ("hw.endoscope.errors", "EndoscopeError"),
    ("hw.sim.errors", "SimError"),
    ("sync.errors", "SyncError"),
    ("capture.errors", "CaptureError"),
    ("inference.errors", "InferenceError"),
    ("cv2", "error"),
)


def command_group(subparsers: argparse._SubParsersAction, name: str, help: str) -> Any:
    """The subparsers of command group `name` (``arthromap sim ...``), created on first use, so
    that several packages can add commands to one group."""
    existing = subparsers.choices.get(name)
    if existing is not None:
        return existing.get_default("group_subparsers")
    group = subparsers.add_parser(name, help=help, description=help)
    group_subparsers = group.add_subparsers(dest=f"{name}_command", metavar="COMMAND")
    group.set_defaults(group_subparsers=group_subparsers, group_parser=group, handler=None)
    return group_subparsers


def number(
    kind: Callable[[str], float], *, above: float | None = None, least: float | None = None,
    most: float | None = None,
) -> Callable[[str], Any]:  # fmt: skip
    """An argparse type: `kind` (int or float) of the text, finite, ``> above``, ``>= least``
    and ``<= most`` (the bounds given); otherwise argparse's usage error, which names the
    option, and this message, which names the value and what is allowed."""
    bounds = [f"{sign} {limit:g}" for sign, limit in ((">", above), (">=", least), ("<=", most))
              if limit is not None]  # fmt: skip
    wanted = " ".join(["an integer" if kind is int else "a number", " and ".join(bounds)])

    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: must be {wanted.strip()}") from None
        if not math.isfinite(value) or any((
            above is not None and value <= above, least is not None and value < least,
            most is not None and value > most,
        )):  # fmt: skip
            raise argparse.ArgumentTypeError(f"{text!r}: must be {wanted.strip()}")
        return value

    return parse


def _known_error(error: BaseException) -> bool:
    """Whether `error` belongs to one of `ERROR_ROOTS` (or is the system's: `OSError`)."""
    for module, name in ERROR_ROOTS:
        loaded = sys.modules.get(module)
        if loaded is not None and isinstance(error, getattr(loaded, name)):
            return True
    return isinstance(error, OSError)


def _quiet_streams() -> None:
    """Point stdout and stderr at /dev/null, so that the interpreter's last flush of a pipe
    nobody reads any more does not raise again on the way out."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):
            os.dup2(devnull, stream.fileno())
    os.close(devnull)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="arthromap",
        description="Arthroscopy rig: tracker and endoscope drivers, simulators, sync, "
        "calibration, capture, training and live 3D semantic mapping.",
    )
    parser.add_argument("--version", action="version", version=f"arthromap {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    handler = getattr(args, "handler", None)
    if handler is None:
        getattr(args, "group_parser", parser).print_help(sys.stderr)
        return 2
    try:
        return int(handler(args) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `| head`, or a parent that was killed: nobody reads us any more
        _quiet_streams()
        return 128 + signal.SIGPIPE
    except Exception as error:
        if not _known_error(error):
            raise  # a bug: its traceback is what a developer needs
        print(f"error: {' '.join(str(error).split())}", file=sys.stderr)
        return 1
