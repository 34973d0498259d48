"""Refine a COLMAP workspace from Python: what ``idnrefine colmap WORKSPACE -o OUT`` does.

    python examples/refine_colmap.py [WORKSPACE] [OUT]

Without arguments it writes the built-in demo scene (a small COLMAP workspace with noisy, holed
depth maps) to a temporary folder and refines that.
"""

from __future__ import annotations

import dataclasses
import sys
import tempfile
from pathlib import Path

from idnrefine.options import RUN_SOLVER, RunOptions
from idnrefine.pipeline import run_colmap


def main(workspace: Path, out: Path) -> dict:
    # every option has one documented default (idnrefine/options.py); change only what you need
    options = RunOptions(
        device="cpu",  # "auto" picks CUDA when torch sees one
        formats=("png", "npy"),  # extra copies beside the COLMAP .bin maps
        solver=dataclasses.replace(RUN_SOLVER, iterations=10),
    )
    summary = run_colmap(workspace, out, options, input="dense")
    print(
        f"refined {len(summary['refined'])} views, coverage "
        f"{summary['coverage_before']:.1%} -> {summary['coverage_after']:.1%}; maps in {out / 'stereo'}"
    )
    return summary


if __name__ == "__main__":
    if len(sys.argv) == 3:
        main(Path(sys.argv[1]), Path(sys.argv[2]))
    else:
        from idnrefine.demo.scene import write_demo

        with tempfile.TemporaryDirectory() as tmp:
            ws, _, _ = write_demo(Path(tmp) / "demo")
            main(ws, Path(tmp) / "refined")
