"""What the outputs' tests feed the outputs: frames, predictions, chunk maps and tool samples
as the live pipeline hands them over, with values that change from one to the next."""

from __future__ import annotations

import collections
import socket
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from hw.ndi.replies import HandleStatus
from hw.ndi.sample import ToolSample
from inference.fusion.types import ChunkMap, LabelledGeometry, Prediction, RectifiedFrame

SIZE = 64  # pixels a side: small frames, the same code path as 256²
K = np.array([[40.0, 0.0, 31.5], [0.0, 40.0, 31.5], [0.0, 0.0, 1.0]])
T0_NS = 1_234_567_890_123  # a host time (ns), as time.monotonic_ns() gives


def pose(k: int) -> np.ndarray:
    """A 4×4 T_world_cam (mm), different for each `k`, a hundred mm from the origin."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.1 * k, -0.05, 0.3]).as_matrix()
    T[:3, 3] = [101.2345678 + k, -55.5 - 0.25 * k, 12.0625 + k / 3]
    return T


def frame_and_prediction(k: int, size: int = SIZE) -> tuple[RectifiedFrame, Prediction]:
    """Frame `k` (host time T0 + k·40 ms) with random images, depth (mm) and labels."""
    rng = np.random.default_rng(k)
    frame = RectifiedFrame(t_ns=T0_NS + k * 40_000_000, index=k,
                           left=rng.integers(0, 256, (size, size, 3), np.uint8),
                           right=rng.integers(0, 256, (size, size, 3), np.uint8), K=K,
                           baseline_mm=1.52, T_world_cam=pose(k))  # fmt: skip
    prediction = Prediction(depth_mm=rng.uniform(0, 60, (size, size)).astype(np.float32),
                            labels=rng.integers(0, 5, (size, size), np.uint8))  # fmt: skip
    return frame, prediction


def mesh(seed: int, vertices: int = 500) -> LabelledGeometry:
    """A random labelled mesh of `vertices` vertices (world mm) and twice as many triangles."""
    rng = np.random.default_rng(1000 + seed)
    return LabelledGeometry(
        rng.uniform(-30, 30, (vertices, 3)).astype(np.float32),
        rng.integers(0, 5, vertices, np.uint8),
        rng.integers(0, 256, (vertices, 3), np.uint8),
        triangles=rng.integers(0, vertices, (2 * vertices, 3), np.int32),
    )


def chunk(index: int, frames: range) -> ChunkMap:
    """Chunk map `index` over `frames` (their host times and poses), with a random mesh."""
    ks = list(frames)
    return ChunkMap(index=index, mesh=mesh(index), frames=tuple(ks),
                    t_ns=np.array([T0_NS + k * 40_000_000 for k in ks], np.int64),
                    T_world_cam=np.stack([pose(k) for k in ks]), skipped={}, closed_by="count",
                    voxel_mm=0.25)  # fmt: skip


def tool_sample(handle: int, k: int, valid: bool = True) -> ToolSample:
    """Tool `handle` at tracker frame `k` (25 ms apart), its pose `pose(k)` when valid."""
    x, y, z, w = Rotation.from_matrix(pose(k)[:3, :3]).as_quat()
    return ToolSample(handle=handle, t_ns=T0_NS + k * 25_000_000, frame=k,
                      status=HandleStatus.VALID if valid else HandleStatus.MISSING,
                      port_status=0, system_status=0,
                      rotation_xyzw=(x, y, z, w) if valid else None,
                      translation_mm=tuple(pose(k)[:3, 3]) if valid else None,
                      error_mm=0.1 if valid else None)  # fmt: skip


def free_port() -> int:
    """A TCP port free on 127.0.0.1 just now."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def read_recording(path: Path) -> dict[str, list[dict]]:
    """Each entity's rows in the rerun recording `path` (read back with the SDK's
    `rerun.chunk.RrdReader`), by host time (ns; static rows have none)."""
    import pyarrow as pa
    import rerun as rr

    rows = collections.defaultdict(list)
    for chunk_ in rr.chunk.RrdReader(path).stream():
        batch = pa.Table.from_batches([chunk_.to_record_batch()])
        if "host_time" in batch.column_names:  # a duration: as ns
            at = batch.column_names.index("host_time")
            batch = batch.set_column(at, "host_time", batch["host_time"].cast(pa.int64()))
        rows[chunk_.entity_path].extend(batch.to_pylist())
    for entity_rows in rows.values():
        entity_rows.sort(key=lambda row: row.get("host_time") or 0)
    return dict(rows)
