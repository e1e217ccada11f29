"""The camera↔tracker offset of a recording where the camera moves, with the camera-side
signal taken from the *images*: pure maths on arrays (no files, no devices, no threads).

A `Recording` is what such an estimate needs: each frame's receipt time and sequence number and
its left image (grey), and every raw tracker sample (receipt, frame number, handle, pose or
none). Where one comes from is the business of the layers that do I/O: capture reads a
recorded session (`capture.session_offset`, ``arthromap sync offset SESSION``), `sync.sim_runs`
records the simulated rig (``arthromap sync offset --sim``).

`estimate_recording_offset` filters both streams' times with their clock models (camera by
sequence, tracker by frame number, as the `Synchronizer` does, but refitted over the whole
recording: `sync.clock.refit_offline`), computes the image-flow features of consecutive frames
and the sensor's smoothed body velocity, and runs `estimate_offset` with the vector score (see
`sync.temporal`). The result is the `Synchronizer.offset_ns` to use.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sync.clock import camera_clock, ndi_clock, refit_offline
from sync.temporal import OffsetEstimate, TemporalError, body_velocity, estimate_offset
from sync.temporal import image_flow_features as _flow


@dataclass(frozen=True, eq=False)
class Recording:
    """Frames (receipt `frame_t_ns`, `sequence`, `grey` images (N, H, W) uint8) and raw
    tracker samples in arrival order (`sample_t_ns`, `sample_frame`, `sample_handle`,
    `sample_valid`, `T_world_sensor` (M, 4, 4), NaN where not valid)."""

    frame_t_ns: np.ndarray
    sequence: np.ndarray
    grey: np.ndarray
    sample_t_ns: np.ndarray
    sample_frame: np.ndarray
    sample_handle: np.ndarray
    sample_valid: np.ndarray
    T_world_sensor: np.ndarray


@dataclass(frozen=True, eq=False)
class RecordingTimes:
    """The filtered times `estimate_recording_offset` used, for plots and scoring."""

    frame_t_ns: np.ndarray
    sample_t_ns: np.ndarray


def estimate_recording_offset(
    rec: Recording,
    *,
    handle: int | None = None,
    smooth_ns: float = 40e6,
    max_offset_ns: float = 200e6,
) -> tuple[OffsetEstimate, RecordingTimes]:
    """The camera↔tracker offset of `rec` from image flow against the sensor's body velocity
    (see the module docstring). `handle`: the sensor's tool (None: the first valid one)."""
    t_frames = refit_offline(rec.sequence, rec.frame_t_ns, camera_clock())
    t_samples = refit_offline(rec.sample_frame, rec.sample_t_ns, ndi_clock())
    if handle is None:
        valid_handles = rec.sample_handle[rec.sample_valid]
        if len(valid_handles) == 0:
            raise TemporalError("no valid tracker sample in the recording")
        handle = int(valid_handles[0])
    chosen = (rec.sample_handle == handle) & rec.sample_valid
    t_trk, T = t_samples[chosen], rec.T_world_sensor[chosen]
    keep = np.concatenate([[True], np.diff(t_trk) > 0])  # a repeated frame number: once
    order = np.argsort(t_frames, kind="stable")
    tc, features = _flow(t_frames[order], rec.grey[order])
    tt, velocity = body_velocity(t_trk[keep], T[keep], smooth_ns=smooth_ns)
    estimate = estimate_offset(tc, features, tt, velocity, max_offset_ns=max_offset_ns)
    return estimate, RecordingTimes(t_frames, t_samples)


__all__ = ["Recording", "RecordingTimes", "estimate_recording_offset"]
