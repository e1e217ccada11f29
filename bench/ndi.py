"""NDI driver figures against the simulated Aurora (4 tools, real pty, real pyserial).

Prints progress on stderr and one JSON line on stdout at the end:
  polls_per_s      BX polls per second with no rate limit
  parse_us         µs to frame and decode one 4-tool BX reply (reader + decoder)
  wire_us_115200   the same reply's time on the wire at 115200 baud, for scale
  frames_at_40hz   frames per tool delivered in a --seconds run at the Aurora's rate, by the
                   driver in its own process as `arthromap live` runs it
  lost_at_40hz     frames lost in that run (must be 0)
  cpu_pct_at_40hz  that driver process's CPU time over wall time, % of one core
  polls_per_s_tx   the same with TX (text) polls
  ndicapi_tx_polls_per_s, ndicapi_bx   the C library ndicapi (pip: ndicapi) polling the same
                   simulator, if installed: its TX rate, and whether its BX survives 4 tools
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import time
import timeit
from collections.abc import Iterator

from hw.ndi.driver_process import TrackerProcess, raise_priority
from hw.ndi.protocol import ReplyReader, encode_binary_reply
from hw.ndi.replies import TrackingReply, decode_bx, encode_bx
from hw.ndi.sim import SimulatedAurora
from hw.ndi.sim_model import ModelConfig, default_tools
from hw.ndi.tracker import Tracker, TrackerConfig


def parse_cost_us(sim: SimulatedAurora) -> tuple[float, float]:
    """Framing + decoding of a 4-tool BX reply, against its wire time at 115200 baud."""
    records = tuple(sim.truth(0x0A + i, 100).record for i in range(4))
    reply = TrackingReply(records, 0)
    wire = encode_binary_reply(encode_bx(reply))

    def parse() -> None:
        reader = ReplyReader()
        reader.feed(wire)
        decode_bx(reader.next_event().body)  # type: ignore[union-attr]

    runs = 20_000
    seconds = min(timeit.repeat(parse, number=runs, repeat=5))
    return seconds / runs * 1e6, len(wire) * 10 / 115200 * 1e6


def polls_per_second(path: str, seconds: float, mode: str = "bx") -> float:
    with Tracker(path, TrackerConfig(rate_limited=False, mode=mode)) as tracker:
        start_polls, start = tracker.stats.polls, time.monotonic()
        for _ in tracker.samples(seconds):
            pass
        return (tracker.stats.polls - start_polls) / (time.monotonic() - start)


def run_at_40hz(path: str, seconds: float) -> tuple[int, int, float]:
    """The driver as the live pipeline runs it (`TrackerProcess`: its own process, raised in
    priority where allowed) for `seconds`: frames per tool, frames lost, and the driver
    process's CPU time over wall time (%), the simulator excluded."""
    with TrackerProcess(path) as tracker:
        assert tracker.pid is not None
        frames: dict[int, int] = {}
        start, cpu_start = time.monotonic(), process_cpu_s(tracker.pid)
        next_report = start + 10
        while (now := time.monotonic()) < start + seconds:
            sample = tracker.get(timeout=0.1)
            if sample is not None:
                frames[sample.handle] = frames.get(sample.handle, 0) + 1
            if now > next_report:
                next_report += 10
                print(f"  {min(frames.values())} frames per tool, lost {tracker.stats.lost}",
                      file=sys.stderr)  # fmt: skip
        cpu_pct = 100 * (process_cpu_s(tracker.pid) - cpu_start) / (time.monotonic() - start)
    return min(frames.values()), tracker.stats.lost, cpu_pct


