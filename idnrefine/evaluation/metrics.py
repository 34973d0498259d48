"""The paper's depth and normal metrics (Zhao et al. 2021, Tables 1-3; Eigen et al. for depth).

Depth metrics are computed where both ground truth and prediction are valid; completeness (the
share of ground-truth pixels with a prediction) is reported separately so that a sparse map cannot
look good by predicting little. Normal errors are angles in degrees between unit vectors.
All functions take numpy arrays (the io boundary) and return plain floats.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np
import torch

from idnrefine import geometry

DEPTH_KEYS = ("abs_rel", "abs_diff", "sq_rel", "rmse", "rmse_log", "delta1", "delta2", "delta3", "completeness")
NORMAL_KEYS = ("normal_mean", "normal_median", "normal_11", "normal_22", "normal_30")


def _valid(d: np.ndarray) -> np.ndarray:
    return np.isfinite(d) & (d > 0)


def median_scale(pred: np.ndarray, gt: np.ndarray) -> float:
    """Scale ``s`` with ``median(s * pred) == median(gt)`` on pixels where both are valid (1 if none)."""
    m = _valid(pred) & _valid(gt)
    if not m.any():
        return 1.0
    return float(np.median(gt[m]) / np.median(pred[m]))


def depth_metrics(
    pred: np.ndarray, gt: np.ndarray, *, align: bool = False, min_depth: float = 0.0, max_depth: float = math.inf
) -> dict[str, float]:
    """Depth errors of ``pred`` against ``gt``.

    Args:
        pred, gt: ``(H, W)`` depth; 0 / non-finite = missing.
        align: multiply ``pred`` by :func:`median_scale` first (for up-to-scale predictions).
        min_depth, max_depth: ground truth outside this range is ignored.
    Returns:
        ``abs_rel`` mean |p-g|/g, ``abs_diff`` mean |p-g|, ``sq_rel`` mean (p-g)²/g, ``rmse``,
        ``rmse_log`` sqrt mean (log p - log g)², ``delta1..3`` share with max(p/g, g/p) < 1.25^k,
        ``completeness`` share of ground-truth pixels with a prediction, ``pixels`` evaluated,
        ``scale`` applied. Errors are NaN where nothing can be evaluated.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"prediction {pred.shape} and ground truth {gt.shape} differ in shape")
    g_ok = _valid(gt) & (gt >= min_depth) & (gt <= max_depth)
    s = median_scale(pred, np.where(g_ok, gt, 0)) if align else 1.0
    p = pred * s
    m = g_ok & _valid(p)
    n_gt = int(g_ok.sum())
    out: dict[str, float] = {
        "completeness": float(m.sum() / n_gt) if n_gt else math.nan,
        "pixels": float(m.sum()),
        "scale": s,
    }
    if not m.any():
        out.update({k: math.nan for k in DEPTH_KEYS if k != "completeness"})
        return out
    pv, gv = p[m], gt[m]
    diff = pv - gv
    ratio = np.maximum(pv / gv, gv / pv)
    out.update(
        {
            "abs_rel": float(np.mean(np.abs(diff) / gv)),
            "abs_diff": float(np.mean(np.abs(diff))),
            "sq_rel": float(np.mean(diff**2 / gv)),
            "rmse": float(np.sqrt(np.mean(diff**2))),
            "rmse_log": float(np.sqrt(np.mean((np.log(pv) - np.log(gv)) ** 2))),
            "delta1": float(np.mean(ratio < 1.25)),
            "delta2": float(np.mean(ratio < 1.25**2)),
            "delta3": float(np.mean(ratio < 1.25**3)),
        }
    )
    return out


