"""The two forwarder threads of a rig loop (recording, live mapping): each device's arrivals
put on one queue in arrival order, as ``(kind, item, truth)``: ``("frame", StereoFrame,
truth or None)``, ``("sample", ToolSample, None)``, ``("end", None, None)`` when the camera's
stream ends, ``("error", exception, None)`` when a device fails. Each forwarder returns once
`stop` is set (within its read time-out)."""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from typing import Any

from hw.endoscope.errors import EndoscopeEndOfStream, EndoscopeTimeoutError
from hw.endoscope.source import StereoFrame, StereoSource

Arrival = tuple[str, Any, Any]


Truth = Callable[[StereoSource, StereoFrame], Any]


def forward_frames(camera: StereoSource, events: queue.Queue[Arrival], stop: threading.Event,
                   truth: Truth | None = None) -> None:  # fmt: skip
    """Put each frame of `camera` on `events` with `truth(camera, frame)` (the simulator's
    ground truth, fetched as it arrives), then ``end``; a failure as ``error``."""
    try:
        while not stop.is_set():
            try:
                frame = camera.read(timeout=0.2)
            except EndoscopeTimeoutError:
                continue
            except EndoscopeEndOfStream:
                break
            events.put(("frame", frame, None if truth is None else truth(camera, frame)))
        events.put(("end", None, None))
    except BaseException as exc:
        events.put(("error", exc, None))


def forward_samples(tracker: Any, events: queue.Queue[Arrival], stop: threading.Event) -> None:
    """Put each sample of `tracker` (anything with ``get(timeout)``: a `hw.ndi.tracker.Tracker`
    or its `hw.ndi.driver_process.TrackerProcess`) on `events`; a failure as ``error``."""
    try:
        while not stop.is_set():
            sample = tracker.get(timeout=0.1)
            if sample is not None:
                events.put(("sample", sample, None))
    except BaseException as exc:
        events.put(("error", exc, None))
