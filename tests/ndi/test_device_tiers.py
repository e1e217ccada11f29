"""One test class, two tiers: the simulated Aurora over a pty, and a real Aurora when
``--ndi-port PATH`` is given (without it the hardware tier is skipped, visibly)."""

from __future__ import annotations

import collections
from collections.abc import Iterator

import pytest

from hw.ndi.replies import HandleStatus
from hw.ndi.sim import SimulatedAurora
from hw.ndi.sim_model import ModelConfig, default_tools
from hw.ndi.tracker import Tracker, TrackerConfig
from tests.ndi.support import collect, stop_and_drain


@pytest.fixture(params=["simulated", pytest.param("hardware", marks=pytest.mark.hardware)])
def aurora_port(request: pytest.FixtureRequest) -> Iterator[str]:
    if request.param == "hardware":
        port = request.config.getoption("--ndi-port")
        if port is None:
            pytest.skip("hardware tier: no --ndi-port given")
        yield port
        return
    with SimulatedAurora(ModelConfig(tools=default_tools(2))) as sim:
        yield sim.path


class TestAnyAurora:
    def test_lists_tools_and_tracks_at_40_hz(self, aurora_port: str) -> None:
        with Tracker(aurora_port, TrackerConfig(reset_timeout_s=15.0)) as tracker:
            assert tracker.api_revision.startswith("D.")
            assert tracker.tools and all(tool.info is not None for tool in tracker.tools)
            samples = stop_and_drain(tracker, collect(tracker, 100, timeout_s=30))
        by_handle = collections.defaultdict(list)
        for sample in samples:
            by_handle[sample.handle].append(sample)
        for handle_samples in by_handle.values():
            times = [s.t_ns for s in handle_samples]
            assert times == sorted(times)
            span_s = (handle_samples[-1].frame - handle_samples[0].frame) / 40
            rate = (len(handle_samples) + tracker.stats.lost / len(by_handle) - 1) / span_s
            assert 39 < rate < 41  # every frame number accounted for at the Aurora's rate
            host_span_s = (times[-1] - times[0]) / 1e9
            assert abs(host_span_s - span_s) < 0.1  # the device clock and host clock agree
        assert all(s.status in HandleStatus for s in samples)

    def test_close_leaves_the_device_ready_for_the_next_session(self, aurora_port: str) -> None:
        with Tracker(aurora_port) as first:
            collect(first, 5)
        with Tracker(aurora_port) as second:  # no break needed: close restored 9600
            collect(second, 5)
        assert second.stats.resets == 0
