"""The outputs' tests share the live tests' render cache (`live_cache`, rendered once per test
session whichever package asks first)."""

from __future__ import annotations

from tests.live.conftest import live_cache  # noqa: F401  (a fixture, found by name)
