"""Evaluate refined maps against ground truth, beside the input's own error: ``idnrefine eval``.

    python examples/evaluate.py [WORKSPACE GROUND_TRUTH OUT]

GROUND_TRUTH is a posed folder with depth (any layout ``idnrefine mvs`` reads) or an output
workspace. Without arguments it uses the built-in demo scene, whose ground truth is exact.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from idnrefine.evaluation.evaluate import evaluate_scenes, format_table
from idnrefine.io.colmap import read_colmap
from idnrefine.io.posed import read_posed
from idnrefine.io.workspace import read_output_workspace
from idnrefine.options import RunOptions
from idnrefine.pipeline import run_colmap


def main(workspace: Path, ground_truth: Path, out: Path) -> dict:
    run_colmap(workspace, out, RunOptions(device="cpu"), input="dense")
    gt = read_posed(ground_truth)
    rows = {
        "input": evaluate_scenes(read_colmap(workspace, input="dense"), gt)["mean"],  # its valid pixels only
        "refined": evaluate_scenes(read_output_workspace(out), gt)["mean"],  # every pixel
    }
    print(format_table(rows))
    return rows


if __name__ == "__main__":
    if len(sys.argv) == 4:
        main(Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3]))
    else:
        from idnrefine.demo.scene import write_demo

        with tempfile.TemporaryDirectory() as tmp:
            ws, gt_dir, _ = write_demo(Path(tmp) / "demo")
            main(ws, gt_dir, Path(tmp) / "refined")
