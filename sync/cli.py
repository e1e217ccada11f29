"""`arthromap sync ...`: synchronisation checks. Imports only argparse here; the work is
imported by the handlers: the simulated rig from `sync.sim_runs` (the one module of `sync` that
drives devices), a recorded session from `sync.sessions` (files), the maths from the rest."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    sync = subparsers.add_parser(
        "sync", help="timestamp synchronisation checks", description="timestamp synchronisation"
    )
    commands = sync.add_subparsers(dest="sync_command", metavar="COMMAND")
    check = commands.add_parser(
        "check",
        help="run the simulated rig through the drivers and the synchroniser; print figures",
        description="Runs the simulated rig (camera and tracker off one ground truth) through "
        "the real tracker driver and the synchroniser, and prints JSON figures against truth.",
    )
    check.add_argument("--sim", action="store_true", required=True, help="use the simulated rig")
    check.add_argument("--seconds", type=float, default=5.0, help="run length (default 5)")
    check.add_argument(
        "--offset-ms",
        type=float,
        default=None,
        help="camera↔tracker offset (default: from the rig's true latencies)",
    )
    check.add_argument(
        "--plot",
        metavar="PNG",
        default=None,
        help="write the diagnostics plot (timestamp residuals, offset search)",
    )
    check.set_defaults(handler=_check)
    offset = commands.add_parser(
        "offset",
        help="estimate the camera↔tracker time offset from images and tracker poses",
        description="Estimates the camera↔tracker offset (the Synchronizer's offset_ns) from a "
        "recording where the camera moves: image flow of the left frames against the sensor's "
        "body velocity. SESSION is a recorded session folder (frames.csv, left/, tracker.csv); "
        "--sim records the simulated rig (rendered images, the real tracker driver) with a "
        "known offset and prints the error against it.",
    )
    source = offset.add_mutually_exclusive_group(required=True)
    source.add_argument("session", nargs="?", metavar="SESSION", help="a recorded session")
    source.add_argument("--sim", action="store_true", help="record the simulated rig")
    offset.add_argument(
        "--seconds",
        type=float,
        default=10.0,
        help="--sim: camera time recorded (default 10; rendering is slower)",
    )
    offset.add_argument(
        "--offset-ms",
        type=float,
        default=40.0,
        help="--sim: tracker latency minus camera latency (default 40)",
    )
    offset.add_argument("--seed", type=int, default=0, help="--sim: scene and noise seed")
    offset.add_argument(
        "--plot",
        metavar="PNG",
        default=None,
        help="write the diagnostics plot (residuals, offset search)",
    )
    offset.set_defaults(handler=_offset)
    sync.set_defaults(handler=lambda args: _help(sync))


def _help(parser: argparse.ArgumentParser) -> int:
    parser.print_help()
    return 2


def _check(args: argparse.Namespace) -> int:
    import json

    from sync.sim_runs import check_sim

    print(json.dumps(check_sim(args.seconds, offset_ms=args.offset_ms, plot=args.plot)))
    return 0


def _offset(args: argparse.Namespace) -> int:
    import json
    import sys

    from sync.sessions import SessionReadError, offset_session
    from sync.temporal import TemporalError

    try:
        if args.sim:
            from sync.sim_runs import offset_sim

            result = offset_sim(args.seconds, args.offset_ms, seed=args.seed, plot=args.plot)
        else:
            result = offset_session(args.session, plot=args.plot)
    except (SessionReadError, TemporalError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    print(json.dumps(result))
    return 0
