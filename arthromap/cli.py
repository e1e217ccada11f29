"""The `arthromap` command: one parser, with subcommands contributed by the packages.

Each package that owns a command has a `cli` module with `register(subparsers)`. Those modules
import only argparse at module level; the work (and heavy imports such as torch or open3d) is
imported by the handler when the subcommand runs, so `arthromap --help` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from typing import Any

from arthromap import __version__

# Packages that add subcommands, in the order `--help` lists them.
COMMAND_MODULES: tuple[str, ...] = (
    "hw.ndi.cli",
    "hw.endoscope.cli",
    "sync.cli",
    "capture.record_cli",
    "capture.export_cli",
    "capture.cli",
    "inference.train.cli",
    "inference.evaluate.cli",
    "inference.export.cli",
    "inference.fusion.cli",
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
