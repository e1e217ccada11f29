"""The live tests' shared render cache: the simulated camera's frames of `SIM` (the default
`arthromap live --sim` rig), rendered once per test session (tests/outputs uses it too)."""

from __future__ import annotations

import math

import pytest

from hw.sim.render_cache import RenderCache
from hw.sim.rig import RigConfig
from inference.live.devices import START_MARGIN_S

SIM = RigConfig(look="cadaver", motion="sweep", speed_mm_s=10.0)
LONGEST_S = 3.0  # the longest simulated run of the tests (Ctrl-C stops it after about 1 s)


@pytest.fixture(scope="session")
def live_cache(tmp_path_factory):
    # one folder per session (per xdist worker), whichever package's conftest asks first:
    # tests/outputs imports this fixture, and `RenderCache.ensure` reuses what is there
    root = tmp_path_factory.getbasetemp() / "render-cache"
    first = math.ceil(START_MARGIN_S * SIM.fps)
    RenderCache.ensure(SIM, first, round(LONGEST_S * SIM.fps), root, progress=None).close()
    return root


@pytest.fixture(scope="session")
def recorded_sessions(tmp_path_factory):
    """Two short recordings of the simulated cadaver knee through the real drivers
    (``arthromap record --sim``; ~0.2 s a rendered stereo pair): 1.2 s (30 frames) each, with
    truth and ``--no-truth`` (as a real rig records it). {"truth": ..., "no_truth":
    ...}."""
    from arthromap.cli import main
    from capture.calib_files import write_rig_truth
    from hw.sim.rig import SimulatedRig

    root = tmp_path_factory.mktemp("recorded")
    calib = write_rig_truth(root / "calib", SimulatedRig().truth)
    sessions = {}
    for name, seconds, extra in (("truth", "1.2", []), ("no_truth", "1.2", ["--no-truth"])):
        out = sessions[name] = root / name
        code = main(["record", "--sim", "--look", "cadaver", "--seconds", seconds, *extra,
                     "--calib", str(calib), "--out", str(out), "--no-fsync"])  # fmt: skip
        assert code == 0, name
    return sessions
