"""`arthromap calibrate stereo|handeye|board`. Only argparse is imported here; the handlers
import OpenCV and the calibration code when they run. ``calibrate stereo`` also captures live
(``--device`` V4L2, ``--sim-live``: `capture.calibration.live`); hand-eye reads folders."""

from __future__ import annotations

import argparse
from pathlib import Path

from arthromap.cli import command_group, number


def register(subparsers: argparse._SubParsersAction) -> None:
    calibrate = command_group(
        subparsers, "calibrate", "calibrate the rig: stereo, hand-eye, printable boards"
    )

    stereo = calibrate.add_parser(
        "stereo",
        help="stereo intrinsics/extrinsics and rectification to 256x256",
        description="Calibrate each eye, then the pair (intrinsics fixed), rectify to the "
        "training size, and write stereo.yaml (OpenCV: M1 D1 M2 D2 R T E F R1 R2 P1 P2 Q), "
        "left.yaml/right.yaml (ROS camera_info), views.csv, report.png and summary.txt.",
    )
    source = stereo.add_mutually_exclusive_group(required=True)
    source.add_argument("--sim", action="store_true", help="render views of the simulated rig")
    source.add_argument(
        "--images", type=Path, metavar="DIR", help="folder of left*.png|jpg / right*.png|jpg pairs"
    )
    source.add_argument(
        "--device",
        action="append",
        metavar="PATH",
        help="capture live from a V4L2 stereo device; give it twice for the left and right eye",
    )
    source.add_argument(
        "--sim-live",
        action="store_true",
        help="capture live from the simulated rig sweeping in front of the board",
    )
    _common(stereo, "stereo")
    live = stereo.add_argument_group(
        "live capture (--device, --sim-live)",
        "A candidate frame every --interval s goes through the detector (blurred, partial and "
        "duplicate views are rejected, with the reason); capture stops at --views accepted "
        "pairs or after --timeout s, saves them in OUT/views/ (left_NNN.png, right_NNN.png: "
        "rerun with --images OUT/views) and calibrates as --images does.",
    )
    live.add_argument(
        "--interval",
        type=number(float, least=0),
        default=0.5,
        metavar="S",
        help="seconds between candidates (0.5)",
    )
    live.add_argument(
        "--timeout",
        type=number(float, above=0),
        default=180.0,
        metavar="S",
        help="give up after (180 s)",
    )
    live.add_argument(
        "--format", choices=("MJPG", "YUYV"), default="MJPG", help="V4L2 pixel format (MJPG)"
    )
    live.add_argument(
        "--size",
        type=_size,
        metavar="WxH",
        help="V4L2 frame size (default: 384x384 per eye device, 768x384 for one stereo device)",
    )
    live.add_argument("--fps", type=number(float, above=0), default=25.0,
                      help="camera frame rate (25)")  # fmt: skip
    live.add_argument(
        "--layout",
        choices=("side-by-side", "top-bottom"),
        default="side-by-side",
        help="how one stereo device packs the eyes (side-by-side)",
    )
    stereo.add_argument(
        "--model",
        choices=("pinhole", "rational", "fisheye"),
        default="pinhole",
        help="lens model: 5 or 8 coefficients, or cv2.fisheye (pinhole)",
    )
    stereo.add_argument("--rect-size", type=number(int, least=16), default=256,
                        help="rectified size (256)")  # fmt: skip
    stereo.add_argument(
        "--alpha",
        type=number(float, least=0, most=1),
        default=0.0,
        help="rectification: 0 valid pixels only .. 1 all pixels (0)",
    )
    stereo.add_argument(
        "--max-view-error",
        type=number(float, above=0),
        metavar="PX",
        help="drop views above this RMS (default: 3x the median)",
    )
    stereo.add_argument(
        "--heldout",
        type=number(int, least=0),
        default=8,
        help="with --sim: extra views to check rectification on (8)",
    )
    stereo.add_argument(
        "--save-views",
        type=Path,
        metavar="DIR",
        help="with --sim: also write the views, frames.csv and tracker.csv",
    )
    stereo.set_defaults(handler=_run_stereo)

    handeye = calibrate.add_parser(
        "handeye",
        help="T_sensor_cam from board views and tracker poses",
        description="Hand-eye: the EM sensor to camera transform T_sensor_cam from views of a "
        "still board and the tracker's poses at the frame times (cv2.calibrateHandEye, then "
        "refined on the reprojection error); writes handeye.yaml and summary.txt.",
    )
    source = handeye.add_mutually_exclusive_group(required=True)
    source.add_argument("--sim", action="store_true", help="simulated board views and tracker")
    source.add_argument(
        "--images",
        type=Path,
        metavar="DIR",
        help="folder of pairs with frames.csv (name,t_ns or index,t_ns)",
    )
    _common(handeye, "hand-eye")
    handeye.add_argument(
        "--tracker", type=Path, metavar="CSV", help="tracker log (arthromap tracker --csv)"
    )
    handeye.add_argument("--handle", help="the sensor's port handle in the log, e.g. 0A")
    handeye.add_argument(
        "--stereo", type=Path, metavar="YAML", help="stereo.yaml from calibrate stereo (intrinsics)"
    )
    handeye.add_argument(
        "--method", default="park", choices=("tsai", "park", "horaud", "andreff", "daniilidis")
    )
    handeye.add_argument(
        "--offset-ms",
        type=number(float),
        default=0.0,
        help="added to frame times before looking up the tracker (0)",
    )
    handeye.set_defaults(handler=_run_handeye)

    board = calibrate.add_parser(
        "board",
        help="write a printable board at true scale",
        description="Render the board of a config as a PNG or PDF at true scale for --dpi, with a "
        "10 mm ruler to check the print (print at 100%, no fit-to-page).",
    )
    board.add_argument(
        "--board",
        type=Path,
        metavar="CONFIG",
        help="board config (.toml; default: the simulated 9x6 checkerboard)",
    )
    board.add_argument("--out", type=Path, required=True, metavar="PNG|PDF")
    board.add_argument("--force", action="store_true", help="replace an existing --out file")
    board.add_argument("--dpi", type=number(float, above=0, most=4800), default=600.0,
                       help="printer resolution (600; at most 4800)")  # fmt: skip
    board.set_defaults(handler=_run_board)


def _common(parser: argparse.ArgumentParser, what: str) -> None:
    parser.add_argument(
        "--board",
        type=Path,
        metavar="CONFIG",
        help="board config (.toml/.yaml); --sim defaults to a 9x6 checkerboard",
    )
    parser.add_argument(
        "--out",
        type=Path,
        required=True,
        metavar="DIR",
        help=f"folder for the {what} files (must be new or empty)",
    )
    parser.add_argument(
        "--force",
        action="store_true",
        help="write into an existing --out, replacing only this command's earlier outputs",
    )
    parser.add_argument(
        "--views",
        type=number(int, least=1),
        default=30,
        help="views to render (--sim) or to capture (30)",
    )
    parser.add_argument("--seed", type=int, default=0, help="simulator seed (0)")


def _size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(part) for part in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be WxH, e.g. 768x384, got {text!r}") from None
    if width <= 0 or height <= 0:
        raise argparse.ArgumentTypeError(f"{text!r}: width and height must be > 0")
    return width, height


def _run_stereo(args: argparse.Namespace) -> int:
    from capture.calibration.commands import run_stereo

    return run_stereo(args)


def _run_handeye(args: argparse.Namespace) -> int:
    from capture.calibration.commands import run_handeye

    return run_handeye(args)


def _run_board(args: argparse.Namespace) -> int:
    from capture.calibration.commands import run_board

    return run_board(args)
