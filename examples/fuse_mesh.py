"""Refine a workspace, then fuse it into a mesh: ``idnrefine colmap`` followed by ``idnrefine fuse``.

    python examples/fuse_mesh.py [WORKSPACE] [OUT]

Without arguments it uses the built-in demo scene in a temporary folder.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from idnrefine.fusion.tsdf import fuse_workspace
from idnrefine.options import RunOptions
from idnrefine.pipeline import run_colmap


def main(workspace: Path, out: Path) -> dict:
    run_colmap(workspace, out / "refined", RunOptions(device="cpu"))
    # voxel size and truncation default to the scene's scale; skip pixels the solver barely trusts
    fusion = fuse_workspace(out / "refined", out / "mesh.ply", min_confidence=0.2, device="cpu")
    print(f"mesh {out / 'mesh.ply'}: {fusion['vertices']} vertices, {fusion['triangles']} triangles")
    return fusion


if __name__ == "__main__":
    if len(sys.argv) == 3:
        main(Path(sys.argv[1]), Path(sys.argv[2]))
    else:
        from idnrefine.demo.scene import write_demo

        with tempfile.TemporaryDirectory() as tmp:
            ws, _, _ = write_demo(Path(tmp) / "demo")
            main(ws, Path(tmp))
