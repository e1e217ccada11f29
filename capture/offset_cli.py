"""`arthromap sync offset`: the camera↔tracker offset from images and tracker poses, added to
the `sync` command group (`arthromap.cli.command_group`) by capture, as reading a recorded
session is capture's (`capture.session_offset`); ``--sim`` records the simulated rig through
`sync.sim_runs`. Only argparse and the command edge (`arthromap.cli`) are imported here; the
handler imports the work."""

from __future__ import annotations

import argparse

from arthromap.cli import command_group


def register(subparsers: argparse._SubParsersAction) -> None:
    commands = command_group(subparsers, "sync", "timestamp synchronisation checks")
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


def _offset(args: argparse.Namespace) -> int:
    import json
    import sys

    from capture.session_errors import SessionFormatError
    from sync.temporal import TemporalError

    try:
        if args.sim:
            from sync.sim_runs import offset_sim

            result = offset_sim(args.seconds, args.offset_ms, seed=args.seed, plot=args.plot)
        else:
            from capture.session_offset import offset_session

            result = offset_session(args.session, plot=args.plot)
    except (SessionFormatError, TemporalError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    print(json.dumps(result))
    return 0
