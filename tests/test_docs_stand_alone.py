"""The repository's documentation stands alone (issue 21, item 19): nothing it tracks points at
files outside it (a `shared/` folder beside the clone, which a user who clones it lacks), and the
pages the README links are there."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# `../shared/...`, `shared/reference/...`: a folder beside the repository, not in it.
OUTSIDE = re.compile(r"(?<![\w/.-])(?:\.\./)*shared/(?:reference/|DESIGN|STYLE)|\.\./shared/")


def tracked_text_files() -> list[Path]:
    names = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                           check=True).stdout.split()  # fmt: skip
    suffixes = {".py", ".md", ".toml", ".txt", ".cfg", ".yaml", ".yml", ""}
    return [ROOT / n for n in names if Path(n).suffix in suffixes and (ROOT / n).is_file()]


def test_no_tracked_file_refers_to_files_outside_the_repository() -> None:
    this = Path(__file__).resolve()
    found = [
        f"{path.relative_to(ROOT)}:{number}: {line.strip()}"
        for path in tracked_text_files()
        if path.resolve() != this
        for number, line in enumerate(
            path.read_text(encoding="utf-8", errors="replace").splitlines(), 1
        )
        if OUTSIDE.search(line)
    ]
    assert found == []


def test_the_pages_the_readme_links_exist_and_state_the_conventions() -> None:
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    links = re.findall(r"\]\((docs/[^)#]+)\)", readme)
    assert {"docs/conventions.md", "docs/ndi-protocol.md"} <= set(links)
    assert [link for link in links if not (ROOT / link).is_file()] == []
    conventions = (ROOT / "docs" / "conventions.md").read_text(encoding="utf-8")
    for fact in ("time.monotonic_ns()", "`T_a_b`", "scalar-last", "BGR", "hw/classes.py"):
        assert fact in conventions, fact
    protocol = (ROOT / "docs" / "ndi-protocol.md").read_text(encoding="utf-8")
    for fact in ("0xA001", "C4 A5", "PHSR", "ERROR0C", "42 bytes valid"):
        assert fact in protocol, fact
