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