def process_cpu_s(pid: int) -> float:
    """User + system CPU seconds of process `pid` so far (Linux /proc/PID/stat)."""
    with open(f"/proc/{pid}/stat", encoding="ascii") as stat:
        fields = stat.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def ndicapi_polls_per_second(path: str, seconds: float) -> tuple[float, str] | None:
    """TX polls per second by the C library ndicapi (packaged as ndicapy), and whether its BX
    works, against the same simulator."""
    try:
        import ndicapy as ndicapi  # the C library ndicapi, packaged as ndicapy
    except ImportError:
        return None
    device = ndicapi.ndiOpen(path)
    if not device:
        return None
    try:
        ndicapi.ndiCommand(device, "INIT:")
        for option in ("02", "03"):
            ndicapi.ndiCommand(device, f"PHSR:{option}")
            for i in range(ndicapi.ndiGetPHSRNumberOfHandles(device)):
                handle = ndicapi.ndiGetPHSRHandle(device, i)
                command = "PINIT" if option == "02" else "PENA"
                ndicapi.ndiCommand(device, f"{command}:{handle:02X}{'' if option == '02' else 'D'}")
        ndicapi.ndiCommand(device, "TSTART:")
        try:  # the binding decodes binary replies as text: a 4-tool BX breaks it
            ndicapi.ndiCommand(device, "BX:0801")
            bx = "works"
        except UnicodeDecodeError as error:
            bx = f"fails: {type(error).__name__}"
        polls, start = 0, time.monotonic()
        while time.monotonic() - start < seconds:
            ndicapi.ndiCommand(device, "TX:0801")
            polls += 1
        rate = polls / (time.monotonic() - start)
        ndicapi.ndiCommand(device, "TSTOP:")
        return rate, bx
    finally:
        ndicapi.ndiClose(device)


@contextlib.contextmanager
def simulator_process(tools: int) -> Iterator[str]:
    """`arthromap sim tracker` in its own process (its own interpreter lock, like a real
    device's firmware), yielding the device path it prints first."""
    process = subprocess.Popen(
        [sys.executable, "-m", "arthromap", "sim", "tracker", "--tools", str(tools)],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert process.stdout is not None
        path = process.stdout.readline().strip()
        # a device runs on its own firmware, never starved by the host: as `arthromap live`
        print(f"simulator priority: {raise_priority(process.pid)}", file=sys.stderr)
        yield path
    finally:
        process.send_signal(signal.SIGINT)
        process.wait(10)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="length of the 40 Hz run")
    parser.add_argument("--poll-seconds", type=float, default=5.0)
    args = parser.parse_args()
    parse_us, wire_us = parse_cost_us(SimulatedAurora(ModelConfig(tools=default_tools(4))))
    with simulator_process(4) as sim:
        print(
            f"parse {parse_us:.1f} us per 4-tool BX (wire time {wire_us:.0f} us)", file=sys.stderr
        )
        polls = polls_per_second(sim, args.poll_seconds)
        polls_tx = polls_per_second(sim, args.poll_seconds, mode="tx")
        print(f"{polls:.0f} BX / {polls_tx:.0f} TX polls/s without a rate limit", file=sys.stderr)
        peer = ndicapi_polls_per_second(sim, args.poll_seconds)
        if peer is not None:
            print(
                f"ndicapi: {peer[0]:.0f} TX polls/s against the same simulator; its BX {peer[1]}",
                file=sys.stderr,
            )
        print(f"{args.seconds:.0f} s at 40 Hz ...", file=sys.stderr)
        frames, lost, cpu_pct = run_at_40hz(sim, args.seconds)
    print(
        json.dumps(
            {
                "polls_per_s": round(polls, 1),
                "parse_us": round(parse_us, 2),
                "wire_us_115200": round(wire_us),
                "frames_at_40hz": frames,
                "lost_at_40hz": lost,
                "cpu_pct_at_40hz": round(cpu_pct, 2),
                "seconds_at_40hz": args.seconds,
                "polls_per_s_tx": round(polls_tx, 1),
                "ndicapi_tx_polls_per_s": None if peer is None else round(peer[0], 1),
                "ndicapi_bx": None if peer is None else peer[1],
            }
        )
    )


if __name__ == "__main__":
    main()
