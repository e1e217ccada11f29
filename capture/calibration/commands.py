"""What `arthromap calibrate stereo|handeye|board` do: inputs → calibration → files.

Each `run_*` takes the parsed arguments, prints a one-line summary on stdout and returns the
exit status; a `CalibrationError` becomes ``error: <what to fix>`` on stderr and status 1, with
nothing written (outputs go through `atomic_output_dir`). The outputs are checked before any
image is read or rendered and before any device is opened.
"""

from __future__ import annotations

import argparse
import csv
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from capture import layout
from capture.calib_files import (
    HANDEYE_YAML,
    STEREO_YAML,
    read_stereo_yaml,
    write_camera_infos,
    write_handeye_yaml,
    write_stereo_yaml,
)
from capture.calibration.detect import Detection, Detector
from capture.calibration.handeye import HandEyeResult, HandEyeView, calibrate_hand_eye
from capture.calibration.inputs import (
    FRAME_TIMES_CSV,
    ImagePair,
    StereoView,
    detect_pairs,
    read_image_pairs,
    read_tool_track,
    write_image_pairs,
)
from capture.calibration.live import LiveCapture, capture_views, live_source
from capture.calibration.outputs import Output, atomic_output_dir, check_output_dir, is_within
from capture.calibration.rectify import Rectification, Rectifier, rectify, vertical_misalignment
from capture.calibration.report import stereo_report
from capture.calibration.sim import SimSession, rotation_error_deg, simulate
from capture.calibration.stereo import StereoCalibration, calibrate_stereo, epipolar_error_px
from capture.calibration.targets import (
    EXAMPLE_DIR,
    BoardConfig,
    board_image,
    load_board,
    write_pdf,
    write_png_with_dpi,
)
from capture.errors import CalibrationError
from hw.endoscope.syscalls import Syscalls
from hw.ndi.replies import HandleStatus, PortStatus
from hw.ndi.sample import ToolSample
from hw.ndi.sample_csv import HEADER, format_row
from hw.sim.camera import StereoRig, arthroscope_rig

DEFAULT_BOARD = EXAMPLE_DIR / "checkerboard_9x6_1.5mm.toml"
# What each command writes into --out (the marks: `Output`; summary.txt is written by both).
STEREO_OUTPUTS = (
    Output(STEREO_YAML, mark="rect_width"),
    Output("left.yaml", mark="camera_name: arthroscope_left"),
    Output("right.yaml", mark="camera_name: arthroscope_right"),
    Output("views.csv", mark="view,used,"),
    Output("report.png"),
    Output("summary.txt", mark="stereo ("),
)
# views.csv: one row per pair; *_detector says which detector found that eye's board (sb,
# classic or charuco; empty where it was not found)
VIEWS_CSV_HEADER = ("view", "used", "left_rms_px", "right_rms_px", "left_detector",
                    "right_detector", "reason")  # fmt: skip
LIVE_VIEWS = Output("views", holds=("left*.png", "right*.png", FRAME_TIMES_CSV))
HANDEYE_OUTPUTS = (
    Output(HANDEYE_YAML, mark="T_world_board"),
    Output("summary.txt", mark="hand-eye ("),
)


def _fail(error: CalibrationError) -> int:
    print(f"error: {error}", file=sys.stderr)
    return 1


@dataclass
class StereoOutcome:
    calibration: StereoCalibration
    rectification: Rectification
    rectifier: Rectifier
    views: list[StereoView]
    epipolar_px: float
    vertical_px: np.ndarray
    vertical_on: str
    summary: str


