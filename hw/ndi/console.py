"""The programs behind `arthromap tracker` and `arthromap sim tracker`. With ``--igtl``, the
tracker's samples also go to an OpenIGTLink server (`hw.igtl.server`, imported only then)."""

from __future__ import annotations

import argparse
import collections
import contextlib
import signal
import sys
import threading
import time
from contextlib import ExitStack
from typing import TYPE_CHECKING, Any, TextIO

import numpy as np

from hw.igtl.address import format_address, parse_address
from hw.igtl.errors import IgtlError
from hw.ndi.errors import NdiError
from hw.ndi.sample import ToolSample
from hw.ndi.sample_csv import HEADER, format_row
from hw.ndi.sim import FaultRates, SimulatedAurora
from hw.ndi.sim_model import ModelConfig, default_tools
from hw.ndi.tracker import Tracker, TrackerConfig, list_tools

if TYPE_CHECKING:
    from hw.igtl.server import IgtlServer


def serve_simulator(args: argparse.Namespace) -> int:
    config = ModelConfig(
        tools=default_tools(args.tools),
        seed=args.seed,
        position_noise_mm=args.noise_mm,
        rotation_noise_deg=args.noise_deg,
        pinit_s=args.pinit_s,
    )
    try:
        faults = FaultRates.parse(args.faults)
    except ValueError as error:
        print(f"error: --faults: {error}", file=sys.stderr)
        return 2
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with SimulatedAurora(config, faults, seed=args.seed) as sim:
        print(sim.path, flush=True)
        print(f"simulated Aurora, {args.tools} tools, on {sim.device}; a client that needs a "
              f"serial break can open {sim.url}; Ctrl-C to stop", file=sys.stderr)  # fmt: skip
        try:
            while not stop.wait(0.5):
                pass
        except KeyboardInterrupt:
            pass
    print(f"served: {dict(sim.stats)}", file=sys.stderr)
    return 0


class _PoseScore:
    """Running error of delivered poses against the simulator's ground truth."""

    def __init__(self, sim: SimulatedAurora) -> None:
        self.sim = sim
        self.position_sq: list[float] = []
        self.angle_sq: list[float] = []

    def add(self, sample: ToolSample) -> None:
        measured = sample.T_world_sensor
        if measured is None:
            return
        truth = self.sim.truth(sample.handle, sample.frame).T_world_sensor
        self.position_sq.append(float(np.sum((measured[:3, 3] - truth[:3, 3]) ** 2)))
        cos = (np.trace(truth[:3, :3].T @ measured[:3, :3]) - 1) / 2
        self.angle_sq.append(float(np.degrees(np.arccos(np.clip(cos, -1, 1))) ** 2))

    def summary(self) -> str:
        if not self.position_sq:
            return "no valid poses to score"
        return (f"pose vs ground truth: {np.sqrt(np.mean(self.position_sq)):.3f} mm, "
                f"{np.sqrt(np.mean(self.angle_sq)):.3f} deg RMS over {len(self.position_sq)} "
                f"poses (simulated noise {self.sim.config.position_noise_mm} mm, "
                f"{self.sim.config.rotation_noise_deg} deg)")  # fmt: skip


def _describe(sample: ToolSample, t0_ns: int) -> str:
    head = f"{(sample.t_ns - t0_ns) / 1e9:9.3f} s  {sample.handle:02X}  frame {sample.frame:>9}"
    if not sample.valid:
        return f"{head}  {sample.status.name}  port status {sample.port_status:08X}"
    assert sample.translation_mm and sample.rotation_xyzw and sample.error_mm is not None
    x, y, z = sample.translation_mm
    qx, qy, qz, qw = sample.rotation_xyzw
    flag = "  OUT OF VOLUME" if sample.out_of_volume else ""
    return (
        f"{head}  t = ({x:8.2f}, {y:8.2f}, {z:8.2f}) mm  "
        f"q = ({qx:+.4f}, {qy:+.4f}, {qz:+.4f}, {qw:+.4f})  err {sample.error_mm:.3f}{flag}"
    )


