"""`arthromap camera ...`: list V4L2 devices, save a preview snapshot of a stereo source.

Only argparse is imported here; the handlers import the drivers (and OpenCV, Open3D for the
simulator) when the command runs.
"""

from __future__ import annotations

import argparse
import sys

from arthromap.cli import number


def register(subparsers: argparse._SubParsersAction) -> None:
    camera = subparsers.add_parser(
        "camera", help="stereo endoscope: list V4L2 devices, preview a source"
    )
    commands = camera.add_subparsers(dest="camera_command", metavar="CAMERA_COMMAND")

    listing = commands.add_parser("list", help="V4L2 capture devices with their formats")
    listing.add_argument(
        "--pattern", default="/dev/video*", help="device paths to look at (default: %(default)s)"
    )
    listing.set_defaults(handler=_list)

    preview = commands.add_parser(
        "preview", help="save a side-by-side snapshot with sequence and timestamps"
    )
    source = preview.add_mutually_exclusive_group(required=True)
    source.add_argument("--sim", action="store_true", help="the simulated endoscope")
    source.add_argument(
        "--device",
        action="append",
        metavar="PATH",
        help="a V4L2 device; give it twice for separate left and right eyes",
    )
    preview.add_argument(
        "--look", choices=("printed", "cadaver"), default="printed", help="simulated phantom look"
    )
    preview.add_argument("--seed", type=int, default=0, help="simulator seed (default: 0)")
    preview.add_argument(
        "--format", choices=("MJPG", "YUYV"), default="MJPG", help="V4L2 pixel format"
    )
    preview.add_argument(
        "--size", type=_size, default=None, metavar="WxH",
        help="V4L2 frame size (default: 384x384 per eye device, 768x384 for one stereo device)",
    )  # fmt: skip
    preview.add_argument("--fps", type=number(float, above=0), default=25.0,
                         help="V4L2 frame rate")  # fmt: skip
    preview.add_argument(
        "--layout", choices=("side-by-side", "top-bottom"), default="side-by-side",
        help="how one stereo device packs the eyes",
    )  # fmt: skip
    preview.add_argument(
        "--skip", type=number(int, least=0), default=0,
        help="frames to discard first (exposure settling)",
    )  # fmt: skip
    preview.add_argument("--timeout", type=number(float, above=0), default=5.0,
                         help="seconds to wait per frame")  # fmt: skip
    preview.add_argument("--out", required=True, metavar="PNG", help="where to write the image")
    preview.add_argument("--force", action="store_true", help="replace --out if it exists")
    preview.set_defaults(handler=_preview)
    camera.set_defaults(handler=lambda args: _help(camera))


def _help(parser: argparse.ArgumentParser) -> int:
    parser.print_help(sys.stderr)
    return 2


def _list(args: argparse.Namespace) -> int:
    from hw.endoscope.v4l2 import list_devices

    devices = list_devices(pattern=args.pattern)
    if not devices:
        print(f"no V4L2 devices found matching {args.pattern}")
        return 0
    for info in devices:
        kind = "capture" if info.capture else "no capture (metadata node?)"
        print(f"{info.path}: {info.card} [{info.driver}, {info.bus_info}] {kind}")
        for code, sizes in info.formats.items():
            shown = ", ".join(
                f"{w}x{h}" + (f"@{'/'.join(f'{r:g}' for r in rates)}" if rates else "")
                for w, h, rates in sizes
            )
            print(f"    {code}: {shown or 'no sizes listed'}")
    return 0


def _size(text: str) -> tuple[int, int]:
    """``--size WxH``: two positive integers."""
    try:
        width, height = (int(part) for part in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: must be WxH, e.g. 768x384") from None
    if width <= 0 or height <= 0:
        raise argparse.ArgumentTypeError(f"{text!r}: width and height must be > 0")
    return width, height


def _preview(args: argparse.Namespace) -> int:
    from hw.endoscope.errors import EndoscopeError
    from hw.endoscope.preview import check_preview_path, save_preview

    try:
        check_preview_path(args.out, args.force)  # before any device is opened
        if args.sim:
            from hw.endoscope.sim import SimulatedEndoscope

            source = SimulatedEndoscope.from_phantom(
                args.look, seed=args.seed, realtime=False, n_frames=args.skip + 1
            )
        else:
            from hw.endoscope.v4l2 import CaptureFormat, V4L2StereoSource

            if len(args.device) > 2:
                print(f"arthromap camera preview: at most two --device, got "
                      f"{len(args.device)}", file=sys.stderr)  # fmt: skip
                return 2
            single = len(args.device) == 1
            default = (768, 384) if single and args.layout == "side-by-side" else (384, 384)
            if single and args.layout == "top-bottom":
                default = (384, 768)
            width, height = args.size or default
            fmt = CaptureFormat(args.format, width, height, args.fps)
            right = None if single else args.device[1]
            source = V4L2StereoSource(args.device[0], right, fmt=fmt, layout=args.layout)
        with source:
            for _ in range(args.skip):
                source.read(args.timeout)
            frame = source.read(args.timeout)
        save_preview(frame, args.out, args.force)
    except EndoscopeError as exc:
        print(f"arthromap camera preview: {exc}", file=sys.stderr)
        return 1
    print(
        f"wrote {args.out}: sequence {frame.sequence}, t_ns {frame.t_ns}, "
        f"t_device_ns {frame.t_device_ns}"
    )
    return 0
