"""sync's maths modules do no I/O and start no threads (`docs/conventions.md`, Layers): importing
them loads no simulator, driver or heavy library; their source imports none, even lazily; only
the command layer imports the module that drives devices; and no module of sync imports capture
(whose session files it never reads) or inference."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MATHS = ("buffer", "check", "clock", "interpolate", "offset", "synchronizer", "temporal")
# what a maths module must not load: simulators, device drivers, heavy libraries, upper layers
DEVICE_CODE = ("hw.sim", "hw.ndi.tracker", "hw.ndi.sim", "hw.ndi.sim_process", "hw.ndi.console",
               "hw.endoscope.sim", "hw.endoscope.v4l2", "serial", "open3d", "torch",
               "onnxruntime", "capture", "inference", "sync.sim_runs")  # fmt: skip
IO_AND_THREADS = ("threading", "time", "os", "pathlib", "csv", "subprocess", "multiprocessing",
                  "socket", "select", "queue")  # fmt: skip
DRIVING_LAYER = ("sync.sim_runs",)


def _under(name: str, prefixes: tuple[str, ...]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def _imports(path: Path) -> set[str]:
    """Every module `path` imports, at the top or inside functions."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names)
    return names


def test_importing_the_maths_loads_no_device_code_and_starts_no_thread() -> None:
    modules = ", ".join(f"sync.{m}" for m in MATHS)
    code = ("import json, sys, threading\n"
            "before = threading.active_count()\n"
            f"import {modules}\n"
            "print(json.dumps({'rig': 'hw.sim.rig' in sys.modules, "
            "'open3d': 'open3d' in sys.modules, 'modules': sorted(sys.modules), "
            "'threads': threading.active_count() - before}))")  # fmt: skip
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                          text=True, check=True, timeout=120)  # fmt: skip
    loaded = json.loads(done.stdout)
    assert not loaded["rig"] and not loaded["open3d"]
    assert [m for m in loaded["modules"] if _under(m, DEVICE_CODE)] == []
    assert loaded["threads"] == 0


def test_the_maths_sources_import_no_io_threads_or_devices() -> None:
    for name in MATHS:
        imported = _imports(ROOT / "sync" / f"{name}.py")
        bad = sorted(m for m in imported if _under(m, DEVICE_CODE + IO_AND_THREADS))
        assert bad == [], f"sync/{name}.py imports {bad}"


def test_only_the_command_layer_imports_the_driving_modules() -> None:
    for path in sorted((ROOT / "sync").glob("*.py")):
        imported = _imports(path)
        assert not any(_under(m, ("capture", "inference")) for m in imported), path.name
        if path.stem != "cli" and f"sync.{path.stem}" not in DRIVING_LAYER:
            driving = sorted(m for m in imported if _under(m, DRIVING_LAYER))
            assert driving == [], f"sync/{path.name} imports {driving}"
