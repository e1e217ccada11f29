"""`arthromap dataset export-bag`: a recorded session as a ROS 2 bag (capture.export_bag).

Only argparse at module level: the handler imports the work when it runs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    from arthromap.cli import command_group
    from capture.record_cli import add_allow_interrupted

    dataset = command_group(subparsers, "dataset", "check, summarise, repair recorded sessions")
    bag = dataset.add_parser(
        "export-bag", help="the session as a ROS 2 bag (images, camera infos, poses in metres)",
        description="Write a new ROS 2 bag folder: stereo images, CameraInfo, the camera pose "
        "and the raw tracker samples (metres, host-clock stamps). Never overwrites.",
    )  # fmt: skip
    bag.add_argument("session", type=Path)
    bag.add_argument("--out", type=Path, required=True, help="new bag folder")
    bag.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap",
                     help="rosbag2 storage plugin (mcap)")  # fmt: skip
    add_allow_interrupted(bag)
    bag.set_defaults(handler=_export_bag)


def _export_bag(args: argparse.Namespace) -> int:
    from capture.export_bag import export_ros2_bag
    from capture.session_errors import SessionError

    try:
        summary = export_ros2_bag(args.session, args.out, args.storage,
                                  allow_interrupted=args.allow_interrupted)  # fmt: skip
        print(summary.summary())
    except SessionError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0
