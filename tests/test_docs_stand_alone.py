"""The repository's documentation stands alone (issue 21, item 19): nothing it tracks points at
files outside it (a `shared/` folder beside the clone, which a user who clones it lacks), and the
pages the README links are there."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# What a clone lacks: the design and style notes beside the repository (`DESIGN.md §8`,
# `DESIGN §11`, `STYLE.md habit 18`, `STYLE habit 10`) and anything under a `shared/` or
# `reference/` folder (`../shared/...`, `shared/reference/...`). None of these paths is tracked.
OUTSIDE = re.compile(
    r"\bDESIGN(?:\.md|\s*§)|\bSTYLE(?:\.md|\s+habits?\b)|(?<![\w.-])(?:shared|reference)/",
    re.IGNORECASE,
)


def tracked_text_files() -> list[Path]:
    """Every tracked file that is text (no NUL byte in it): sources, docs, the Makefile, model
    cards, configuration; images and models are left out."""
    names = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True,
                           check=True).stdout.decode().split("\0")  # fmt: skip
    paths = [ROOT / n for n in names if n and (ROOT / n).is_file()]
    return [p for p in paths if b"\0" not in p.read_bytes()]


def outside_references(paths: list[Path]) -> list[str]:
    return [
        f"{path.relative_to(ROOT)}:{number}: {line.strip()}"
        for path in paths
        for number, line in enumerate(
            path.read_text(encoding="utf-8", errors="replace").splitlines(), 1
        )
        if OUTSIDE.search(line)
    ]


def test_no_tracked_file_refers_to_files_outside_the_repository() -> None:
    this = Path(__file__).resolve()
    assert outside_references([p for p in tracked_text_files() if p.resolve() != this]) == []


def test_the_pattern_catches_the_forms_seen_and_spares_ordinary_words() -> None:
    for cited in ("(DESIGN.md §6)", "see design.md", "(DESIGN §11: ...)", "STYLE.md habit 18",
                  "STYLE habit 10", "../shared/DESIGN.md", "shared/reference/ndi.md",
                  "reference/paper.tex"):  # fmt: skip
        assert OUTSIDE.search(cited), cited
    for plain in ("a shared machine", "shared ids", "the design of the volume", "by reference",
                  "docs/measurements.md", "OpenCV's habits", "a style"):  # fmt: skip
        assert not OUTSIDE.search(plain), plain


def test_the_pages_the_readme_links_exist_and_state_the_conventions() -> None:
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    links = re.findall(r"\]\((docs/[^)#]+)\)", readme)
    assert {"docs/conventions.md", "docs/ndi-protocol.md", "docs/measurements.md"} <= set(links)
    assert [link for link in links if not (ROOT / link).is_file()] == []
    conventions = (ROOT / "docs" / "conventions.md").read_text(encoding="utf-8")
    for fact in ("time.monotonic_ns()", "`T_a_b`", "scalar-last", "BGR", "hw/classes.py"):
        assert fact in conventions, fact
    protocol = (ROOT / "docs" / "ndi-protocol.md").read_text(encoding="utf-8")
    for fact in ("0xA001", "C4 A5", "PHSR", "ERROR0C", "42 bytes valid"):
        assert fact in protocol, fact
    measurements = (ROOT / "docs" / "measurements.md").read_text(encoding="utf-8")
    for fact in ("≤ 0.75", "at most 40 ms", "1.5×", "0.63 px", "37 ms", "5 %"):
        assert fact in measurements, fact
