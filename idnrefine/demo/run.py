"""``idnrefine demo``: build the demo scene, refine it, fuse it, evaluate it against the truth."""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path

from idnrefine.io.atomic import write_text_atomic
from idnrefine.options import RunOptions

Progress = Callable[[str, int, int], None]


def run_demo(
    root: str | Path = "idnrefine-demo",
    *,
    seed: int = 0,
    options: RunOptions | None = None,
    device: str | None = None,
    progress: Progress | None = None,
) -> dict:
    """Build the scene under ``root``, run ``colmap`` and ``fuse`` on it and evaluate.

    Layout: ``root/colmap`` (input COLMAP workspace), ``root/ground-truth`` (idn layout),
    ``root/refined`` (output workspace, previews in ``previews/``), ``root/mesh.ply`` (+ ``.json``),
    ``root/demo.json`` (this summary).

    ``options`` are the refinement's (``idnrefine colmap``'s); ``device`` overrides theirs.

    Returns:
        summary with the paths, the refinement summary, the fusion summary and the evaluation
        rows ``input`` (raw noisy maps, on their valid pixels), ``refined`` (all pixels) and
        ``refined@input`` (refined, on the input's valid pixels: the like-for-like comparison).
    """
    from idnrefine.demo.scene import write_demo
    from idnrefine.evaluation.evaluate import evaluate_scenes
    from idnrefine.fusion.tsdf import fuse_workspace
    from idnrefine.io.colmap import read_colmap
    from idnrefine.io.posed import read_posed
    from idnrefine.io.workspace import read_output_workspace
    from idnrefine.pipeline import run_colmap

    t0 = time.perf_counter()
    root = Path(root)
    say = progress or (lambda stage, done, total: None)
    say("scene", 0, 1)
    ws, gt_dir, demo = write_demo(root, seed=seed)
    say("scene", 1, 1)
    refined = root / "refined"
    opts = dataclasses.replace(options or RunOptions(), overwrite=True)
    if device is not None:
        opts = dataclasses.replace(opts, device=device)
    run = run_colmap(ws, refined, opts, input="dense", progress=progress)
    mesh = root / "mesh.ply"
    fusion = fuse_workspace(refined, mesh, device=opts.device, progress=progress)
    say("eval", 0, 1)
    gt = read_posed(gt_dir)
    for v in gt.views:  # the idn layout keeps no normals; the demo knows them exactly
        v.normal = demo.gt_normals.get(v.name)
    raw = read_colmap(ws, input="dense")
    out = read_output_workspace(refined)
    rows = {
        "input": evaluate_scenes(raw, gt)["mean"],
        "refined": evaluate_scenes(out, gt)["mean"],
        "refined@input": evaluate_scenes(out, gt, mask=raw)["mean"],
    }
    say("eval", 1, 1)
    summary = {
        "root": str(root),
        "workspace": str(ws),
        "ground_truth": str(gt_dir),
        "refined": str(refined),
        "previews": str(refined / "previews"),
        "mesh": str(mesh),
        "eval": rows,
        "refine": {k: v for k, v in run.items() if k != "per_view"},
        "fusion": fusion,
        "seconds": round(time.perf_counter() - t0, 2),
    }
    write_text_atomic(root / "demo.json", json.dumps(summary, indent=2, default=float))
    return summary
