"""Chunked fusion, as in the paper: frames are fused into one volume for a sweep of n frames,
and each closed chunk yields a `ChunkMap`.

A chunk is closed
- by **count**, once it has fused `max_frames` frames;
- by **motion**, when the next frame's camera is more than `max_travel_mm` from the chunk's
  first camera centre or looks more than `max_turn_deg` away from its first viewing direction
  (that frame starts the next chunk);
- by **capacity**, when the next frame's blocks would not fit in the volume (the memory bound,
  see `inference.fusion.volume`; that frame starts the next chunk);
- at the **end** of the input (`finish`).

A frame is skipped, and counted by reason (`inference.fusion.types.SKIP_REASONS`), when it has
no finite pose (``no_pose``), when less than `min_valid_depth` of its pixels have depth in
(0, depth_max] (``little_depth``), or when its pose is further from the last fused pose than
`max_step_mm` / `max_step_deg` per `frame_period_ns` of time between them (``pose_jump``;
the bound grows with the time since, so that a genuine relocation is accepted after a while),
or when its blocks outnumber the volume's capacity (``too_many_blocks``: it would not fit even
an empty volume; the chunk open at the time stays open).
A skipped frame is reported with the chunk open at the time, or else with the next one.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from inference.fusion.depth_gate import DepthGate
from inference.fusion.errors import FusionUsageError
from inference.fusion.types import (
    SKIP_REASONS,
    ChunkMap,
    LabelledGeometry,
    Prediction,
    RectifiedFrame,
)
from inference.fusion.volume import SemanticVolume, VolumeConfig

FRAME_PERIOD_NS = 40_000_000  # 25 fps


@dataclass(frozen=True)
class ChunkPolicy:
    """When chunks close and frames are skipped (see the module docstring); `min_observations`
    is how many frames must have seen a voxel for the map to keep it."""

    max_frames: int = 100
    max_travel_mm: float = 15.0
    max_turn_deg: float = 45.0
    min_valid_depth: float = 0.2
    max_step_mm: float = 5.0
    max_step_deg: float = 10.0
    frame_period_ns: int = FRAME_PERIOD_NS
    min_observations: int = 1

    def __post_init__(self) -> None:
        def check(name: str, ok: bool, wanted: str) -> None:
            if not ok:
                raise FusionUsageError(f"ChunkPolicy.{name} must be {wanted}, "
                                       f"got {getattr(self, name)!r}")  # fmt: skip

        check("max_frames", self.max_frames >= 1, ">= 1")
        for name in ("max_travel_mm", "max_turn_deg", "max_step_mm", "max_step_deg"):
            check(name, getattr(self, name) > 0, "> 0")
        check("min_valid_depth", 0 <= self.min_valid_depth <= 1, "in [0, 1]")
        check("frame_period_ns", self.frame_period_ns > 0, "> 0")
        check("min_observations", self.min_observations >= 1, ">= 1")


def _angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    cos = (np.trace(R_a.T @ R_b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def _view_turn_deg(T_a: np.ndarray, T_b: np.ndarray) -> float:
    """Angle between the optical axes (z) of two camera poses."""
    cos = float(np.dot(T_a[:3, 2], T_b[:3, 2]))
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


@dataclass
class _OpenChunk:
    volume: SemanticVolume
    frames: list[int] = field(default_factory=list)
    t_ns: list[int] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)
    skipped: dict[str, list[int]] = field(default_factory=dict)


class ChunkFuser:
    """Fuses `(RectifiedFrame, Prediction, T_world_cam)` triples into chunk maps.

    `add` returns the chunks it closed (none, one, or two when a chunk closed by motion or
    capacity and the next one by count at once), `finish` the last one. Over the whole run:
    `skipped` the indices of the skipped frames by reason, `fused` the number of frames fused,
    `integrate_ms` the time each fused frame took (blocks, TSDF and evidence), `extract_s` each
    chunk's mesh, `volume_bytes` the largest volume's buffers. Each chunk's volume counts
    labels, or sums log-probabilities when the chunk's first frame comes with `probs`. With a
    `gate` (`inference.fusion.depth_gate`: for network depth), each depth map goes through it
    first, and what it drops is neither fused nor counted as valid depth; the maps then keep
    what at least the gate's `min_observations` frames saw."""

    def __init__(self, volume: VolumeConfig | None = None, policy: ChunkPolicy | None = None,
                 gate: DepthGate | None = None) -> None:  # fmt: skip
        self.volume_config = volume or VolumeConfig()
        self.policy = policy or ChunkPolicy()
        self.gate = gate
        self._chunk: _OpenChunk | None = None
        self._pending_skips: dict[str, list[int]] = {}
        self._last_pose: np.ndarray | None = None
        self._last_t_ns: int | None = None
        self._next_index = 0
        self.skipped: dict[str, list[int]] = {reason: [] for reason in SKIP_REASONS}
        self.fused = 0
        self.volume_bytes = 0
        self.integrate_ms: list[float] = []
        self.extract_s: list[float] = []

    def add(self, frame: RectifiedFrame, prediction: Prediction,
            T_world_cam: np.ndarray | None) -> list[ChunkMap]:  # fmt: skip
        """Fuse one frame with the pose `T_world_cam` (rectified camera, or None); the chunks
        this closed."""
        if prediction.depth_mm.shape != frame.left.shape[:2]:
            raise FusionUsageError(f"frame {frame.index}: depth {prediction.depth_mm.shape} "
                                   f"and image {frame.left.shape[:2]} differ in size")  # fmt: skip
        if self.gate is not None:
            depth = self.gate.apply(prediction.depth_mm, frame.K, frame.baseline_mm)
            prediction = replace(prediction, depth_mm=depth)
        reason = self._skip_reason(frame, prediction, T_world_cam)
        if reason is not None:
            self._skip(reason, frame.index)
            return []
        assert T_world_cam is not None
        closed = []
        if self._chunk is not None and self._chunk.frames and self._moved_away(T_world_cam):
            closed.append(self._close("motion"))
        chunk = self._open(prediction)
        start = time.perf_counter()
        blocks = chunk.volume.blocks_for(prediction.depth_mm, frame.K, T_world_cam)
        if len(blocks) > chunk.volume.capacity:  # would not fit even an empty volume
            self._skip("too_many_blocks", frame.index)
            return closed
        if not chunk.volume.has_room(blocks):
            closed.append(self._close("capacity"))
            chunk = self._open(prediction)
            start = time.perf_counter()
        chunk.volume.integrate(blocks, prediction.depth_mm, frame.left, frame.K, T_world_cam,
                               labels=prediction.labels, probs=prediction.probs)  # fmt: skip
        self.integrate_ms.append((time.perf_counter() - start) * 1e3)
        chunk.frames.append(frame.index)
        chunk.t_ns.append(frame.t_ns)
        chunk.poses.append(np.asarray(T_world_cam, np.float64))
        self._last_pose, self._last_t_ns = chunk.poses[-1], frame.t_ns
        self.fused += 1
        if len(chunk.frames) >= self.policy.max_frames:
            closed.append(self._close("count"))
        return closed

    @property
    def min_observations(self) -> int:
        """How many frames must have seen a voxel for the maps to keep it: the policy's, or the
        gate's where that is more."""
        gated = 1 if self.gate is None else self.gate.min_observations
        return max(self.policy.min_observations, gated)

    def open_state(self) -> tuple[int, int, int, int]:
        """(index of the open chunk, or of the next one; frames fused into it; its volume's
        blocks in use; their capacity), for a status line. Call it from the fusing thread."""
        chunk = self._chunk
        if chunk is None:
            return self._next_index, 0, 0, 0
        return (self._next_index, len(chunk.frames), chunk.volume.active_blocks,
                chunk.volume.capacity)  # fmt: skip

    def partial_mesh(self) -> LabelledGeometry | None:
        """The open chunk's map so far (its volume is left as it is), or None when no chunk is
        open; as costly as closing one (marching cubes over the volume)."""
        if self._chunk is None or not self._chunk.frames:
            return None
        return self._chunk.volume.extract_mesh(self.min_observations)

    def finish(self) -> ChunkMap | None:
        """Close the open chunk (``end``); None when no frame is waiting."""
        return self._close("end") if self._chunk is not None and self._chunk.frames else None

    # ------------------------------------------------------------------------------ helpers
    def _skip_reason(self, frame: RectifiedFrame, prediction: Prediction,
                     T_world_cam: np.ndarray | None) -> str | None:  # fmt: skip
        p = self.policy
        if T_world_cam is None or not np.all(np.isfinite(T_world_cam)):
            return "no_pose"
        depth = prediction.depth_mm
        valid = np.count_nonzero((depth > 0) & (depth <= self.volume_config.depth_max_mm))
        if valid < p.min_valid_depth * depth.size:
            return "little_depth"
        if self._last_pose is not None and self._last_t_ns is not None:
            periods = max(1.0, abs(frame.t_ns - self._last_t_ns) / p.frame_period_ns)
            step_mm = float(np.linalg.norm(T_world_cam[:3, 3] - self._last_pose[:3, 3]))
            step_deg = _angle_deg(self._last_pose[:3, :3], T_world_cam[:3, :3])
            if step_mm > p.max_step_mm * periods or step_deg > p.max_step_deg * periods:
                return "pose_jump"
        return None

    def _skip(self, reason: str, index: int) -> None:
        self.skipped[reason].append(index)
        target = self._chunk.skipped if self._chunk is not None else self._pending_skips
        target.setdefault(reason, []).append(index)

    def _moved_away(self, T_world_cam: np.ndarray) -> bool:
        assert self._chunk is not None
        first = self._chunk.poses[0]
        travel = float(np.linalg.norm(T_world_cam[:3, 3] - first[:3, 3]))
        return (travel > self.policy.max_travel_mm
                or _view_turn_deg(first, T_world_cam) > self.policy.max_turn_deg)  # fmt: skip

    def _open(self, prediction: Prediction) -> _OpenChunk:
        evidence = "counts" if prediction.probs is None else "log_probs"
        if self._chunk is None:
            self._chunk = _OpenChunk(SemanticVolume(self.volume_config, evidence))
            self.volume_bytes = max(self.volume_bytes, self._chunk.volume.memory_bytes)
            self._chunk.skipped, self._pending_skips = self._pending_skips, {}
        elif self._chunk.volume.evidence != evidence:
            raise FusionUsageError(
                f"a prediction giving {evidence} evidence in a chunk of "
                f"{self._chunk.volume.evidence}: one source per run"
            )
        return self._chunk

    def _close(self, closed_by: str) -> ChunkMap:
        chunk = self._chunk
        assert chunk is not None and chunk.frames
        self._chunk = None
        start = time.perf_counter()
        mesh = chunk.volume.extract_mesh(self.min_observations)
        self.extract_s.append(time.perf_counter() - start)
        chunk_map = ChunkMap(
            index=self._next_index, mesh=mesh, frames=tuple(chunk.frames),
            t_ns=np.array(chunk.t_ns, np.int64), T_world_cam=np.array(chunk.poses),
            skipped={k: tuple(v) for k, v in chunk.skipped.items()}, closed_by=closed_by,
            voxel_mm=self.volume_config.voxel_mm,
        )  # fmt: skip
        self._next_index += 1
        return chunk_map
