"""`arthromap record` (a lab session into a crash-safe dataset), `arthromap dataset
check|info|repair|export-tum` and `arthromap sim truth-calibration`.

Only argparse at module level: the handlers import the work when they run, and ``record
--config`` (real devices) never imports the simulated rig (`capture.sim_record`, Open3D).
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from collections.abc import Callable

    from capture.manifest import Manifest
    from capture.rig_record import StopSignals
    from hw.endoscope.syscalls import Syscalls
    from hw.sim.rig import RigConfig, SimulatedRig

# ``record --sim``'s motion options: option → the `hw.sim.rig.RigConfig` fields it sets.
SIM_OPTIONS = {
    "--motion": ("motion",),
    "--view": ("view",),
    "--amplitude": ("amplitude_mm",),
    "--speed": ("speed_mm_s",),
    "--start-s": ("start_s",),
    "--tracker-noise": ("position_noise_mm", "rotation_noise_deg"),
}


def register(subparsers: argparse._SubParsersAction) -> None:
    from arthromap.cli import command_group

    record = subparsers.add_parser(
        "record", help="record a lab session (the rig of a config file, or the simulated one)",
        description="Record frames, tracker samples and synchronised poses into a new folder.",
    )  # fmt: skip
    source = record.add_mutually_exclusive_group(required=True)
    source.add_argument("--sim", action="store_true", help="the simulated rig")
    source.add_argument("--config", type=Path, metavar="RIG.toml",
                        help="the real rig of this file (see capture/rigs/example.toml)",
                        )  # fmt: skip
    record.add_argument("--seconds", type=float, default=None,
                        help="--sim: simulated seconds (10); --config: seconds to record "
                        "(default: until Ctrl-C)")  # fmt: skip
    record.add_argument("--look", choices=("printed", "cadaver"), default="printed")
    record.add_argument("--seed", type=int, default=0)
    record.add_argument("--pace", choices=("render", "realtime"), default="render",
                        help="render: every frame, as fast as the renderer can (default); "
                        "realtime: 25 fps on the clock; frames the renderer misses are lost",
                        )  # fmt: skip
    motion = record.add_argument_group(
        "simulated motion (--sim)",
        "The camera's trajectory and the tracker's noise (defaults: hw.sim.rig.RigConfig); the "
        "effective values are saved in the manifest (devices.simulated_rig).",
    )
    motion.add_argument("--motion", metavar="portal|sweep",
                        help="portal: a slow sweep around the view (~2.5 mm/s at 3 mm, default); "
                        "sweep: the same path sped up to --speed")  # fmt: skip
    motion.add_argument("--speed", metavar="MM_S",
                        help="--motion sweep: its RMS speed, mm/s (default 20)")  # fmt: skip
    motion.add_argument("--view", metavar="N",
                        help="which of the knee's suggested views to sweep around (default 0)",
                        )  # fmt: skip
    motion.add_argument("--amplitude", metavar="MM",
                        help="sweep amplitude, mm (default 3; the bound depends on the view)",
                        )  # fmt: skip
    motion.add_argument("--start-s", metavar="S",
                        help="start S seconds along the path (default 0): sessions of one "
                        "knee, view and speed then move differently, not only in time",
                        )  # fmt: skip
    motion.add_argument("--tracker-noise", metavar="MM,DEG",
                        help="Aurora noise, RMS position mm and angle degrees (default 0.5,0.3; "
                        "0,0: exact)")  # fmt: skip
    record.add_argument("--calib", type=Path, required=True, help="calibration folder to use")
    record.add_argument("--out", type=Path, required=True, help="new session folder")
    record.add_argument("--no-fsync", action="store_true", help="skip fsync (not power-safe)")
    record.add_argument("--no-truth", action="store_true",
                        help="--sim: keep no ground truth (no gt/, no rig config in the "
                        "manifest): the session a real rig records")  # fmt: skip
    record.set_defaults(handler=run_record)

    dataset = command_group(subparsers, "dataset", "check, summarise, repair recorded sessions")
    check = dataset.add_parser("check", help="integrity: files, counts, checksums")
    check.add_argument("session", type=Path)
    check.set_defaults(handler=_check)
    info = dataset.add_parser("info", help="duration, frames, drops, pose coverage, motion")
    info.add_argument("session", type=Path)
    info.add_argument("--plot", type=Path, metavar="PNG", help="trajectory and steps figure")
    info.add_argument("--force", action="store_true", help="replace the --plot file if it exists")
    info.add_argument("--json", action="store_true", help="print JSON")
    info.set_defaults(handler=_info)
    repair = dataset.add_parser("repair", help="finish the index of an interrupted session, or "
                                "rewrite a damaged session.json keeping what reads")  # fmt: skip
    repair.add_argument("session", type=Path)
    repair.set_defaults(handler=_repair)
    export = dataset.add_parser("export-tum", help="camera poses as a TUM file (for evo)")
    export.add_argument("session", type=Path)
    export.add_argument("out", type=Path)
    export.add_argument("--gt", action="store_true",
                        help="the true poses of a simulated session (gt/poses.tum), at the same "
                        "stamps as the tracker's")  # fmt: skip
    export.add_argument("--force", action="store_true", help="replace OUT if it exists")
    add_allow_interrupted(export)
    export.set_defaults(handler=_export_tum)

    sim = command_group(subparsers, "sim", "simulated devices")
    truth = sim.add_parser("truth-calibration",
                           help="write the simulated rig's true calibration folder")  # fmt: skip
    truth.add_argument("--out", type=Path, required=True)
    truth.set_defaults(handler=_truth_calibration)


def add_allow_interrupted(parser: argparse.ArgumentParser) -> None:
    """The exports' ``--allow-interrupted`` (see `capture.check.check_export`)."""
    parser.add_argument("--allow-interrupted", action="store_true",
                        help="export what is indexed of a session whose recorder did not "
                        "finish (killed, or interrupted and not repaired) instead of refusing "
                        "it")  # fmt: skip


