"""Which of the repository's modules a pattern occurs in (for tests that hold one owner per
concept)."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("arthromap", "hw", "sync", "capture", "inference")


def modules_matching(pattern: re.Pattern[str], packages: tuple[str, ...] = PACKAGES) -> list[str]:
    """The paths (relative to the repository, sorted) of the packages' .py files where
    `pattern` occurs."""
    return sorted(
        str(path.relative_to(ROOT))
        for package in packages
        for path in (ROOT / package).rglob("*.py")
        if pattern.search(path.read_text(encoding="utf-8"))
    )
