"""A recording from real devices never loads the simulated rig (`hw.sim.rig`, the knee phantom,
Open3D), torch nor scipy.spatial: importing `capture.rig_record`, ``arthromap record --config X
--help`` and the start of a ``record --config`` recording are checked in a fresh interpreter by
the modules it has loaded (what makes them start in well under a second), not by a clock."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from capture.calib_files import write_rig_truth
from capture.manifest import read_manifest
from hw.sim.rig import SimulatedRig

ROOT = Path(__file__).resolve().parents[2]
HEAVY = ("open3d", "hw.sim.rig", "hw.sim.phantom", "hw.sim.render", "capture.sim_record",
         "torch", "scipy.spatial")  # fmt: skip


def heavy_loaded(code: str) -> list[str]:
    """The `HEAVY` modules loaded after running `code` in a fresh interpreter."""
    report = f"\nimport json, sys\nprint(json.dumps([m for m in {HEAVY!r} if m in sys.modules]))"
    result = subprocess.run([sys.executable, "-c", code + report], cwd=ROOT, capture_output=True,
                            text=True, env={**os.environ, "PYTHONPATH": str(ROOT)},
                            timeout=120)  # fmt: skip
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout.splitlines()[-1])


def test_the_real_rig_recording_imports_no_simulator():
    assert heavy_loaded("import capture.rig_record") == []


def test_record_config_help_loads_no_simulator():
    code = ("import contextlib\nfrom arthromap.cli import main\n"
            "with contextlib.suppress(SystemExit), contextlib.redirect_stdout(None):\n"
            "    main(['record', '--config', 'rig.toml', '--help'])")  # fmt: skip
    assert heavy_loaded(code) == []


def test_a_device_recording_starts_without_the_simulator(tmp_path):
    calib = write_rig_truth(tmp_path / "calib", SimulatedRig().truth)
    rig = tmp_path / "rig.toml"
    rig.write_text(f'[tracker]\nport = "{tmp_path / "no-tracker"}"\n'
                   '[camera]\ndevices = ["/dev/video0"]\n')  # fmt: skip
    out = tmp_path / "session"
    code = ("from arthromap.cli import main\n"
            f"assert main(['record', '--config', {str(rig)!r}, '--calib', {str(calib)!r}, "
            f"'--out', {str(out)!r}, '--no-fsync']) == 1")  # fmt: skip
    assert heavy_loaded(code) == []
    manifest = read_manifest(out)  # the recorder was open before the tracker failed to connect
    assert manifest.state == "interrupted" and "no-tracker" in manifest.reason
