"""onnxruntime sessions configured for this kind of machine: a few cores shared by several
sessions (depth, seg and pose run one after the other for every frame).

- ``intra_op_num_threads``: the caller's, default :func:`default_threads` (the cores this process
  may use); ``inter_op_num_threads`` 1 (the graphs are chains, nothing to run side by side);
- graph optimisation ``ORT_ENABLE_ALL`` (done when the session is made, on this machine);
- ``session.intra_op.allow_spinning = 0``: idle threads sleep instead of spinning, so the
  sessions do not steal each other's cores (measured: 387 → 265 ms for three nets on 2 cores);
- ``CUDAExecutionProvider`` first when this onnxruntime has it, then the CPU.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import onnxruntime as ort

CUDA = "CUDAExecutionProvider"
CPU = "CPUExecutionProvider"


def default_threads() -> int:
    """The number of cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def default_providers() -> list[str]:
    """CUDA first when available, then the CPU."""
    return [CUDA, CPU] if CUDA in ort.get_available_providers() else [CPU]


def session_options(threads: int | None = None) -> ort.SessionOptions:
    """The options of every session (see module); `threads`: intra-op threads (>= 1)."""
    threads = default_threads() if threads is None else threads
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return options


def create_session(
    model: bytes | str,
    *,
    threads: int | None = None,
    providers: Sequence[str] | None = None,
) -> ort.InferenceSession:
    """A session over `model` (serialised ONNX bytes or a path). onnxruntime's own exceptions
    pass through: `inference.runtime.models` turns them into errors naming the file."""
    return ort.InferenceSession(
        model,
        session_options(threads),
        providers=list(default_providers() if providers is None else providers),
    )
