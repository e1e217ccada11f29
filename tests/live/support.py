"""Helpers of the live tests: the accounting check, a slow observer, and `live --config` on
the real drivers (the Aurora simulator's pty, a fake V4L2 kernel)."""

from __future__ import annotations

import functools
import time
from pathlib import Path

from capture.calib_files import write_rig_truth
from hw.endoscope.fake_v4l2 import FakeCamera, FakeV4L2
from hw.ndi.sim import SimulatedAurora
from hw.sim.rig import SimulatedRig
from inference.live.pipeline import LiveConfig
from inference.live.run import run_live
from inference.runtime.frame_nets import FrameNets
from tests.capture.support import image


def accounting_holds(figures: dict) -> None:
    """Every frame received is accounted for (`inference.live.counters`): synchronised; then
    inferred, skipped (busy) at the one skip point or let go by a failed stage; then fused,
    skipped by fusion by reason, or let go by a failed stage."""
    frames, dropped = figures["frames"], figures["dropped"]
    assert frames["frames_synced"] == frames["frames_received"]
    assert (frames["frames_inferred"] + dropped.get("busy", 0)
            + dropped.get("failed_inference", 0) == frames["frames_synced"])  # fmt: skip
    skipped = sum(figures["fusion_skipped"].values())
    assert (frames["frames_fused"] + skipped + dropped.get("failed_fusion", 0)
            == frames["frames_inferred"])  # fmt: skip
    assert figures["accounting"]["balanced"]


class SlowNets:
    """The shipped networks, with `delay_s` more per frame: a pipeline slower than the camera."""

    def __init__(self, nets: FrameNets, delay_s: float) -> None:
        self.nets, self.delay_s = nets, delay_s

    def __call__(self, left, right=None, *, motion: bool = True):
        time.sleep(self.delay_s)
        return self.nets(left, right, motion=motion)

    def pair_motion(self, left_a, left_b, depth_a_mm=None):
        time.sleep(self.delay_s)
        return self.nets.pair_motion(left_a, left_b, depth_a_mm)

    def __getattr__(self, name):
        return getattr(self.nets, name)


def sbs_frame(n: int, width: int, height: int):
    """Side-by-side frame `n` of a one-second loop: a camera's frames cost its driver nothing,
    and the fake kernel makes them in the capture thread, so they are made once."""
    return _loop_frame(n % 25, width, height)


@functools.lru_cache(maxsize=25)
def _loop_frame(n: int, width: int, height: int):
    import numpy as np

    left = image(n, height)
    return np.concatenate([left, np.roll(left, 3, axis=1)], axis=1)[:, :width]


class SlowObserver:
    """A live output that holds the fusion stage `seconds` a frame (outputs must not: this one
    keeps frames waiting between inference and fusion), counting the frames it saw."""

    name, wants_partial = "slow", False

    def __init__(self, seconds: float) -> None:
        self.seconds, self.frames = seconds, 0

    def on_sample(self, sample) -> None:
        pass

    def on_frame(self, frame, prediction, T_world_cam) -> None:
        self.frames += 1
        time.sleep(self.seconds)

    def on_partial(self, chunk_index, mesh) -> None:
        pass

    def on_chunk(self, chunk) -> None:
        pass

    def close(self) -> dict:
        return {"frames": self.frames}


def real_rig_run(tmp_path: Path, camera: FakeCamera, outputs=(),
                 config: LiveConfig | None = None) -> dict:  # fmt: skip
    """`live --config` on the real drivers: the Aurora simulator's pty and a fake V4L2 kernel
    with a side-by-side MJPG camera; `outputs` watch the run (`config`: 20 s, a 3 s stall
    bound)."""
    calibration = write_rig_truth(tmp_path / "calib", SimulatedRig().truth)
    kernel = FakeV4L2([camera], realtime=True)
    with SimulatedAurora() as aurora:
        rig_file = tmp_path / "rig.toml"
        rig_file.write_text(
            f'[tracker]\nport = "{aurora.path}"\n\n[camera]\n'
            f'devices = ["{camera.path}"]\nsize = [768, 384]\n',
            encoding="utf-8",
        )
        config = config or LiveConfig(seconds=20.0, stall_s=3.0)
        return run_live(tmp_path / "run", config, rig_file=rig_file, calibration_dir=calibration,
                        syscalls=kernel, status=None, progress=None, outputs=outputs)  # fmt: skip
