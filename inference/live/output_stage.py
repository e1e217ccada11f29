"""The live output stage (`OutputStage`), in a thread of its own: each closed chunk's files
(`chunk_written`: the PLY maps, cheap), the outputs' `on_chunk`, and for a simulated run its
frames' true depth and poses spilled to `truth_dir` for scoring after the run; then its mesh
and that depth are let go, so that a long run's memory stays flat. It owns the list of written
chunks and counts them.

Pictures and scores wait for the end of the run (`inference.live.report.finish_chunks`):
Open3D's ray casting holds the interpreter lock for hundreds of ms, which would stall every
stage (and the simulated camera) if done now.

A chunk that fails (its files, an output, its truth) fails the run, and the next chunks are
still written: a failed run keeps every chunk it can.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from inference.fusion.run_record import RunRecord, WrittenChunk
from inference.fusion.types import ChunkMap, LabelledGeometry
from inference.live.control import RunControl
from inference.live.counters import LiveCounters
from inference.live.handoff import Handoff

_NO_MESH = LabelledGeometry(np.zeros((0, 3), np.float32), np.zeros(0, np.uint8),
                            np.zeros((0, 3), np.uint8))  # fmt: skip


class OutputStage:
    """See the module docstring. `record`: the fusion stage's (read for the chunks' truth)."""

    def __init__(self, to_output: Handoff[ChunkMap], *,
                 chunk_written: Callable[[ChunkMap], WrittenChunk], record: RunRecord,
                 counters: LiveCounters, control: RunControl, outputs: Sequence[Any] = (),
                 truth_dir: Path | None = None) -> None:  # fmt: skip
        self.to_output, self.chunk_written, self.record = to_output, chunk_written, record
        self.counters, self.control, self.outputs = counters, control, tuple(outputs)
        self.truth_dir = truth_dir
        self.chunks: list[WrittenChunk] = []
        self.truth_files: dict[int, Path] = {}  # chunk index → its frames' truth, for scoring

    def run(self) -> None:
        """Until the fusion stage closes the queue."""
        while (chunk := self.to_output.get()) is not None:
            try:
                self._write(chunk)
            except Exception as exc:
                self.control.fail(exc)

    def _write(self, chunk: ChunkMap) -> None:
        written = self.chunk_written(chunk)
        self.chunks.append(written)
        self.counters.chunk_done()
        try:
            for output in self.outputs:
                output.on_chunk(chunk)
            if self.truth_dir is not None:
                depth, poses = self.record.truth_of(chunk.frames)
                if poses:
                    path = self.truth_dir / f"chunk_{chunk.index:03d}.npz"
                    np.savez(path, depth_mm=np.stack(depth), T_world_cam=np.stack(poses))
                    self.truth_files[chunk.index] = path
        finally:
            self.record.forget_depth(chunk.frames)
            written.mesh = _NO_MESH
