"""The live synchroniser's stage (`SyncStage`), in the run's own thread: arrivals in (the
`ArrivalQueue` the devices' forwarders fill), each frame out with its pose into the skip
point (`Slot`), every sample and frame counted.

It owns the `sync.synchronizer.Synchronizer` (pure logic, not thread-safe: only this thread
touches it), the simulator's truth of the frames it holds, and the counts of what arrives:
frames received, tracker frames lost (gaps in each tool's frame numbers), gaps in the camera
tool's samples, frames synchronised and refused, ``busy`` at the slot, and frames let go
because the networks' stage failed (``failed_inference``).

Clocks. Frames and samples carry their device's receipt times (`t_ns`); `host_ns` maps those
onto this host's `time.monotonic_ns` for the timing figures (the identity on a live rig; a
replay maps its recorded times). `advance_ns`, when given, is the clock the synchroniser is
advanced by while nothing arrives (a live rig: a tracker that goes silent still lets its
frames out, refused); a replay gives none, so its synchroniser, like the recorder's, is driven
by the recorded arrivals alone.
"""

from __future__ import annotations

import queue
import time
from collections.abc import Callable, Sequence
from typing import Any

from hw.ndi.sample import ToolSample
from inference.live.arrivals import ArrivalQueue
from inference.live.control import RunControl
from inference.live.counters import BUSY, FAILED_INFERENCE, LiveCounters
from inference.live.errors import DeviceStalledError
from inference.live.handoff import Job, Slot
from sync.synchronizer import SyncedFrame, Synchronizer

POLL_S = 0.05  # the longest wait for an arrival before the clocks are looked at
SENSOR_GAP_NS = 100_000_000  # four Aurora periods without a sample of the camera's tool


class SyncStage:
    """See the module docstring. `outputs` get `on_sample` for every tracker sample."""

    def __init__(self, synchronizer: Synchronizer, arrivals: ArrivalQueue, slot: Slot,
                 counters: LiveCounters, control: RunControl, *, outputs: Sequence[Any] = (),
                 host_ns: Callable[[int], int] = int,
                 advance_ns: Callable[[], int] | None = time.monotonic_ns) -> None:  # fmt: skip
        self.synchronizer, self.arrivals, self.slot = synchronizer, arrivals, slot
        self.counters, self.control, self.outputs = counters, control, tuple(outputs)
        self.host_ns, self.advance_ns = host_ns, advance_ns
        self.last_sensor_sample = time.monotonic()  # host s: for the status line
        self._truths: dict[int, Any] = {}  # simulator truth of the frames the synchroniser holds
        self._last_frame: dict[int, int] = {}  # tracker frame number per handle
        self._last_sensor_ns: int | None = None
        self.first_sequence: int | None = None  # of the frames received
        self.last_sequence: int | None = None

    def on_sample(self, sample: ToolSample) -> None:
        """A tracker sample: counted, shown to the outputs, given to the synchroniser."""
        last = self._last_frame.get(sample.handle)
        lost = 0
        if last is not None:
            step = (sample.frame - last) & 0xFFFFFFFF
            lost = step - 1 if 1 < step < 1 << 31 else 0
        self._last_frame[sample.handle] = sample.frame
        self.counters.sample_received(lost, sample.t_ns)
        if sample.handle == self.synchronizer.handle:
            if self._last_sensor_ns is not None:
                gap_ns = sample.t_ns - self._last_sensor_ns
                self.counters.sensor_gap(gap_ns / 1e9, gap_ns > SENSOR_GAP_NS)
            self._last_sensor_ns = sample.t_ns
            self.last_sensor_sample = time.monotonic()
        for output in self.outputs:
            output.on_sample(sample)
        self._hand_over(self.synchronizer.on_sample(sample))

    def run(self, *, seconds: float | None, stall_s: float, first_frame_wait_s: float,
            tick: Callable[[], None], tick_every_s: float) -> str:  # fmt: skip
        """Take arrivals until the camera's stream ends (``end``), `seconds` have passed since
        the first frame came (host time; None: no end; a camera's first frame can come a second
        after its stream starts, and a busy host's later still), or the run is stopped
        (``stopped``); a device's error is raised, as is `DeviceStalledError` when no frame came
        for `stall_s` (counted from `first_frame_wait_s` after now). `tick()` every
        `tick_every_s`."""
        last_frame = time.monotonic() + first_frame_wait_s
        last_tick = time.monotonic()
        end_s: float | None = None  # host time (`time.monotonic`), once the first frame came
        while not self.control.stopping.is_set():
            now = time.monotonic()
            if end_s is not None and now > end_s:
                return "end"
            if now - last_tick >= tick_every_s:
                last_tick = now
                self.count_arrival_drops()
                tick()
            try:
                kind, item, truth = self.arrivals.get(timeout=POLL_S)
            except queue.Empty:
                kind, item, truth = "idle", None, None
            if kind == "error":
                raise item
            if kind == "end":
                return "end"
            if kind == "sample":
                self.on_sample(item)
            elif kind == "frame":
                last_frame = time.monotonic()
                if end_s is None and seconds is not None:
                    end_s = last_frame + seconds
                self.counters.frame_received(self.host_ns(item.t_ns))
                # the device's and its queue's drops together, until the camera's exact split
                self.counters.drop("camera", item.dropped_before)
                if self.first_sequence is None:
                    self.first_sequence = item.sequence
                self.last_sequence = item.sequence
                self._truths[item.sequence] = truth
                self._hand_over(self.synchronizer.on_frame(item))
            elif self.advance_ns is not None:
                self._hand_over(self.synchronizer.advance(self.advance_ns()))
            if time.monotonic() - last_frame > stall_s:
                raise DeviceStalledError(f"the camera delivered no frame for {stall_s} s "
                                         "(stalled or unplugged)")  # fmt: skip
        return "stopped"

    def finish(self) -> None:
        """After the devices stopped: the frames left in the arrival queue are counted
        (``arrivals``), and those the synchroniser still holds go through the slot one at a
        time, each waiting for the networks to take the one before (nothing arrives to replace
        them), or counted ``failed_inference`` when the networks' stage has failed."""
        leftover = self.arrivals.leftover_frames()
        self.counters.set_drops("arrivals", self.arrivals.frames_dropped + leftover)
        for synced in self.synchronizer.flush():
            self.slot.wait_taken()
            self._hand_over([synced])
        self.slot.wait_taken()

    def count_arrival_drops(self) -> None:
        """The arrival queue's drops so far into the counts (for the status line)."""
        self.counters.set_drops("arrivals", self.arrivals.frames_dropped)

    def _hand_over(self, ready: list[SyncedFrame]) -> None:
        for synced in ready:
            refusal = None if synced.T_world_sensor is not None else synced.reason.name.lower()
            self.counters.synced(refusal)
            job = Job(synced, self._truths.pop(synced.frame.sequence, None),
                      self.host_ns(synced.frame.t_ns), time.monotonic_ns())  # fmt: skip
            offered = self.slot.offer(job)
            if offered == "replaced":
                self.counters.drop(BUSY)
            elif offered == "refused":
                self.counters.drop(FAILED_INFERENCE)
