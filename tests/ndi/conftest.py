"""Fixtures: simulated Aurora instances on real pseudo-terminals."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest

from hw.ndi.sim import FaultRates, SimulatedAurora
from hw.ndi.sim_model import ModelConfig, default_tools


@pytest.fixture
def make_sim() -> Iterator[Callable[..., SimulatedAurora]]:
    """Start simulators (stopped at the end of the test); `tools` is a count or SimTools."""
    started: list[SimulatedAurora] = []

    def make(tools=1, faults: FaultRates | None = None, **config) -> SimulatedAurora:
        config["tools"] = default_tools(tools) if isinstance(tools, int) else tuple(tools)
        sim = SimulatedAurora(ModelConfig(**config), faults, record_sent=True).start()
        started.append(sim)
        return sim

    yield make
    for sim in started:
        sim.stop()
