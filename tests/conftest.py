"""Command-line options shared by the test tiers; the grouping of tests for parallel runs
(`make test` runs three pytest-xdist workers with ``--dist loadgroup``); one OpenMP thread per
process; and a check that no test leaves a thread running that would keep the interpreter from
exiting."""

from __future__ import annotations

import os
import threading
from concurrent.futures.thread import _worker as _pool_worker
from pathlib import Path

import pytest

# One OpenMP thread per process (torch, Open3D), set before any test module imports them, and
# inherited by the commands the tests start: with two workers on two cores, each library's
# pool of two threads spins on a core the other worker needs (run after run at 21:51 and 21:56:
# the suite took 474 s of CPU and 299 s with one thread, 517 s and 323 s with two).
os.environ.setdefault("OMP_NUM_THREADS", "1")

TESTS = Path(__file__).resolve().parent
# Fixtures that record, render or train (seconds to a minute each): a test using one is `slow`,
# so `make test-fast` runs none of them. Keyed by package: fixture names are local to it.
SLOW_FIXTURES = {
    "calibration": frozenset({"session", "outcome", "sim_folder"}),  # 38 rendered board views
    "inference": frozenset({"printed_sessions", "cadaver_sessions", "trained_runs"}),
    "live": frozenset({"live_cache", "recorded_sessions"}),  # 100 rendered frames; 2 recordings
    "fusion": frozenset({"no_truth_session", "gap_session"}),  # 40 and 60 rendered knee frames
    "sim": frozenset({"run", "knee_frames"}),  # the rig through the real drivers; knee renders
}
# Costly fixtures built once per xdist worker (recorded sessions, trained runs, exported
# models, the live render cache), by package, and the xdist group of the tests that use them:
# a group's tests run on one worker, so each fixture is built once (tests/outputs uses the
# live tests' render cache). A test that uses none of them runs in its file's own group, on
# whichever worker is free.
SHARED_FIXTURES = {
    "calibration": ("calibration", SLOW_FIXTURES["calibration"]),
    "export": ("export", frozenset({"checkpoints", "exported"})),
    "fusion": ("fusion", SLOW_FIXTURES["fusion"]),
    "inference": ("inference", SLOW_FIXTURES["inference"]),
    "live": ("live", SLOW_FIXTURES["live"]),
    "outputs": ("live", frozenset({"live_cache"})),
}


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--ndi-port",
        default=None,
        help="serial port of a real NDI Aurora: runs the hardware tier of tests/ndi",
    )
    parser.addoption(
        "--camera",
        action="append",
        default=None,
        metavar="/dev/videoN",
        help="a real V4L2 stereo camera (once for a packed device, twice for left and right): "
        "runs the hardware tier of tests/endoscope",
    )


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """`slow` on the tests that use a `SLOW_FIXTURES` fixture; the xdist group of their
    `SHARED_FIXTURES` on those that use one, else one group per test file."""
    xdist = config.pluginmanager.hasplugin("xdist")
    for item in items:
        path = Path(str(item.fspath)).resolve().relative_to(TESTS)
        package = path.parts[0]
        fixtures = set(getattr(item, "fixturenames", ()))  # with the fixtures they use
        if SLOW_FIXTURES.get(package, frozenset()) & fixtures:
            item.add_marker(pytest.mark.slow)
        if xdist:
            group, shared = SHARED_FIXTURES.get(package, ("", frozenset()))
            group = group if shared & fixtures else path.as_posix()
            item.add_marker(pytest.mark.xdist_group(group))


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """Fail the run, naming them, when non-daemon threads outlive the tests: they would hang
    the exit of pytest (and CI) with every test passed. A `ThreadPoolExecutor`'s idle workers
    do not (the interpreter shuts the pools down at exit): they are left out."""
    left = [t.name for t in threading.enumerate()
            if t.is_alive() and not t.daemon and t is not threading.main_thread()
            and getattr(t, "_target", None) is not _pool_worker]  # fmt: skip
    if left:
        session.config.get_terminal_writer().line(
            f"threads still running after the tests (a missing close()?): {', '.join(left)}",
            red=True,
        )
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
