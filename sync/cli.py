"""`arthromap sync ...`: synchronisation checks. Imports only argparse here; the work is
imported by the handlers."""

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
    check.set_defaults(handler=_check)
    sync.set_defaults(handler=lambda args: _help(sync))


def _help(parser: argparse.ArgumentParser) -> int:
    parser.print_help()
    return 2


def _check(args: argparse.Namespace) -> int:
    import json

    from sync.check import check_sim

    print(json.dumps(check_sim(args.seconds, offset_ms=args.offset_ms)))
    return 0