def normal_angles(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Angle in degrees between ``(H, W, 3)`` normal maps; NaN where either is not a unit vector."""
    p = np.asarray(pred, dtype=np.float64)
    g = np.asarray(gt, dtype=np.float64)
    np_ = np.linalg.norm(p, axis=-1)
    ng = np.linalg.norm(g, axis=-1)
    ok = np.isfinite(np_) & np.isfinite(ng) & (np_ > 0.5) & (ng > 0.5)
    cos = (p * g).sum(-1) / np.where(ok, np_ * ng, 1.0)
    ang = np.rad2deg(np.arccos(np.clip(cos, -1.0, 1.0)))
    return np.where(ok, ang, np.nan)


def normal_metrics(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> dict[str, float]:
    """Normal errors: mean and median angle (degrees), % of pixels under 11.25, 22.5 and 30 degrees.

    Args:
        pred, gt: ``(H, W, 3)`` normals; mask: optional ``(H, W)`` bool of pixels to evaluate.
    """
    ang = normal_angles(pred, gt)
    ok = np.isfinite(ang) if mask is None else np.isfinite(ang) & mask
    a = ang[ok]
    if a.size == 0:
        return {k: math.nan for k in NORMAL_KEYS}
    return {
        "normal_mean": float(a.mean()),
        "normal_median": float(np.median(a)),
        "normal_11": float(100.0 * np.mean(a < 11.25)),
        "normal_22": float(100.0 * np.mean(a < 22.5)),
        "normal_30": float(100.0 * np.mean(a < 30.0)),
    }


def gt_normals_from_depth(gt_depth: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth normals by plane fitting on ground-truth depth (geometry.normals_from_depth).

    Returns:
        ``(H, W, 3)`` normals and an ``(H, W)`` bool mask of pixels where the fit was well supported
        (most of the neighbourhood had depth: avoids judging against fits across holes).
    """
    d = torch.as_tensor(np.ascontiguousarray(gt_depth), dtype=torch.float64)[None, None]
    Kt = torch.as_tensor(np.asarray(K), dtype=torch.float64)[None]
    n, support = geometry.normals_from_depth(torch.nan_to_num(d, nan=0.0), Kt, offsets=(1, 2))
    n = geometry.face_camera(n, Kt)  # the slope fit returns back-facing normals where n_z > 0
    return n[0].permute(1, 2, 0).numpy().astype(np.float32), (support[0, 0] > 0.9).numpy() & _valid(gt_depth)


def evaluate_view(
    pred_depth: np.ndarray,
    gt_depth: np.ndarray,
    *,
    K: np.ndarray | None = None,
    pred_normal: np.ndarray | None = None,
    gt_normal: np.ndarray | None = None,
    align: bool = False,
) -> dict[str, float]:
    """Depth metrics plus, where a predicted normal is given, normal metrics.

    Ground-truth normals come from ``gt_normal`` or, with ``K``, from the ground-truth depth.
    Normals are evaluated where ground truth is valid and the prediction has depth.
    """
    out = depth_metrics(pred_depth, gt_depth, align=align)
    if pred_normal is not None:
        mask = _valid(gt_depth) & _valid(pred_depth)
        if gt_normal is None and K is not None:
            gt_normal, ok = gt_normals_from_depth(gt_depth, K)
            mask &= ok
        if gt_normal is not None:
            out.update(normal_metrics(pred_normal, gt_normal, mask))
    return out


def aggregate(per_view: Iterable[dict[str, float]]) -> dict[str, float]:
    """Mean over views of each metric, weighting depth metrics by evaluated pixels.

    Completeness is averaged per view; NaNs are skipped.
    """
    rows = list(per_view)
    out: dict[str, float] = {}
    if not rows:
        return out
    keys = [k for k in rows[0] if k not in ("pixels", "scale")]
    w = np.array([r.get("pixels", 1.0) for r in rows], dtype=np.float64)
    for k in keys:
        v = np.array([r.get(k, math.nan) for r in rows], dtype=np.float64)
        ok = np.isfinite(v)
        if not ok.any():
            out[k] = math.nan
        elif k == "completeness" or k.startswith("normal_"):
            out[k] = float(v[ok].mean())
        else:
            ww = w[ok]
            out[k] = float((v[ok] * ww).sum() / ww.sum()) if ww.sum() > 0 else float(v[ok].mean())
    out["views"] = float(len(rows))
    return out
