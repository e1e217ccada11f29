"""`arthromap sync check`: the synchroniser on the simulated rig. Only argparse and the command
edge (`arthromap.cli`) are imported here; the handler imports the work: the simulated rig from
`sync.sim_runs` (the one module of `sync` that drives devices), the maths from the rest.
(`arthromap sync offset`, which reads recorded sessions, is capture's: `capture.offset_cli`
adds it to this command group.)"""

from __future__ import annotations

import argparse

from arthromap.cli import command_group


def register(subparsers: argparse._SubParsersAction) -> None:
    commands = command_group(subparsers, "sync", "timestamp synchronisation checks")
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


def _check(args: argparse.Namespace) -> int:
    import json

    from sync.sim_runs import check_sim

    print(json.dumps(check_sim(args.seconds, offset_ms=args.offset_ms, plot=args.plot)))
    return 0
