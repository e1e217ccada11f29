"""``arthromap record`` in a process of its own, for the tests that stop it with a signal.

``python -m tests.capture.stopped_recorder sim OUT CALIB SECONDS`` records the simulated rig
(the Aurora in its own process, the real driver and synchroniser) with cheap frames that take
`RENDER_S` each, so that the planned frames take far longer than the test waits;
``... config OUT CALIB [SECONDS]`` records ``--config`` devices: a `SimulatedAurora` on a pty
(the real NDI driver) and a `FakeV4L2` side-by-side camera at 25 fps (the real V4L2 source),
until Ctrl-C without SECONDS. Both go through `capture.record_cli.run_record`, as the command
does, and exit with its status.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from arthromap.cli import build_parser
from capture.record_cli import run_record
from hw.endoscope.fake_v4l2 import FakeCamera, FakeFormat, FakeV4L2
from hw.ndi.sim import SimulatedAurora
from hw.sim.motion import SweepMotion
from hw.sim.render import RenderedStereo, RenderedView
from hw.sim.rig import RigConfig, SimulatedRig
from tests.capture.support import image

RENDER_S = 0.05


class CheapRenderer:
    """Textured 384×384 frames with flat truth, `RENDER_S` a pair."""

    def render(self, T_world_cam: np.ndarray) -> RenderedStereo:
        time.sleep(RENDER_S)
        left = image(int(T_world_cam[0, 3] * 100))
        depth = np.full(left.shape[:2], 40.0, np.float32)
        labels = np.ones(left.shape[:2], np.uint8)
        return RenderedStereo(RenderedView(left, depth, labels, T_world_cam),
                              RenderedView(np.roll(left, 3, axis=1), depth, labels, T_world_cam),
                              T_world_cam)  # fmt: skip


def sbs_frame(n: int, width: int, height: int) -> np.ndarray:
    left = image(n, height)
    return np.concatenate([left, np.roll(left, 3, axis=1)], axis=1)[:, :width]


def record_sim(out: str, calib: str, seconds: str) -> int:
    def make_rig(config: RigConfig) -> SimulatedRig:
        return SimulatedRig(config, trajectory=SweepMotion(), renderer=CheapRenderer())

    argv = ["record", "--sim", "--seconds", seconds, "--calib", calib, "--out", out, "--no-fsync"]
    return run_record(build_parser().parse_args(argv), make_rig=make_rig)


def record_config(out: str, calib: str, seconds: str | None) -> int:
    camera = FakeCamera("/dev/video0", formats=(FakeFormat("MJPG", ((768, 384),), (25,)),),
                        frame_source=sbs_frame)  # fmt: skip
    with SimulatedAurora() as aurora:
        rig = Path(out).with_name("rig.toml")
        rig.write_text(f'[tracker]\nport = "{aurora.path}"\nsensor_handle = "first"\n'
                       '[camera]\ndevices = ["/dev/video0"]\n')  # fmt: skip
        argv = ["record", "--config", str(rig), "--calib", calib, "--out", out, "--no-fsync"]
        argv += [] if seconds is None else ["--seconds", seconds]
        return run_record(build_parser().parse_args(argv),
                          syscalls=FakeV4L2([camera], realtime=True))  # fmt: skip


if __name__ == "__main__":
    kind, *args = sys.argv[1:]
    if kind == "sim":
        sys.exit(record_sim(*args))
    sys.exit(record_config(args[0], args[1], args[2] if len(args) > 2 else None))