def stereo_from_pairs(
    pairs: list[ImagePair],
    board: BoardConfig,
    model: str = "pinhole",
    heldout: list[ImagePair] | None = None,
    rect_size: tuple[int, int] = (256, 256),
    alpha: float = 0.0,
    max_view_error_px: float | None = None,
) -> StereoOutcome:
    """The whole stereo pipeline on images in memory (the CLI and the bench call this)."""
    detector = Detector(board)
    views, size = detect_pairs(pairs, detector)
    if not any(v.usable for v in views):
        reasons = sorted({v.reason or "" for v in views})[:3]
        raise CalibrationError(
            f"no board found in any of the {len(pairs)} pairs ({board.describe()}): check the "
            f"board config matches the printed board; rejections: {reasons}"
        )
    calibration = calibrate_stereo(views, board, size, model, max_view_error_px)
    rectification = rectify(calibration, rect_size, alpha)
    rectifier = Rectifier(calibration, rectification)
    check_views, on = views, "calibration views"
    if heldout:
        check_views, _ = detect_pairs(heldout, detector)
        on = "held-out views"
    vertical = vertical_misalignment(rectifier, check_views)
    epipolar = epipolar_error_px(calibration, views)
    used = len(calibration.views)
    by_name = {v.name: v for v in views}
    classic = sum(
        isinstance(d, Detection) and d.detector == "classic"
        for name in calibration.views
        for d in (by_name[name].left, by_name[name].right)
    )
    vrms = float(np.sqrt(np.mean(vertical**2))) if len(vertical) else float("nan")
    vmax = float(np.abs(vertical).max()) if len(vertical) else float("nan")
    summary = (
        f"stereo ({model}): {used}/{len(pairs)} views, RMS {calibration.rms_px:.3f} px, "
        f"epipolar {epipolar:.3f} px, baseline {calibration.baseline_mm:.3f} mm, rectified "
        f"{rect_size[0]}x{rect_size[1]} vertical {vrms:.3f} px RMS / {vmax:.2f} px max ({on})"
    )
    if classic:
        summary += (
            f"; {classic} of the {2 * used} eye views used were found by the classic detector "
            "(SB found no board)"
        )
    return StereoOutcome(
        calibration, rectification, rectifier, views, epipolar, vertical, on, summary
    )


def truth_summary(rig: StereoRig, calibration: StereoCalibration) -> str:
    errors = []
    for eye, K in ((rig.left, calibration.K1), (rig.right, calibration.K2)):
        got = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
        want = np.array([eye.fx, eye.fy, eye.cx, eye.cy])
        errors.append(np.abs(got / want - 1).max() * 100)
    baseline = abs(calibration.baseline_mm / rig.baseline_mm - 1) * 100
    return f"truth: intrinsics within {max(errors):.2f}%, baseline within {baseline:.2f}%"


def _write_views_csv(path: Path, outcome: StereoOutcome) -> None:
    errors = dict(zip(outcome.calibration.views, outcome.calibration.view_errors_px, strict=True))
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(VIEWS_CSV_HEADER)
        for view in outcome.views:
            found_by = [
                d.detector if isinstance(d, Detection) else "" for d in (view.left, view.right)
            ]
            if view.name in errors:
                e = errors[view.name]
                writer.writerow([view.name, 1, f"{e[0]:.4f}", f"{e[1]:.4f}", *found_by, ""])
            else:
                reason = outcome.calibration.dropped.get(view.name, view.reason or "")
                writer.writerow([view.name, 0, "", "", *found_by, reason])


def save_sim_folder(folder: Path, session: SimSession, handle: int = 0x0A) -> None:
    """Write a simulated session as an image folder (left_*.png, right_*.png, frames.csv) and a
    tracker log (tracker.csv, as `arthromap tracker --csv` writes it: one VALID sample of tool
    `handle` per pair), as a lab would bring them."""
    write_image_pairs(folder, session.pairs)
    port_status = int(PortStatus.OCCUPIED | PortStatus.INITIALISED | PortStatus.ENABLED)
    rows = [HEADER]
    for frame, (pair, T) in enumerate(zip(session.pairs, session.T_world_sensor, strict=True)):
        qx, qy, qz, qw = (float(v) for v in Rotation.from_matrix(T[:3, :3]).as_quat())
        tx, ty, tz = (float(v) for v in T[:3, 3])
        sample = ToolSample(handle=handle, t_ns=int(pair.t_ns), frame=frame,
                            status=HandleStatus.VALID, port_status=port_status, system_status=0,
                            rotation_xyzw=(qx, qy, qz, qw), translation_mm=(tx, ty, tz),
                            error_mm=0.1)  # fmt: skip
        rows.append(format_row(sample))
    (folder / layout.TRACKER_CSV).write_text("".join(rows))


