"""The camera↔tracker offset of a recorded session, for ``arthromap sync offset SESSION``: the
session read with capture's own readers (`capture.layout`: frames.csv, the left frames,
tracker.csv) into a `sync.offset.Recording`, and the estimate made by the pure maths of
`sync.offset.estimate_recording_offset`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from capture import layout
from sync.offset import Recording, estimate_recording_offset


def read_recording(session: str | Path) -> Recording:
    """What an offset estimate needs of the session at `session`: each frame's receipt time
    (ns), sequence number and left image (grey), and every raw tracker sample. A missing or
    malformed file is a `SessionFormatError` naming it."""
    session = Path(session)
    frames = layout.read_frames_csv(session)
    tracker = layout.read_tracker_csv(session)
    grey = [cv2.cvtColor(layout.read_frame_image(session, "left", f.index), cv2.COLOR_BGR2GRAY)
            for f in frames]  # fmt: skip
    return Recording(
        frame_t_ns=np.array([f.t_ns for f in frames], np.int64),
        sequence=np.array([f.sequence for f in frames], np.int64),
        grey=np.stack(grey) if grey else np.zeros((0, 1, 1), np.uint8),
        sample_t_ns=tracker.t_ns,
        sample_frame=tracker.frame,
        sample_handle=tracker.handle,
        sample_valid=tracker.valid,
        T_world_sensor=tracker.T_world_sensor,
    )


def offset_session(session: str | Path, *, plot: str | None = None) -> dict[str, Any]:
    """Estimate the offset of the session at `session`; the figures (JSON-ready: the offset
    and its uncertainty in ms, the correlation). `plot`: also write the diagnostics PNG
    there."""
    rec = read_recording(session)
    est, times = estimate_recording_offset(rec)
    out: dict[str, Any] = {
        "session": str(session),
        "frames": len(rec.frame_t_ns),
        "tracker_samples": len(rec.sample_t_ns),
        "offset_ms": round(est.offset_ns / 1e6, 4),
        "uncertainty_ms": round(est.uncertainty_ns / 1e6, 4),
        "correlation": round(est.correlation, 4),
    }
    if plot is not None:
        from sync.diagnostics import plot_diagnostics, residuals

        streams = [
            residuals("tracker", rec.sample_t_ns, times.sample_t_ns),
            residuals("camera", rec.frame_t_ns, times.frame_t_ns),
        ]
        out["plot"] = str(plot_diagnostics(plot, streams, est, title=f"sync offset {session}",
                                           signal="image flow vs body velocity"))  # fmt: skip
    return out
