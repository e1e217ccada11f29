"""`ToolSample`: one tool's measurement as the driver delivers it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hw.ndi.replies import HandleRecord, HandleStatus, PortStatus


@dataclass(frozen=True, slots=True)
class ToolSample:
    """One tool at one tracker frame.

    Times: `t_ns` is the host's `time.monotonic_ns()` when the reply carrying the sample was
    received; `frame` is the device's own frame counter (u32, 40 Hz on an Aurora), the clock
    `sync` fits host time against. Pose: `T_world_sensor` maps points from the sensor frame to
    the field generator's (world) frame, mm; the quaternion is stored scalar-last (x, y, z, w)
    as in scipy and TUM, converted from the wire's scalar-first order. `rotation_xyzw`,
    `translation_mm` and `error_mm` are None unless `status` is VALID.
    """

    handle: int
    t_ns: int
    frame: int
    status: HandleStatus
    port_status: int
    system_status: int
    rotation_xyzw: tuple[float, float, float, float] | None
    translation_mm: tuple[float, float, float] | None
    error_mm: float | None

    @classmethod
    def from_record(cls, record: HandleRecord, t_ns: int, system_status: int) -> ToolSample:
        """From a decoded BX/TX handle record (not DISABLED: those carry no frame)."""
        rotation = None
        if record.rotation_wxyz is not None:
            w, x, y, z = record.rotation_wxyz
            rotation = (x, y, z, w)
        assert record.frame is not None and record.port_status is not None
        return cls(
            handle=record.handle,
            t_ns=t_ns,
            frame=record.frame,
            status=record.status,
            port_status=record.port_status,
            system_status=system_status,
            rotation_xyzw=rotation,
            translation_mm=record.translation_mm,
            error_mm=record.error_mm,
        )

    @property
    def valid(self) -> bool:
        return self.status is HandleStatus.VALID

    @property
    def out_of_volume(self) -> bool:
        return bool(self.port_status & PortStatus.OUT_OF_VOLUME)

    @property
    def T_world_sensor(self) -> np.ndarray | None:
        """The pose as a 4×4 float64 transform (mm), or None when the tool is not VALID."""
        if self.rotation_xyzw is None or self.translation_mm is None:
            return None
        x, y, z, w = self.rotation_xyzw
        norm = np.sqrt(x * x + y * y + z * z + w * w)
        x, y, z, w = x / norm, y / norm, z / norm, w / norm
        pose = np.eye(4)
        pose[:3, :3] = [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
        pose[:3, 3] = self.translation_mm
        return pose
