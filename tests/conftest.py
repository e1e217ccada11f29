"""Command-line options shared by the test tiers."""

from __future__ import annotations

import pytest


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--ndi-port",
        default=None,
        help="serial port of a real NDI Aurora: runs the hardware tier of tests/ndi",
    )
