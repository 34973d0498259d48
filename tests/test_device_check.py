"""``benchmarks/device_check.py``, the prepared GPU run of issue 16, keeps working: its dry run on the CPU
(tiny sizes) completes every step, so a session that is lent a GPU spends its minutes measuring."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_device_check_dry_run_completes_every_step(tmp_path):
    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE")
    env.pop("TRITON_INTERPRET", None)  # the interpreter's agreement step is tests/test_fast_triton.py's
    r = subprocess.run(
        [
            sys.executable,
            str(ROOT / "benchmarks" / "device_check.py"),
            "--out",
            str(tmp_path / "out"),
            "--device",
            "cpu",
            "--quick",
            "--root",
            str(tmp_path / "ws"),
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    data = json.loads((tmp_path / "out" / "device_check.json").read_text())
    assert set(data) == {
        "Device",
        "Triton against the torch reference",
        "Per iteration and peak memory",
        "Whole default solve",
        "idnrefine colmap per view",
    }
    for name, step in data.items():
        assert "error" not in step, (name, step)
    assert data["Per iteration and peak memory"]["64x48:fast"]["ms_per_iteration"] > 0
    assert data["Whole default solve"]["sparse"]["levels"] > 1
    assert set(data["idnrefine colmap per view"]["views"]) == {"3", "5"}
    md = (tmp_path / "out" / "device_check.md").read_text()
    assert "| 64x48 | torch |" in md and "failed" not in md
