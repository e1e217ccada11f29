"""`arthromap tracker` (stream from an NDI tracker, optionally over OpenIGTLink) and
`arthromap sim tracker` (serve a simulated Aurora on a pseudo-terminal). Only argparse is
imported here; the handlers import the driver, the simulator and the OpenIGTLink server
(`hw.igtl`, pyigtl) when they run."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from arthromap.cli import command_group, number

# The simulated Aurora's tools: a real one takes at most 8 sensors (4 sensor interface units of
# 2 ports), and `hw.ndi.sim_model.default_tools` sets them 40 mm apart from x = -60 mm, so that
# the 9th would start outside the field volume (x > 250 mm).
SIM_TOOLS = number(int, least=1, most=8)


def register(subparsers: argparse._SubParsersAction) -> None:
    tracker = subparsers.add_parser(
        "tracker",
        help="connect to an NDI Aurora, list its tools and stream their poses",
        description="Connect to an NDI Aurora (real, or simulated with --sim), list the tools "
        "(handle, type, serial) and stream samples until --seconds pass or Ctrl-C; print the "
        "rate and the error counts on exit; with --igtl, serve the poses over OpenIGTLink while "
        "tracking.",
    )
    source = tracker.add_mutually_exclusive_group(required=True)
    source.add_argument("--port", help="serial device or pyserial URL, e.g. /dev/ttyUSB0")
    source.add_argument("--sim", action="store_true", help="start a simulated Aurora and use it")
    tracker.add_argument("--baud", type=int, default=115200, help="session baud rate (115200)")
    tracker.add_argument("--mode", choices=("bx", "tx"), default="bx", help="poll BX or TX")
    tracker.add_argument("--seconds", type=number(float, above=0),
                         help="stop after this long (default: Ctrl-C)")  # fmt: skip
    tracker.add_argument("--csv", type=Path, help="write every sample to this new CSV file")
    tracker.add_argument("--force", action="store_true", help="replace the --csv file if it exists")
    tracker.add_argument(
        "--rom",
        type=Path,
        action="append",
        default=[],
        help="tool definition for a tool without SROM (repeat, in port order)",
    )
    tracker.add_argument("--quiet", action="store_true", help="print no samples, only the summary")
    tracker.add_argument(
        "--print-every",
        type=number(float, least=0),
        default=0.0,
        metavar="SECONDS",
        help="print at most one sample line per tool this often",
    )
    tracker.add_argument("--igtl", metavar="[HOST:]PORT", default=None,
                         help="serve the poses over OpenIGTLink (3D Slicer's OpenIGTLinkIF, "
                         "PLUS): TRANSFORM Tool<handle> per tool, on 127.0.0.1 unless HOST is "
                         "given (Slicer's default port: 18944)")  # fmt: skip
    tracker.add_argument("--tools", type=SIM_TOOLS, default=4,
                         help="with --sim: number of tools, 1 to 8 (4)")  # fmt: skip
    tracker.add_argument("--faults", default="", help="with --sim: e.g. crc=0.01,split=0.1")
    tracker.set_defaults(handler=_run_tracker)

    sim = command_group(subparsers, "sim", "simulated devices that speak the real protocols")
    sim_tracker = sim.add_parser(
        "tracker",
        help="serve a simulated NDI Aurora on a pseudo-terminal",
        description="Serve a simulated NDI Aurora (Combined API, byte-exact) on a pseudo-"
        "terminal. The first line of stdout is the serial device path to open; runs until "
        "interrupted.",
    )
    sim_tracker.add_argument("--tools", type=SIM_TOOLS, default=4,
                             help="number of tools, 1 to 8 (4)")  # fmt: skip
    sim_tracker.add_argument(
        "--faults",
        default="",
        help="fault probabilities per data reply, e.g. crc=0.01,stall=0.001 "
        "(kinds: crc drop split concat stall error; stall_s, error_code)",
    )
    sim_tracker.add_argument("--seed", type=int, default=0)
    sim_tracker.add_argument("--noise-mm", type=number(float, least=0), default=0.5,
                             help="position noise, RMS")  # fmt: skip
    sim_tracker.add_argument("--noise-deg", type=number(float, least=0), default=0.3,
                             help="rotation noise, RMS")  # fmt: skip
    sim_tracker.add_argument("--pinit-s", type=number(float, least=0), default=0.0,
                             help="time PINIT takes")  # fmt: skip
    sim_tracker.set_defaults(handler=_run_sim_tracker)


def _run_sim_tracker(args: argparse.Namespace) -> int:
    from hw.ndi.console import serve_simulator

    return serve_simulator(args)


def _run_tracker(args: argparse.Namespace) -> int:
    from hw.ndi.console import stream_tracker

    if args.csv is not None:  # before the tracker is touched
        why = ("is a folder" if args.csv.is_dir()
               else "exists (use --force to replace it)" if args.csv.exists() and not args.force
               else f"folder {args.csv.parent} does not exist" if not args.csv.parent.is_dir()
               else None)  # fmt: skip
        if why is not None:
            print(f"error: --csv {args.csv}: {why}", file=sys.stderr)
            return 2
    return stream_tracker(args)
