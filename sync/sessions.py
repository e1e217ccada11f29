"""Reading a recorded session for ``arthromap sync offset SESSION``: file I/O only; the
estimate itself is `sync.offset` (pure maths), which this module feeds.

`read_session` reads what an offset estimate needs from a session folder (DESIGN §6):
``frames.csv`` and ``left/NNNNNN.png`` (through `hw.endoscope.replay`, which owns them) and
``tracker.csv`` (the columns of `hw.ndi.console.CSV_COLUMNS`); `offset_session` estimates the
offset and returns the figures, and writes the diagnostics plot when asked.
"""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from sync.errors import SessionReadError
from sync.offset import Recording, estimate_recording_offset

TRACKER_CSV = "tracker.csv"


def read_tracker_csv(path: Path) -> tuple[np.ndarray, ...]:
    """tracker.csv (columns of `hw.ndi.console.CSV_COLUMNS`, as `arthromap tracker --csv` and
    the recorder write them): t_ns, frame, handle, valid, T_world_sensor. A last line torn by
    a crash (no newline) is ignored."""
    from hw.ndi.console import CSV_COLUMNS

    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise SessionReadError(f"{path}: cannot read: {exc}") from exc
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
        lines = lines[:-1]
    rows = list(csv.reader(lines))
    if not rows or tuple(rows[0]) != CSV_COLUMNS:
        raise SessionReadError(f"{path}: header must be {','.join(CSV_COLUMNS)}")
    n = len(rows) - 1
    t_ns, frame, handle = (np.zeros(n, np.int64) for _ in range(3))
    valid = np.zeros(n, bool)
    T = np.full((n, 4, 4), np.nan)
    for i, row in enumerate(rows[1:]):
        line = i + 2
        if len(row) != len(CSV_COLUMNS):
            raise SessionReadError(f"{path}: line {line} has {len(row)} fields, "
                                   f"expected {len(CSV_COLUMNS)}")  # fmt: skip
        try:
            handle[i], t_ns[i], frame[i] = int(row[0], 16), int(row[1]), int(row[2])
            valid[i] = row[3] == "VALID"
            if valid[i]:
                q = [float(v) for v in row[6:10]]
                p = [float(v) for v in row[10:13]]
                T[i] = np.eye(4)
                T[i, :3, :3] = Rotation.from_quat(q).as_matrix()
                T[i, :3, 3] = p
        except ValueError as exc:
            raise SessionReadError(f"{path}: line {line}: {exc}") from exc
    return t_ns, frame, handle, valid, T


def read_session(session: str | Path) -> Recording:
    """A recorded session's frames (frames.csv, left/NNNNNN.png) and tracker.csv."""
    from hw.endoscope.errors import EndoscopeReplayError
    from hw.endoscope.replay import image_path, load_image, read_frames_csv

    session = Path(session)
    try:
        records = read_frames_csv(session)
        grey = np.stack([
            cv2.cvtColor(load_image(image_path(session, "left", r.index)), cv2.COLOR_BGR2GRAY)
            for r in records
        ]) if records else np.zeros((0, 1, 1), np.uint8)  # fmt: skip
    except EndoscopeReplayError as exc:
        raise SessionReadError(str(exc)) from exc
    t_ns, frame, handle, valid, T = read_tracker_csv(session / TRACKER_CSV)
    return Recording(
        frame_t_ns=np.array([r.t_ns for r in records], np.int64),
        sequence=np.array([r.sequence for r in records], np.int64),
        grey=grey,
        sample_t_ns=t_ns,
        sample_frame=frame,
        sample_handle=handle,
        sample_valid=valid,
        T_world_sensor=T,
    )


def offset_session(session: str | Path, *, plot: str | None = None) -> dict:
    """Estimate the offset of the session at `session`; the figures (JSON-ready: offset and
    its uncertainty in ms). `plot`: also write the diagnostics PNG there."""
    rec = read_session(session)
    est, times = estimate_recording_offset(rec)
    out = {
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


__all__ = ["SessionReadError", "offset_session", "read_session", "read_tracker_csv"]