def _check_save_views(args: argparse.Namespace) -> None:
    """``--save-views``: only with ``--sim``, a new or empty folder apart from ``--out``."""
    if args.save_views is None:
        return
    folder, out = Path(args.save_views), Path(args.out)
    if not args.sim:
        raise CalibrationError(f"--save-views {folder}: only with --sim (the rendered views)")
    if is_within(out, folder) or is_within(folder, out):
        raise CalibrationError(f"--save-views {folder}: must be a folder apart from --out {out}")
    if folder.is_symlink() or (folder.exists() and (not folder.is_dir() or any(folder.iterdir()))):
        raise CalibrationError(f"--save-views {folder}: must be a new or empty folder")


def run_stereo(args: argparse.Namespace, syscalls: Syscalls | None = None) -> int:
    """`syscalls`: the kernel that ``--device`` goes through (tests pass a `FakeV4L2`)."""
    live_capture = bool(args.device) or args.sim_live
    outputs = STEREO_OUTPUTS + ((LIVE_VIEWS,) if live_capture else ())
    inputs = (args.images, args.board)
    try:
        check_output_dir(Path(args.out), args.force, outputs, inputs)  # before any work
        _check_save_views(args)
        board = load_board(args.board or DEFAULT_BOARD)
        session: SimSession | None = None
        live: LiveCapture | None = None
        rig = None
        if args.sim:
            session = simulate(board, args.views, args.heldout, args.seed)
            pairs, heldout, rig = session.pairs, session.heldout, session.rig
        elif args.images is not None:
            if args.board is None:
                raise CalibrationError("--images needs --board CONFIG (the printed board)")
            pairs, heldout = read_image_pairs(args.images), None
        else:
            if args.device and args.board is None:
                raise CalibrationError("--device needs --board CONFIG (the printed board)")
            rig = arthroscope_rig() if args.sim_live else None
            source = live_source(args, board, syscalls, rig)
            live = capture_views(source, Detector(board), args.views, args.interval, args.timeout)
            if live.timed_out:
                print(
                    f"warning: stopped after {live.elapsed_s:.0f} s with {len(live.pairs)} of "
                    f"the {args.views} views asked for; calibrating on those",
                    file=sys.stderr,
                )
            pairs, heldout = live.pairs, None
        outcome = stereo_from_pairs(
            pairs,
            board,
            args.model,
            heldout,
            (args.rect_size,) * 2,
            args.alpha,
            args.max_view_error,
        )
        summary = outcome.summary
        if rig is not None:
            summary += "; " + truth_summary(rig, outcome.calibration)
        example = next((p for p in (heldout or pairs)), pairs[0])
        with atomic_output_dir(args.out, args.force, outputs, inputs) as tmp:
            write_stereo_yaml(tmp / STEREO_YAML, outcome.calibration, outcome.rectification)
            raw = rectify(outcome.calibration, outcome.calibration.image_size, args.alpha)
            write_camera_infos(tmp, outcome.calibration, raw)
            _write_views_csv(tmp / "views.csv", outcome)
            report = stereo_report(
                summary, outcome.calibration, outcome.views, outcome.rectifier, example
            )
            cv2.imwrite(str(tmp / "report.png"), report)
            (tmp / "summary.txt").write_text(summary + "\n")
            if live is not None:
                write_image_pairs(tmp / "views", live.pairs)
        if session is not None and args.save_views:
            save_sim_folder(Path(args.save_views), session)
    except CalibrationError as error:
        return _fail(error)
    print(f"{summary} -> {args.out}")
    return 0


def handeye_views(
    pairs: list[ImagePair], T_world_sensor: list[np.ndarray | None], board: BoardConfig
) -> tuple[list[HandEyeView], dict[str, str]]:
    """Views with a detected board (left eye) and a tracker pose; and why the others are not."""
    detector = Detector(board)
    views, skipped = [], {}
    for pair, T in zip(pairs, T_world_sensor, strict=True):
        if T is None:
            skipped[pair.name] = "no valid tracker pose at the frame time"
            continue
        detection = detector.detect(pair.left)
        if not isinstance(detection, Detection):
            skipped[pair.name] = detection.reason
            continue
        points = board.object_points()[detection.ids]
        views.append(HandEyeView(pair.name, T, points, detection.corners_px))
    return views, skipped


