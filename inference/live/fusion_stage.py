"""The live fusion stage (`FusionStage`), in a thread of its own: each inferred frame into the
semantic TSDF (`inference.fusion.chunks.ChunkFuser`), each closed chunk to the output stage.
It owns the fuser, the run's per-frame record (`RunRecord`) and the per-frame times; it counts
the frames fused and shows each frame to the outputs (`on_frame`, and `on_partial` with the
open chunk's map at most every `partial_every_s`, only while an output wants it, timed as
``partial_map``).

Every path closes the last chunk: at the end of its input (the networks' stage closed the
queue, however that stage ended) and when this stage itself fails — then the frame it raised on
and those still queued are counted ``failed_fusion`` first, and the fuser is asked for what it
holds.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

from inference.fusion.chunks import ChunkFuser, ChunkPolicy
from inference.fusion.depth_gate import DepthGate
from inference.fusion.run_record import RunRecord
from inference.fusion.types import ChunkMap
from inference.fusion.volume import VolumeConfig
from inference.live.control import RunControl
from inference.live.counters import FAILED_FUSION, FusionProgress, LiveCounters
from inference.live.handoff import Handoff, Inferred
from inference.live.timings import StageTimes


class FusionStage:
    """See the module docstring. `threads`: Open3D's."""

    def __init__(self, volume: VolumeConfig, policy: ChunkPolicy, gate: DepthGate | None, *,
                 to_fusion: Handoff[Inferred], to_output: Handoff[ChunkMap],
                 counters: LiveCounters, times: StageTimes, control: RunControl,
                 outputs: Sequence[Any] = (), partial_every_s: float = 10.0,
                 threads: int = 2) -> None:  # fmt: skip
        self.fuser = ChunkFuser(volume, policy, gate)
        self.record = RunRecord()
        self.to_fusion, self.to_output = to_fusion, to_output
        self.counters, self.times, self.control = counters, times, control
        self.outputs = tuple(outputs)
        self.partial_every_s, self.threads = partial_every_s, threads

    @property
    def skipped(self) -> dict[str, list[int]]:
        """Frames skipped by fusion, by reason (read once the stage has ended)."""
        return self.fuser.skipped

    def run(self) -> None:
        """Until the fusion queue is closed and empty, or this stage fails."""
        import open3d as o3d

        o3d.utility.set_max_threads(self.threads)
        last_partial = time.monotonic()
        try:
            while (item := self.to_fusion.get()) is not None:
                before = self._through()
                try:
                    self._fuse(item)
                except BaseException:
                    if self._through() == before:  # neither fused nor skipped
                        self.counters.drop(FAILED_FUSION)
                    raise
                partial = [output for output in self.outputs if output.wants_partial]
                if partial and time.monotonic() - last_partial >= self.partial_every_s:
                    last_partial = time.monotonic()
                    mesh = self.fuser.partial_mesh()
                    self.times.add("partial_map", (time.monotonic() - last_partial) * 1e3)
                    if mesh is not None:
                        for output in partial:
                            output.on_partial(self.fuser.open_state()[0], mesh)
        except BaseException as exc:
            self.control.fail(exc)
            self.counters.drop(FAILED_FUSION, len(self.to_fusion.abandon()))
        finally:
            self._close_last()

    def _fuse(self, item: Inferred) -> None:
        fused_before = self.fuser.fused
        start = time.perf_counter()
        closed = self.fuser.add(item.frame, item.prediction, item.T_world_cam)
        done_ns = time.monotonic_ns()
        item.stage_ms["fusion"] = (time.perf_counter() - start) * 1e3
        self.counters.fused(self.fuser.fused, FusionProgress(*self.fuser.open_state()))
        for chunk in closed:  # first: a failure below must not lose a closed chunk
            self.to_output.put(chunk)
        self.record.add(item.frame, item.T_world_cam)
        fused = self.fuser.fused > fused_before
        self.times.add_frame(item.stage_ms, (done_ns - item.t_received_ns) / 1e6,
                             done_ns / 1e9 if fused else None)  # fmt: skip
        for output in self.outputs:
            output.on_frame(item.frame, item.prediction, item.T_world_cam)

    def _through(self) -> int:
        """Frames the fuser has fused or skipped."""
        return self.fuser.fused + sum(len(frames) for frames in self.fuser.skipped.values())

    def _close_last(self) -> None:
        try:
            last = self.fuser.finish()
            if last is not None:
                self.to_output.put(last)
        except BaseException as exc:
            self.control.fail(exc)
        finally:
            self.to_output.close()
