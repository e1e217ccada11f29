"""Live calibration input: views captured from a running stereo source.

`capture_views` opens a `StereoSource` (V4L2 devices or the simulated rig), takes a candidate
frame every `interval_s` seconds of the frames' own host time (`StereoFrame.t_ns`, so a source
on a virtual clock is sampled the same way), runs it through the `Detector` and the
`ViewFilter`, reports each candidate — accepted, or rejected with the reason — with the running
share of the image grid that each eye's accepted corners cover, and stops when `n_views` are
accepted or after `timeout_s` of wall-clock time. Accepted pairs are named ``_000``, ``_001``,
... and `capture.calibration.inputs.write_image_pairs` writes them as ``left_000.png`` /
``right_000.png`` (with ``frames.csv``), the folder layout ``--images`` reads, so a live run
can be repeated offline.
"""

from __future__ import annotations

import argparse
import collections
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from capture.calibration.detect import Detection, Detector, Rejection, ViewFilter, coverage
from capture.calibration.inputs import ImagePair, StereoView
from capture.calibration.stereo import MIN_VIEWS
from capture.calibration.targets import BoardConfig
from capture.errors import CalibrationError
from hw.endoscope.errors import (
    EndoscopeDeviceError,
    EndoscopeEndOfStream,
    EndoscopeError,
    EndoscopeFormatError,
    EndoscopeTimeoutError,
)
from hw.endoscope.source import StereoFrame, StereoSource
from hw.endoscope.syscalls import Syscalls
from hw.sim.camera import StereoRig

COVERAGE_CELLS = (8, 8)
_DEVICE_HINT = (
    ": check the --device path and --format/--size/--fps (`arthromap camera list` shows the "
    "devices and what they offer)"
)


@dataclass(frozen=True)
class LiveCapture:
    """What a live capture gave: the accepted `pairs`; `candidates` frames looked at;
    `rejections` {kind of reason: count}; `coverage_pct` (left, right) the share of the
    `COVERAGE_CELLS` grid holding an accepted corner; `timed_out` whether it stopped before
    `n_views` (on the timeout or the end of the stream)."""

    pairs: list[ImagePair]
    candidates: int
    rejections: dict[str, int]
    coverage_pct: tuple[float, float]
    elapsed_s: float
    timed_out: bool


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def _reason(view: StereoView) -> str:
    """Why `view` is rejected: per eye, or once for a duplicate (both eyes share it)."""
    if isinstance(view.left, Rejection) and view.left is view.right:
        return view.left.reason
    return view.reason or ""


def _kind(reason: str) -> str:
    """A reason without its numbers: ``left: blurred``, ``duplicate``, ``right: partial board``."""
    if reason.startswith("duplicate"):
        return "duplicate"
    return "; ".join(":".join(part.split(":")[:2]) for part in reason.split("; "))


def _covered_pct(detections: list[Detection], size: tuple[int, int]) -> float:
    return (
        float(np.count_nonzero(coverage(detections, size, COVERAGE_CELLS)))
        / (COVERAGE_CELLS[0] * COVERAGE_CELLS[1])
        * 100.0
    )


def capture_views(
    source: StereoSource,
    detector: Detector,
    n_views: int = 30,
    interval_s: float = 0.5,
    timeout_s: float = 180.0,
    report: Callable[[str], None] = _stderr,
    min_views: int = MIN_VIEWS,
) -> LiveCapture:
    """Open `source`, capture until `n_views` pairs are accepted or `timeout_s` has passed, and
    close it. Raises `CalibrationError` when the source fails, or when fewer than `min_views`
    were accepted in the time (the message says what the rejections were and what to fix)."""
    if n_views < 1 or interval_s < 0 or timeout_s <= 0:
        raise CalibrationError(
            f"live capture needs --views >= 1, --interval >= 0 and --timeout > 0, got "
            f"{n_views}, {interval_s:g}, {timeout_s:g}"
        )
    start = time.monotonic()
    deadline = start + timeout_s
    pairs: list[ImagePair] = []
    kept: tuple[list[Detection], list[Detection]] = ([], [])
    rejections: collections.Counter[str] = collections.Counter()
    seen = ViewFilter(detector.config.duplicate_px)
    candidates, next_ns, t0_ns, size = 0, None, None, (0, 0)
    ended = False
    try:
        with source:
            while len(pairs) < n_views:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                try:
                    frame = source.read(remaining)
                except EndoscopeTimeoutError:
                    break
                except EndoscopeEndOfStream:
                    ended = True
                    break
                if next_ns is not None and frame.t_ns < next_ns:
                    continue
                next_ns = frame.t_ns + round(interval_s * 1e9)
                t0_ns = frame.t_ns if t0_ns is None else t0_ns
                size = (frame.left.shape[1], frame.left.shape[0])
                candidates += 1
                name = f"_{len(pairs):03d}"
                view = _judge(frame, name, detector, seen)
                if view.usable:
                    assert isinstance(view.left, Detection) and isinstance(view.right, Detection)
                    seen.keep(name, view.left)
                    kept[0].append(view.left)
                    kept[1].append(view.right)
                    left, right = (np.ascontiguousarray(i) for i in (frame.left, frame.right))
                    pairs.append(ImagePair(name, left, right, frame.t_ns))
                    verdict = f"accepted as view {len(pairs)}/{n_views}"
                    found_by = {view.left.detector, view.right.detector} - {"sb", "charuco"}
                    if found_by:  # the fallback found a board SB missed: say so
                        verdict += f" (left {view.left.detector}, right {view.right.detector})"
                else:
                    reason = _reason(view)
                    rejections[_kind(reason)] += 1
                    verdict = f"rejected: {reason}"
                cover = tuple(_covered_pct(k, size) for k in kept)
                report(
                    f"live: frame {frame.sequence} at {(frame.t_ns - t0_ns) / 1e9:6.2f} s "
                    f"{verdict}; coverage left {cover[0]:.0f}% right {cover[1]:.0f}%"
                )
    except EndoscopeError as error:
        hint = (
            _DEVICE_HINT if isinstance(error, EndoscopeDeviceError | EndoscopeFormatError) else ""
        )
        raise CalibrationError(f"{error}{hint}") from error
    elapsed = time.monotonic() - start
    covered = (_covered_pct(kept[0], size), _covered_pct(kept[1], size))
    capture = LiveCapture(
        pairs, candidates, dict(rejections), covered, elapsed, len(pairs) < n_views
    )
    if len(pairs) < min_views:
        raise CalibrationError(_too_few(capture, n_views, min_views, source, detector, ended))
    return capture


