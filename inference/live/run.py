"""One live run from start to report (`arthromap live`): the checks that can fail before any
device is touched (output folder, models), the devices, the pipeline, Ctrl-C, the report.

Ctrl-C while the pipeline runs asks it to finish (`LivePipeline.stop`): the frames past the
skip point are fused, the last chunk is closed and the report is written; a second Ctrl-C
interrupts at once. Before the devices start (while the render cache is made, say) Ctrl-C
interrupts at once too, and nothing is written but the cache's finished frames.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, TextIO

from capture.calib_files import HANDEYE_YAML, STEREO_YAML, TIME_OFFSET_YAML
from inference.fusion.network import NET_FILES, SHIPPED_MODELS
from inference.fusion.run_record import CHUNK_PATTERNS, write_chunk
from inference.live.errors import LiveOutputExistsError, LiveUsageError
from inference.live.pipeline import LiveConfig, LivePipeline
from inference.live.report import REPORT_FILES, finish_chunks, write_report

# what a simulated run writes into OUT/calibration (`capture.calib_files.write_rig_truth`)
CALIBRATION_FILES = (STEREO_YAML, HANDEYE_YAML, TIME_OFFSET_YAML)
TRUTH_DIR = ".truth"  # a simulated run's spilled truth, while it runs (removed once scored)
COMPUTE_NICE = 5  # the pipeline's nice value: below the kernel's tty work (see yield_to_devices)


def run_live(out: str | Path, config: LiveConfig, *, sim: Any = None, seconds: float = 10.0,
             rig_file: Path | None = None, replay: Path | None = None, speed: float = 1.0,
             calibration_dir: Path | None = None, models: Path = SHIPPED_MODELS,
             cache_root: Path | None = None, force: bool = False,
             status: TextIO | None = sys.stderr, progress: TextIO | None = sys.stderr,
             syscalls: Any = None, start_margin_s: float | None = None,
             outputs: Sequence[Any] = (), view_px: int = 320) -> dict[str, Any]:  # fmt: skip
    """Run the pipeline on the simulated rig `sim` (a `hw.sim.rig.RigConfig`; `seconds` of
    camera frames), the real rig of `rig_file` (for ``config.seconds``, None: until Ctrl-C) or
    the recorded session `replay` at `speed` × its pace (`inference.live.replay`: its own
    calibration; until its end or ``config.seconds``), writing maps and the report into
    `out`; the report's figures. A run that failed still writes its report; its figures say
    ``state: failed`` and why. `start_margin_s`: when the simulated camera starts after the
    tracker's power-up (default `inference.live.devices.START_MARGIN_S`); `outputs`:
    `LiveOutput`s watching the run (OpenIGTLink, a viewer), started by their owner and closed
    by the pipeline."""
    import cv2

    from capture.calib_files import RemapRectifier
    from inference.live.devices import START_MARGIN_S, rig_devices, simulated_devices

    if sum(source is not None for source in (sim, rig_file, replay)) != 1:
        raise LiveUsageError("give one of the simulated rig, a rig file or a session to replay")
    if rig_file is not None and calibration_dir is None:
        raise LiveUsageError("--config needs --calib (the rig's calibration folder)")
    if replay is not None and calibration_dir is not None:
        raise LiveUsageError("--calib: not with --replay (a replay uses the session's own "
                             "calibration)")  # fmt: skip
    out = Path(out)
    inputs = [("--calib", calibration_dir), ("--replay", replay)]
    prepare_output(out, force, [(name, Path(p)) for name, p in inputs if p is not None])
    devices = None
    if replay is not None:
        from inference.live.replay import replay_devices

        devices = replay_devices(replay, speed)  # checked before the models load
    yield_to_devices()
    nets = (
        load_models(models, config.onnx_threads, config.refine_pose, config.refine_depth)
        if config.needs_nets
        else None
    )
    cv2.setNumThreads(config.threads)
    out.mkdir(parents=True, exist_ok=True)
    if sim is not None:
        devices = simulated_devices(sim, seconds, out, calibration_dir=calibration_dir,
                                    cache_root=cache_root, progress=progress,
                                    start_margin_s=start_margin_s or START_MARGIN_S)  # fmt: skip
    elif rig_file is not None:
        assert calibration_dir is not None
        devices = rig_devices(rig_file, calibration_dir, syscalls=syscalls)
    assert devices is not None
    with devices:
        rectifier = RemapRectifier(devices.calibration)
        if nets is not None:
            from inference.runtime.models import check_rig

            check_rig(nets.depth, rectifier.K, rectifier.baseline_mm)
        n_classes = config.volume.n_classes
        truth_dir = out / TRUTH_DIR if devices.truth is not None else None
        if truth_dir is not None:
            truth_dir.mkdir(exist_ok=True)
        pipeline = LivePipeline(
            devices, config, nets=nets, rectifier=rectifier, status=status, outputs=outputs,
            truth_dir=truth_dir,
            chunk_written=lambda chunk: write_chunk(chunk, out, "class", view_px, n_classes,
                                                    picture=False),
        )  # fmt: skip
        with _stop_on_interrupt(pipeline):
            result = pipeline.run()
        truth = devices.truth_surface() if devices.truth_surface is not None else None
        config = pipeline.config  # with the depth gate's range for this camera
        evaluation = finish_chunks(result, out, truth, rectifier.K, config.fusion_volume, view_px)
        if truth_dir is not None:
            with contextlib.suppress(OSError):  # its files are removed once scored
                truth_dir.rmdir()
        about = {"devices": devices.description, "out": str(out),
                 "models": None if nets is None else {k: str(getattr(nets, k).source)
                                                      for k in NET_FILES}}  # fmt: skip
        return write_report(result, out, config, about=about, evaluation=evaluation)


@contextlib.contextmanager
def live_outputs(igtl: str | None = None, viewer: str | None = None, *, force: bool = False,
                 partial_maps: bool = True,
                 announce: TextIO | None = sys.stderr) -> Iterator[list[Any]]:  # fmt: skip
    """The outputs of ``--igtl [HOST:]PORT`` (`inference.outputs.igtl.IgtlOutput`) and
    ``--viewer FILE.rrd|serve[:[HOST:]PORT]`` (`inference.outputs.viewer.ViewerOutput`),
    checked, started and announced on `announce`, for `run_live(outputs=...)` (`partial_maps`:
    whether the OpenIGTLink clients get the open chunk's map too): a bad address,
    a port in use, a recording that exists without `force` or the viewer's SDK missing is an
    `inference.outputs.errors.OutputError` before any device is touched. The pipeline closes
    them at the end of its run; on the way out they are closed again (a no-op then), so that a
    run refused before it starts leaves no thread behind."""
    from inference.outputs.address import parse_address
    from inference.outputs.errors import OutputError
    from inference.outputs.igtl import IgtlOutput
    from inference.outputs.viewer import ViewerOutput, ViewerTarget, load_rerun

    address = None if igtl is None else parse_address(igtl, "--igtl")
    target = None if viewer is None else ViewerTarget.parse(viewer, force=force)
    if target is not None:
        load_rerun()
    started: list[Any] = []
    try:
        if address is not None:
            output = IgtlOutput(address, partial_maps=partial_maps).start()
            started.append(output)
            host, port = output.address
            _say(announce, f"igtl: OpenIGTLink server on {host}:{port} (3D Slicer: "
                           f"OpenIGTLinkIF, a client connector to {host} port {port})")  # fmt: skip
        if target is not None:
            # the open chunk's maps too when they are made for the OpenIGTLink clients anyway
            shared = address is not None and partial_maps
            started.append(ViewerOutput(target, partial_maps=shared).start())
            how = (f"rerun {target.path}" if target.path is not None
                   else f"rerun rerun+http://{target.address}/proxy")  # fmt: skip
            _say(announce, f"viewer: {target} (open it with: {how})")
        yield started
    finally:
        for output in started:
            with contextlib.suppress(OutputError):  # already said by the run's report
                output.close()


def _say(stream: TextIO | None, line: str) -> None:
    if stream is not None:
        print(line, file=stream, flush=True)


def yield_to_devices() -> int:
    """Lower this process's scheduling priority by `COMPUTE_NICE` (threads and processes it
    starts later inherit it): the networks and fusion then never starve the kernel's serial
    and USB work (normal-priority kernel threads), through which every tracker poll and reply
    passes; the tracker driver and a simulated device raise themselves above everything
    (`hw.ndi.driver_process.raise_priority`). The nice value now."""
    import os

    return os.nice(COMPUTE_NICE) if os.getpriority(os.PRIO_PROCESS, 0) < COMPUTE_NICE else 0


def prepare_output(out: Path, force: bool, inputs: Sequence[tuple[str, Path]] = ()) -> None:
    """`out` must be new or empty; with `force`, the files of an earlier live run there (the
    chunk maps, the report, a simulated run's calibration) are removed — nothing else, and
    never an input: an input folder (`inputs`: option and path, the ``--calib`` folder, the
    ``--replay`` session) that is `out`, is inside it or holds it is refused."""
    if out.exists() and not out.is_dir():
        raise LiveUsageError(f"--out {out}: exists and is not a folder")
    target = out.resolve()
    for option, path in inputs:
        folder = path.resolve()
        if folder == target or target in folder.parents:
            raise LiveUsageError(f"{option} {path} is inside --out {out}: the run writes "
                                 "there")  # fmt: skip
        if folder in target.parents:
            raise LiveUsageError(f"--out {out} is inside {option} {path}: an input is never "
                                 "written into")  # fmt: skip
    if not out.is_dir() or not any(out.iterdir()):
        return
    if not force:
        raise LiveOutputExistsError(f"--out {out}: not empty (use --force to replace the maps "
                                    "and report of an earlier live run there)")  # fmt: skip
    for pattern in (*CHUNK_PATTERNS, *REPORT_FILES):
        for stale in out.glob(pattern):
            stale.unlink()
    for stale in (out / TRUTH_DIR).glob("chunk_*.npz"):  # a run killed before scoring
        stale.unlink()
    calibration = out / "calibration"
    if calibration.is_dir():
        for name in CALIBRATION_FILES:
            (calibration / name).unlink(missing_ok=True)
        with contextlib.suppress(OSError):  # left alone if it holds anything else
            calibration.rmdir()


def load_models(
    folder: Path, threads: int, refine_pose: bool = True, refine_depth: bool = True
) -> Any:
    """The depth, seg and pose models of `folder` (one ``*_depth.onnx``, ``*_seg.onnx`` and
    ``*_pose.onnx`` each: `inference.fusion.network.load_nets`, the one finder of a folder's
    models), checked (`inference.runtime`); the depth model is checked against the rig once
    its calibration is read. `refine_pose`, `refine_depth`: refine the pose net's motions, the
    depth (`FrameNets.load`)."""
    from inference.fusion.errors import FusionUsageError
    from inference.fusion.network import load_nets

    try:
        return load_nets(
            folder, threads=threads, refine_pose=refine_pose, refine_depth=refine_depth
        )
    except FusionUsageError as exc:
        raise LiveUsageError(str(exc)) from exc


@contextlib.contextmanager
def _stop_on_interrupt(pipeline: LivePipeline) -> Iterator[None]:
    """The first Ctrl-C asks `pipeline` to finish; the next interrupts as usual."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def on_interrupt(signum: int, frame: object) -> None:
        signal.signal(signal.SIGINT, previous)
        print("\nstopping: finishing the frames under way, then the report (Ctrl-C again to "
              "abort)", file=sys.stderr, flush=True)  # fmt: skip
        pipeline.stop()

    previous = signal.signal(signal.SIGINT, on_interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