class OptionError(ValueError):
    """A command-line value that is not allowed; the message names the option and the value."""


def sim_motion_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The `RigConfig` fields that ``record --sim``'s motion options set (only those given),
    checked with `capture.sim_record.check_sim_motion`; an `OptionError` naming the first bad
    option and its value. Makes nothing and opens nothing; with ``--config`` (real devices),
    refuses any of them without importing the simulated rig."""
    given = {option: getattr(args, option[2:].replace("-", "_"), None) for option in SIM_OPTIONS}
    given = {option: raw for option, raw in given.items() if raw is not None}
    if args.config is not None:
        if given:
            option = next(iter(given))
            raise OptionError(f"{option} {given[option]!r}: only with --sim")
        return {}
    from capture.sim_record import check_sim_motion
    from hw.sim.rig import RigConfig

    values: dict[str, Any] = {}
    for option, raw in given.items():
        names = SIM_OPTIONS[option]
        parts = raw.split(",")
        if len(parts) != len(names):
            raise OptionError(f"{option} {raw!r}: expected {len(names)} value(s) separated by "
                              "commas")  # fmt: skip
        for name, text in zip(names, parts, strict=True):
            values[name] = _parse(option, raw, text.strip(), name)
    defaults = RigConfig()
    settings = {name: values.get(name, getattr(defaults, name))
                for names in SIM_OPTIONS.values() for name in names}  # fmt: skip
    settings["speed_mm_s"] = values.get("speed_mm_s")  # the default is checked by RigConfig
    problems = check_sim_motion(**settings)
    if problems:
        name, why = next(iter(problems.items()))
        option = next(o for o, names in SIM_OPTIONS.items() if name in names)
        shown = repr(given[option]) if option in given else f"(default {getattr(defaults, name)})"
        raise OptionError(f"{option} {shown}: {why}")
    return values


def _parse(option: str, raw: str, text: str, name: str) -> Any:
    """`text` as the `RigConfig` field `name` wants it (motion: a word, view: an integer,
    others: a finite number)."""
    if name == "motion":
        return text
    kind, what = (int, "an integer") if name == "view" else (float, "a number")
    try:
        value = kind(text)
    except ValueError:
        raise OptionError(f"{option} {raw!r}: {text!r} is not {what}") from None
    if not math.isfinite(value):
        raise OptionError(f"{option} {raw!r}: not a finite number")
    return value


def run_record(
    args: argparse.Namespace,
    syscalls: Syscalls | None = None,
    make_rig: Callable[[RigConfig], SimulatedRig] | None = None,
) -> int:
    """`syscalls`: the kernel the ``--config`` cameras go through (tests pass a `FakeV4L2`);
    `make_rig`: builds the ``--sim`` rig from its config (tests pass a cheaper renderer).
    Every option is checked before any device or file is touched (a bad value is one line on
    stderr naming the option and the value, and exit status 2); the recorder then refuses an
    ``--out`` that is not new or an empty folder before the devices are opened.

    SIGINT (Ctrl-C) and SIGTERM stop the recording (`capture.rig_record.StopSignals`): the
    session is complete with what was recorded, and its manifest says which signal stopped it
    at which frame. The exit status is 0 for a recording that ran its course (or, without
    ``--seconds`` on real devices, was stopped, as it is meant to be), 128 + the signal's number
    for one stopped early, 1 for one interrupted by a failure."""
    from capture.errors import CaptureError
    from capture.rig_record import StopSignals
    from capture.session import recording_stop
    from capture.session_errors import stop_signal
    from hw.endoscope.errors import EndoscopeError
    from hw.ndi.errors import NdiError

    try:
        overrides = sim_motion_overrides(args)
        if args.no_truth and args.config is not None:
            raise OptionError("--no-truth: only with --sim (a real rig records no truth)")
        if args.seconds is not None and not (math.isfinite(args.seconds) and args.seconds > 0):
            raise OptionError(f"--seconds {args.seconds!r}: must be a number > 0")
    except OptionError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        with StopSignals() as stop:
            manifest = _record(args, overrides, stop, syscalls, make_rig)
    except (CaptureError, NdiError, EndoscopeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as exc:  # a second signal: the session was closed on the way out
        name = stop_signal(exc)
        print(f"error: {args.out}: stopped at once by a second {name}", file=sys.stderr)
        return 128 + signal.Signals[name].value
    counts = manifest.counts
    print(f"{args.out}: {manifest.state}" + (f" ({manifest.reason})" if manifest.reason else "")
          + f"; {counts.frames} frames, {counts.poses} poses, {counts.tracker_samples} tracker "
          f"samples, {counts.dropped_frames} dropped, "
          f"refused {manifest.refused_poses or 0}")  # fmt: skip
    if manifest.state != "complete":
        return 1
    stopped = recording_stop(manifest, args.out)
    return 128 + signal.Signals[stopped.signal].value if stopped and stopped.early else 0


def _record(
    args: argparse.Namespace,
    overrides: dict[str, Any],
    stop: StopSignals,
    syscalls: Syscalls | None,
    make_rig: Callable[[RigConfig], SimulatedRig] | None,
) -> Manifest:
    """Record as `args` say: the real rig of ``--config``, or the simulated one (imported only
    then) with the motion `overrides`."""
    from capture.session import RecorderConfig

    recorder_config = RecorderConfig(durable=not args.no_fsync)
    if args.config is not None:
        from capture.rig_config import load_rig_config
        from capture.rig_record import record_devices

        return record_devices(args.out, args.calib, rig=load_rig_config(args.config),
                              seconds=args.seconds, recorder_config=recorder_config,
                              syscalls=syscalls, stop=stop, status=sys.stderr)  # fmt: skip
    from capture.sim_record import record_simulated, sim_rig_config
    from hw.sim.rig import SimulatedRig

    seconds = 10.0 if args.seconds is None else args.seconds
    rig_config = sim_rig_config(seconds, look=args.look, seed=args.seed,
                                realtime=args.pace == "realtime", **overrides)  # fmt: skip
    return record_simulated(args.out, args.calib, rig_config=rig_config,
                            recorder_config=recorder_config, make_rig=make_rig or SimulatedRig,
                            stop=stop, status=sys.stderr, truth=not args.no_truth)  # fmt: skip


def _check(args: argparse.Namespace) -> int:
    from capture.check import check_session

    report = check_session(args.session)
    for problem in report.problems:
        print(f"PROBLEM: {problem}")
    for note in report.notes:  # the last says what `repair` can do about it
        print(f"note: {note}")
    verdict = "OK" if report.ok else f"{len(report.problems)} problems"
    print(f"{args.session}: {report.frames} frames checked: {verdict}")
    return 0 if report.ok else 1


def _info(args: argparse.Namespace) -> int:
    from capture.dataset import Session, session_info
    from capture.plot import plot_session
    from capture.session import recording_stop
    from capture.session_errors import SessionError

    try:
        if args.plot is not None:
            _check_new_file(args.plot, args.force, ".png", "--plot")
        session = Session(args.session)
        stop = recording_stop(session.manifest, session.path)
    except (SessionError, OptionError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    info = session_info(session)
    info["stopped"] = None if stop is None else stop.as_dict()
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        m = info["motion"]
        state = info["state"] + (f" ({info['reason']})" if info["reason"] else "")
        print(f"{info['session']}: {state}, {info['duration_s']:.2f} s, "
              f"{info['frames']} frames ({info['fps']:.2f} fps), {info['dropped_frames']} dropped "
              f"({100 * info['drop_rate']:.2f} %)\n"
              f"  poses: {100 * info['pose_coverage']:.1f} % of frames; refused "
              f"{info['refused_poses'] or 0}\n  tracker: {info['tracker']}\n"
              f"  motion: path {m['path_mm']:.1f} mm, {m['mean_speed_mm_s']:.2f} mm/s; step "
              f"{m['step_mm']['mean']:.3f} mm mean / {m['step_mm']['max']:.3f} max, "
              f"{m['step_deg']['mean']:.3f}° mean / {m['step_deg']['max']:.3f}° max")  # fmt: skip
    if args.plot:
        print(f"plot: {plot_session(session, args.plot)}")
    return 0


def _check_new_file(path: Path, force: bool, suffix: str, option: str) -> None:
    """An `OptionError` unless `path` may be written: named *`suffix`*, not a folder, and new
    unless `force`."""
    if path.suffix.lower() != suffix:
        raise OptionError(f"{option} {path}: must be a {suffix} file")
    if path.is_dir():
        raise OptionError(f"{option} {path}: is a folder")
    if path.exists() and not force:
        raise OptionError(f"{option} {path}: exists (use --force to replace it)")


def _repair(args: argparse.Namespace) -> int:
    from capture.check import repair_session
    from capture.session_errors import SessionError

    try:
        print(repair_session(args.session).summary())
    except SessionError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


def _export_tum(args: argparse.Namespace) -> int:
    from capture.check import check_export, refuse_links_outside
    from capture.dataset import Session, export_tum
    from capture.session_errors import SessionError

    try:
        refuse_links_outside(args.session)
        session = Session(args.session)
        note = check_export(session.path, session.manifest,
                            allow_interrupted=args.allow_interrupted)  # fmt: skip
        count = export_tum(session, args.out, gt=args.gt, force=args.force)
    except SessionError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"error: {args.out}: cannot write: {exc.strerror or exc}", file=sys.stderr)
        return 1
    print(f"{args.out}: {count} {'true' if args.gt else 'tracked'} poses"
          + (f" (the session: {note})" if note else ""))  # fmt: skip
    return 0


def _truth_calibration(args: argparse.Namespace) -> int:
    from capture.calib_files import check_new_folder, write_rig_truth
    from capture.session_errors import SessionError
    from hw.sim.rig import SimulatedRig

    try:
        check_new_folder(args.out)  # before building the rig
        print(write_rig_truth(args.out, SimulatedRig().truth))
    except SessionError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0
