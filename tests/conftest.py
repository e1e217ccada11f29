"""Command-line options shared by the test tiers; the grouping of tests for parallel runs
(`make test` runs two pytest-xdist workers with ``--dist loadgroup``); and a check that no test
leaves a thread running that would keep the interpreter from exiting."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
# Packages whose conftest builds costly session fixtures (rendered calibration views, recorded
# sessions, trained runs): their tests run on one worker, so the fixtures are built once.
SHARED_FIXTURE_PACKAGES = frozenset({"calibration", "export", "fusion", "inference"})


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--ndi-port",
        default=None,
        help="serial port of a real NDI Aurora: runs the hardware tier of tests/ndi",
    )


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """One xdist group per test file, or per package for `SHARED_FIXTURE_PACKAGES`."""
    if not config.pluginmanager.hasplugin("xdist"):
        return
    for item in items:
        path = Path(str(item.fspath)).resolve().relative_to(TESTS)
        group = path.parts[0] if path.parts[0] in SHARED_FIXTURE_PACKAGES else path.as_posix()
        item.add_marker(pytest.mark.xdist_group(group))


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """Fail the run, naming them, when non-daemon threads outlive the tests: they would hang
    the exit of pytest (and CI) with every test passed."""
    left = [t.name for t in threading.enumerate()
            if t.is_alive() and not t.daemon and t is not threading.main_thread()]  # fmt: skip
    if left:
        session.config.get_terminal_writer().line(
            f"threads still running after the tests (a missing close()?): {', '.join(left)}",
            red=True,
        )
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