def _judge(frame: StereoFrame, name: str, detector: Detector, seen: ViewFilter) -> StereoView:
    left = detector.detect(frame.left)
    right = detector.detect(frame.right)
    if isinstance(left, Detection) and isinstance(right, Detection):
        twin = seen.duplicate_of(left)
        if twin is not None:
            left = right = Rejection(f"duplicate of view {twin}")
    return StereoView(name, left, right)


def _too_few(
    capture: LiveCapture,
    n_views: int,
    min_views: int,
    source: StereoSource,
    detector: Detector,
    ended: bool,
) -> str:
    why = "the stream ended" if ended else "timed out"
    where = f"{source.name} ({why} after {capture.elapsed_s:.1f} s)"
    if capture.candidates == 0:
        return (
            f"no frame from {where}: check that the camera is connected and streaming "
            "(`arthromap camera preview --device ...` saves one frame)"
        )
    top = sorted(capture.rejections.items(), key=lambda item: -item[1])[:3]
    tally = ", ".join(f"{reason} ×{count}" for reason, count in top)
    if not capture.pairs:
        return (
            f"no board seen in any of the {capture.candidates} frames looked at from {where}; "
            f"rejections: {tally}. Check that --board describes the printed board "
            f"({detector.board.describe()}), that the board is lit, in focus and wholly inside "
            "both eyes' views, and that --layout matches how a single device packs the eyes; "
            "or give a longer --timeout"
        )
    return (
        f"only {len(capture.pairs)} of the {n_views} views asked for were accepted from "
        f"{where}, {min_views} are needed at least; rejections: {tally}. Move the board through "
        "more poses (tilted, near the image corners) or give a longer --timeout"
    )


def default_size(n_devices: int, layout: str) -> tuple[int, int]:
    """The frame size to ask for, as `arthromap camera preview` does: 384×384 per eye."""
    if n_devices == 2:
        return 384, 384
    return (768, 384) if layout == "side-by-side" else (384, 768)


def live_source(
    args: argparse.Namespace,
    board: BoardConfig,
    syscalls: Syscalls | None = None,
    rig: StereoRig | None = None,
) -> StereoSource:
    """The source of ``--sim-live`` (through `rig`, default the arthroscope's) or ``--device
    PATH [--device PATH]``, not opened yet; `syscalls` replaces the kernel (tests pass a
    `FakeV4L2`)."""
    if args.sim_live:
        from capture.calibration.sim import sim_live_source

        return sim_live_source(board, args.fps, args.seed, rig=rig)
    from hw.endoscope.errors import EndoscopeUsageError
    from hw.endoscope.v4l2 import CaptureFormat, V4L2StereoSource

    paths: list[str] = [str(p) for p in args.device]
    if len(paths) > 2:
        raise CalibrationError(
            f"--device given {len(paths)} times: give one stereo device, or the left then the "
            "right eye's device"
        )
    width, height = args.size or default_size(len(paths), args.layout)
    try:
        fmt = CaptureFormat(args.format, width, height, args.fps)
        right = paths[1] if len(paths) == 2 else None
        return V4L2StereoSource(paths[0], right, fmt=fmt, layout=args.layout, syscalls=syscalls)
    except EndoscopeUsageError as error:
        raise CalibrationError(str(error)) from error
