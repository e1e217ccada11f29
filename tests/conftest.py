"""Command-line options shared by the test tiers, and a check that no test leaves a thread
running that would keep the interpreter from exiting."""

from __future__ import annotations

import threading

import pytest


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--ndi-port",
        default=None,
        help="serial port of a real NDI Aurora: runs the hardware tier of tests/ndi",
    )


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
