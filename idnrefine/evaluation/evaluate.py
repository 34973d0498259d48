"""Evaluate an output workspace (or any Scene with depth) against ground truth, view by view."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from idnrefine.errors import IdnError
from idnrefine.evaluation.metrics import aggregate, evaluate_view
from idnrefine.io.atomic import write_text_atomic
from idnrefine.records import Scene, View

#: columns of the printed table: (key, header, format)
TABLE = (
    ("abs_rel", "AbsRel", "{:.4f}"),
    ("abs_diff", "AbsDiff", "{:.4f}"),
    ("sq_rel", "SqRel", "{:.4f}"),
    ("rmse", "RMSE", "{:.4f}"),
    ("rmse_log", "RMSElog", "{:.4f}"),
    ("delta1", "d<1.25", "{:.3f}"),
    ("delta2", "d<1.25²", "{:.3f}"),
    ("delta3", "d<1.25³", "{:.3f}"),
    ("completeness", "complete", "{:.3f}"),
    ("normal_mean", "n-mean°", "{:.2f}"),
    ("normal_median", "n-med°", "{:.2f}"),
    ("normal_11", "<11.25°", "{:.1f}"),
    ("normal_22", "<22.5°", "{:.1f}"),
    ("normal_30", "<30°", "{:.1f}"),
)


def _gt_depth(v: View) -> np.ndarray | None:
    return v.gt_depth if v.gt_depth is not None else v.depth


def _match(pred: Scene, gt: Scene) -> list[tuple[View, View]]:
    by_name = {v.name: v for v in gt.views}
    by_stem = {Path(v.name).stem: v for v in gt.views}
    pairs = []
    for p in pred.views:
        g = by_name.get(p.name) or by_stem.get(Path(p.name).stem)
        if g is not None and _gt_depth(g) is not None:
            pairs.append((p, g))
    return pairs


def _resize_nearest(a: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    if a.shape[:2] == hw:
        return a
    return cv2.resize(a, (hw[1], hw[0]), interpolation=cv2.INTER_NEAREST)


def evaluate_scenes(pred: Scene, gt: Scene, *, align: bool = False, mask: Scene | None = None) -> dict:
    """Metrics per matched view and their mean.

    Args:
        pred: views with ``depth`` (and ``normal``).
        gt: views with ``gt_depth`` (else ``depth``) and optionally ``normal`` (exact normals).
        align: median scale alignment per view (up-to-scale predictions).
        mask: optionally evaluate only where this scene's views have depth (e.g. the input's
            valid pixels, to compare refined and raw on the same pixels).
    Returns:
        ``{"views": {name: metrics}, "mean": metrics, "matched": n}``.
    Raises:
        IdnError: no view names in common.
    """
    pairs = _match(pred, gt)
    if not pairs:
        raise IdnError("no view of the prediction matches a ground-truth view with depth (names differ?)", gt.root)
    masks = {v.name: v.depth for v in mask.views} if mask is not None else {}
    per_view = {}
    for p, g in pairs:
        gd = _gt_depth(g)
        assert gd is not None  # _match keeps only views with depth
        hw = gd.shape[:2]
        pd = _resize_nearest(p.depth, hw) if p.depth is not None else np.zeros(hw, np.float32)
        pn = _resize_nearest(p.normal, hw) if p.normal is not None else None
        if (m0 := masks.get(p.name)) is not None:
            m = _resize_nearest(m0, hw)
            gd = np.where(np.isfinite(m) & (m > 0), gd, 0)
        # ground-truth normals where the scene has them (an output workspace, the demo), else from depth
        gn = _resize_nearest(g.normal, hw) if g.normal is not None else None
        per_view[p.name] = evaluate_view(pd, gd, K=g.K, pred_normal=pn, gt_normal=gn, align=align)
    return {"views": per_view, "mean": aggregate(per_view.values()), "matched": len(pairs)}


def read_ground_truth(path: str | Path) -> Scene:
    """Ground truth from any posed layout (``read_posed``) or an output workspace of ours."""
    from idnrefine.io.posed import read_posed
    from idnrefine.io.workspace import read_output_workspace

    path = Path(path)
    if not path.is_dir():
        raise IdnError("ground-truth folder not found", path)
    try:
        return read_posed(path)
    except IdnError as posed_error:
        try:
            return read_output_workspace(path)
        except IdnError:
            raise posed_error from None


def format_table(rows: dict[str, dict[str, float]]) -> str:
    """A plain-text table: one row per label, the paper's metrics as columns."""
    keys = [k for k, _, _ in TABLE if any(k in r for r in rows.values())]
    heads = {k: h for k, h, _ in TABLE}
    fmts = {k: f for k, _, f in TABLE}
    label_w = max([len(l) for l in rows] + [4])
    cells = {
        l: [("-" if (v := r.get(k, math.nan)) is None or not math.isfinite(v) else fmts[k].format(v)) for k in keys]
        for l, r in rows.items()
    }
    widths = [max(len(heads[k]), *(len(c[i]) for c in cells.values())) for i, k in enumerate(keys)]
    line = " ".join([" " * label_w] + [heads[k].rjust(w) for k, w in zip(keys, widths)])
    out = [line]
    for l, c in cells.items():
        out.append(" ".join([l.ljust(label_w)] + [x.rjust(w) for x, w in zip(c, widths)]))
    return "\n".join(out)


#: the commands whose output workspaces ``eval`` writes its JSON into by default
OWN_OUTPUT_COMMANDS = ("colmap", "refine", "mvs")


def default_json_path(pred: str | Path) -> Path | None:
    """``PRED/eval.json`` when ``pred`` is an output workspace of ``idnrefine colmap`` / ``refine`` / ``mvs``
    (its ``summary.json`` says so), else None: any COLMAP dense workspace reads as a prediction,
    and someone's input must not be written into."""
    from idnrefine.io.workspace import WorkspaceLayout

    summary = WorkspaceLayout(pred).read_summary()
    if summary is not None and summary.get("command") in OWN_OUTPUT_COMMANDS:
        return Path(pred) / "eval.json"
    return None


def evaluate_workspace(
    pred: str | Path,
    gt: str | Path,
    *,
    align: bool = False,
    json_path: str | Path | None = None,
    images: Sequence[str] | None = None,
) -> dict:
    """``idnrefine eval``: an output workspace of ours against ground truth; writes JSON.

    Args:
        pred: an output workspace (``read_output_workspace``).
        gt: a posed folder (any ``read_posed`` layout) or another output workspace.
        align: median scale alignment per view.
        json_path: where to write the result; default :func:`default_json_path` (``PRED/eval.json``
            for our own output workspaces, else nothing is written).
    Returns:
        the result of :func:`evaluate_scenes` plus the paths (``json``: None when none was written).
    """
    from idnrefine.io.workspace import read_output_workspace

    pred = Path(pred)
    if not pred.is_dir():
        raise IdnError("prediction folder not found", pred)
    ps = read_output_workspace(pred, images=images)
    gs = read_ground_truth(gt)
    res = evaluate_scenes(ps, gs, align=align)
    target = Path(json_path) if json_path is not None else default_json_path(pred)
    res.update(prediction=str(pred), ground_truth=str(gt), align=align, json=None if target is None else str(target))
    if target is not None:
        write_text_atomic(target, json.dumps(res, indent=2, default=float))
    return res