def stream_tracker(args: argparse.Namespace, out: TextIO | None = None) -> int:
    """Connect, list tools, stream (and serve the poses with ``--igtl``); always close and
    print the summary."""
    out = out or sys.stdout
    try:
        config = TrackerConfig(baud=args.baud, mode=args.mode, rom_files=tuple(args.rom))
        faults = FaultRates.parse(args.faults)
        igtl = None if args.igtl is None else parse_address(args.igtl, "--igtl")
    except (NdiError, IgtlError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    per_tool: collections.Counter[int] = collections.Counter()
    last_print: dict[int, int] = {}
    status = 0
    started_ns = time.monotonic_ns()
    with ExitStack() as stack:
        server = None
        if igtl is not None:  # before the tracker is touched: a port in use stops us here
            try:
                server = _start_igtl(igtl, stack, out)
            except IgtlError as error:
                print(f"error: {error}", file=sys.stderr)
                return 1
            from hw.igtl.messages import tool_device
        sim = None
        if args.sim:
            sim = stack.enter_context(SimulatedAurora(
                ModelConfig(tools=default_tools(args.tools)), faults))  # fmt: skip
            print(f"simulated Aurora with {args.tools} tools on {sim.path}", file=out)
        score = _PoseScore(sim) if sim else None
        log = None
        if args.csv:  # the tool-sample log (hw.ndi.sample_csv), a line written per sample
            log = stack.enter_context(args.csv.open("w", newline="", buffering=1))
            log.write(HEADER)
        tracker = Tracker(sim.url if sim else args.port, config)
        try:
            tracker.connect()
            print(f"connected to {tracker.port}: API {tracker.api_revision}, "
                  f"{tracker.firmware[0] if tracker.firmware else '?'}; "
                  f"{len(tracker.tools)} tools:", file=out)  # fmt: skip
            for line in list_tools(tracker.tools):
                print(line, file=out)
            tracker.start()
            started_ns = time.monotonic_ns()
            every_ns = int(args.print_every * 1e9)
            for sample in tracker.samples(args.seconds):
                per_tool[sample.handle] += 1
                if log:
                    log.write(format_row(sample))
                if server is not None and (T := sample.T_world_sensor) is not None:
                    server.post_transform(tool_device(sample.handle), T, sample.t_ns)
                if score:
                    score.add(sample)
                if args.quiet:
                    continue
                if sample.t_ns - last_print.get(sample.handle, 0) >= every_ns:
                    last_print[sample.handle] = sample.t_ns
                    print(_describe(sample, started_ns), file=out)
        except KeyboardInterrupt:
            pass
        except NdiError as error:
            print(f"error: {error}", file=sys.stderr)
            status = 1
        finally:
            ended_ns = time.monotonic_ns()
            tracker.close()
        igtl_figures = None
        if server is not None:  # the clients get what waits (up to 2 s), then it closes
            try:
                igtl_figures = server.close()
            except IgtlError as error:
                print(f"error: {error}", file=sys.stderr)
                status, igtl_figures = 1, server.figures()
        elapsed = (ended_ns - started_ns) / 1e9
        print(f"\n{elapsed:.2f} s of tracking", file=out)
        for handle, count in sorted(per_tool.items()):
            print(
                f"  handle {handle:02X}: {count} frames, {count / max(elapsed, 1e-9):.2f} Hz",
                file=out,
            )
        stats = tracker.stats
        print(f"  lost frames: {stats.lost} (+ ~{stats.lost_in_resets} in device resets); "
              f"CRC errors {stats.crc_errors}, time-outs {stats.timeouts}, garbage "
              f"{stats.garbage}, device errors {dict(stats.device_errors) or 0}, resumed "
              f"{stats.resumes}, re-initialised {stats.reinitialised}, dropped by a slow reader "
              f"{stats.queue_dropped}; {stats.polls} polls", file=out)  # fmt: skip
        if score:
            print(f"  {score.summary()}", file=out)
        if igtl_figures is not None:
            print(f"  {_igtl_summary(igtl_figures)}", file=out)
    return status


def _start_igtl(address: tuple[str, int], stack: ExitStack, out: TextIO) -> IgtlServer:
    """The ``--igtl`` server, started and announced; `stack` closes it on a way out that did
    not (where its error is not the one to report)."""
    from hw.igtl.server import IgtlServer

    server = IgtlServer(address, name="--igtl").start()

    def close_quietly() -> None:
        with contextlib.suppress(IgtlError):
            server.close()

    stack.callback(close_quietly)
    host, port = server.address
    print(f"igtl: OpenIGTLink server on {format_address(host, port)} (3D Slicer: "
          f"OpenIGTLinkIF, a client connector to {host} port {port})", file=out)  # fmt: skip
    return server


def _igtl_summary(figures: dict[str, Any]) -> str:
    """The server's figures in one line: clients, messages, and those a client never got."""
    dropped_clients = ", ".join(f"{why} {n}" for why, n in figures["clients_dropped"].items())
    return (f"igtl {figures['address']}: {figures['clients']} clients, "
            f"{figures['messages_sent']} messages sent, {figures['skipped']} skipped for newer "
            f"ones, {figures['dropped']} not delivered in all (skipped, lost with a dropped "
            f"client or replaced before sending); clients dropped: {dropped_clients}")  # fmt: skip