def run_handeye(args: argparse.Namespace) -> int:
    inputs = (args.images, args.board, args.tracker, args.stereo)
    try:
        check_output_dir(Path(args.out), args.force, HANDEYE_OUTPUTS, inputs)  # before any work
        board = load_board(args.board or DEFAULT_BOARD)
        session = None
        stereo = None
        if args.sim:
            if args.stereo:  # read before the views are rendered
                stereo, _ = read_stereo_yaml(args.stereo)
            session = simulate(board, args.views, 0, args.seed)
            pairs = session.pairs
            poses: list[np.ndarray | None] = list(session.T_world_sensor)
        else:
            if args.board is None or args.tracker is None or args.stereo is None:
                raise CalibrationError(
                    "--images needs --board CONFIG, --tracker CSV and --stereo stereo.yaml"
                )
            pairs = read_image_pairs(args.images)
            if any(p.t_ns is None for p in pairs):
                missing = next(p.name for p in pairs if p.t_ns is None)
                raise CalibrationError(
                    f"{args.images}: pair {missing} has no time: add frames.csv with columns "
                    "name,t_ns (or index,t_ns) giving each pair's host time"
                )
            log = read_tool_track(args.tracker, args.handle)
            offset_ns = round(args.offset_ms * 1e6)
            poses = [log.pose_at(int(p.t_ns) + offset_ns) for p in pairs]  # type: ignore[arg-type]
            stereo, _ = read_stereo_yaml(args.stereo)
        # --sim without a stereo file: calibrate from the same views first
        calibration = stereo or stereo_from_pairs(pairs, board).calibration
        views, skipped = handeye_views(pairs, poses, board)
        result = calibrate_hand_eye(
            views, calibration.K1, calibration.D1, args.method, calibration.model == "fisheye"
        )
        summary = result.summary() + f", {len(skipped)} pairs skipped"
        if session is not None:
            summary += "; " + handeye_truth(session, result)
        with atomic_output_dir(args.out, args.force, HANDEYE_OUTPUTS, inputs) as tmp:
            write_handeye_yaml(tmp / HANDEYE_YAML, result.T_sensor_cam, result)
            (tmp / "summary.txt").write_text(summary + "\n")
    except CalibrationError as error:
        return _fail(error)
    for warning in result.warnings:
        print(f"warning: {warning}", file=sys.stderr)
    print(f"{summary} -> {args.out}")
    return 0


def handeye_truth(session: SimSession, result: HandEyeResult) -> str:
    degrees = rotation_error_deg(result.T_sensor_cam, session.T_sensor_cam)
    mm = float(np.linalg.norm(result.T_sensor_cam[:3, 3] - session.T_sensor_cam[:3, 3]))
    return f"truth: within {degrees:.3f}° / {mm:.3f} mm"


def run_board(args: argparse.Namespace) -> int:
    try:
        board = load_board(args.board or DEFAULT_BOARD)
        out = Path(args.out)
        writer = {".png": write_png_with_dpi, ".pdf": write_pdf}.get(out.suffix.lower())
        if writer is None:
            raise CalibrationError(f"{out}: the board is written as PNG or PDF; name it *.png "
                                   "or *.pdf")  # fmt: skip
        if out.is_dir():
            raise CalibrationError(f"--out {out}: is a folder; name the board's file")
        if out.exists() and not args.force:
            raise CalibrationError(f"--out {out}: exists (use --force to replace it)")
        image = board_image(board, args.dpi)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(f".{out.name}.tmp")
        writer(tmp, image, args.dpi)
        tmp.replace(out)
    except CalibrationError as error:
        return _fail(error)
    width_mm = image.shape[1] / args.dpi * 25.4
    height_mm = image.shape[0] / args.dpi * 25.4
    print(
        f"board: {board.describe()}, {image.shape[1]}x{image.shape[0]} px at {args.dpi:g} dpi "
        f"= {width_mm:.1f} x {height_mm:.1f} mm -> {out}"
    )
    return 0
