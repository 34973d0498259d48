"""Which source views to check a target view against.

With sparse points (any COLMAP model) we score pairs as COLMAP's ``patch_match_stereo`` does: the
number of 3D points both images observe whose triangulation angle (the angle between the two
viewing rays at the point) is at least ``min_angle_deg``. Shared points mean overlap; the angle
means the pair has a baseline, so depth errors show up as disagreement (a pair with no baseline
agrees with every depth and makes geometric consistency meaningless).

Without points (posed folders) we sample the target's frustum at a few depths, project the samples
into each candidate and score ``overlap * angle_term``: the share of samples the candidate sees, and
0 below the minimum triangulation angle (at the median depth).
"""

from __future__ import annotations

import numpy as np

from idnrefine.geometry import camera_to_world, world_to_camera
from idnrefine.records import Scene, View


def _centres(views: list[View]) -> np.ndarray:
    return np.stack([v.center for v in views]).astype(np.float64)


def _scores_from_points(scene: Scene, min_angle_deg: float) -> np.ndarray | None:
    """``(N, N)`` count of shared points with a triangulation angle >= the minimum, or None."""
    views = scene.views
    if scene.points is None or len(scene.points) == 0 or any(v.point_ids is None for v in views):
        return None
    n = len(views)
    pts = np.asarray(scene.points, dtype=np.float64)
    ids = [np.unique(np.asarray(v.point_ids, dtype=np.int64)) for v in views]
    if sum(len(i) for i in ids) == 0:
        return None
    # point -> observing views, as (point, view) pairs sorted by point
    pv = np.concatenate([np.stack([i, np.full_like(i, k)], 1) for k, i in enumerate(ids) if len(i)])
    pv = pv[np.argsort(pv[:, 0], kind="stable")]
    centres = _centres(views)
    cos_min = np.cos(np.deg2rad(min_angle_deg))
    scores = np.zeros((n, n), dtype=np.float64)
    for a in range(n):
        pa = ids[a]
        if len(pa) == 0:
            continue
        lo = np.searchsorted(pv[:, 0], pa, "left")
        hi = np.searchsorted(pv[:, 0], pa, "right")
        counts = hi - lo
        rows = np.repeat(np.arange(len(pa)), counts)
        offsets = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
        idx = np.repeat(lo, counts) + offsets
        other = pv[idx, 1]
        keep = other != a
        rows, other = rows[keep], other[keep]
        X = pts[pa[rows]]
        ra = X - centres[a]
        rb = X - centres[other]
        cos = (ra * rb).sum(1) / np.maximum(np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1), 1e-12)
        good = cos <= cos_min
        scores[a] += np.bincount(other[good], minlength=n)
    return scores


def _depth_range(view: View, scene: Scene) -> tuple[float, float]:
    for d in (view.depth, view.gt_depth):
        if d is not None:
            v = d[np.isfinite(d) & (d > 0)]
            if v.size > 16:
                return float(np.percentile(v, 5)), float(np.percentile(v, 95))
    # no depth at all: assume the scene lies a few camera spacings away
    c = _centres(scene.views)
    spread = float(np.median(np.linalg.norm(c - np.median(c, 0), axis=1))) if len(c) > 1 else 1.0
    spread = spread if spread > 0 else 1.0
    return 2.0 * spread, 20.0 * spread


def _scores_from_poses(scene: Scene, min_angle_deg: float, samples: int = 12) -> np.ndarray:
    """``(N, N)`` frustum overlap times an angle gate, from poses and a depth range."""
    views = scene.views
    n = len(views)
    centres = _centres(views)
    scores = np.zeros((n, n), dtype=np.float64)
    for a, va in enumerate(views):
        lo, hi = _depth_range(va, scene)
        u = np.linspace(0, va.width - 1, samples)
        v = np.linspace(0, va.height - 1, samples)
        uu, vv = np.meshgrid(u, v)
        r = np.linalg.inv(va.K) @ np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)])
        depths = np.geomspace(max(lo, 1e-6), max(hi, lo * 1.01, 1e-6), 5)
        P = np.concatenate([r * d for d in depths], 1)  # (3, M) in camera a
        Xw = camera_to_world(P.T, va.cam_from_world).T
        mid = camera_to_world((r * np.sqrt(lo * hi)).T, va.cam_from_world).T
        for b, vb in enumerate(views):
            if b == a:
                continue
            Pb = world_to_camera(Xw.T, vb.cam_from_world).T
            q = vb.K @ Pb
            z = q[2]
            with np.errstate(divide="ignore", invalid="ignore"):
                ub, vb_ = q[0] / z, q[1] / z
            seen = (z > 0) & (ub >= -0.5) & (ub <= vb.width - 0.5) & (vb_ >= -0.5) & (vb_ <= vb.height - 0.5)
            overlap = float(seen.mean())
            ra = mid - centres[a][:, None]
            rb = mid - centres[b][:, None]
            cos = (ra * rb).sum(0) / np.maximum(np.linalg.norm(ra, axis=0) * np.linalg.norm(rb, axis=0), 1e-12)
            angle = float(np.rad2deg(np.arccos(np.clip(np.median(cos), -1, 1))))
            if angle < min_angle_deg:
                continue
            # prefer moderate baselines: beyond ~30 degrees matching (and agreement) degrades
            scores[a, b] = overlap * min(1.0, angle / (4.0 * min_angle_deg)) * (1.0 if angle <= 30 else 30.0 / angle)
    return scores


def select_source_views(
    scene: Scene, *, num: int, min_angle_deg: float, names: list[str] | None = None
) -> dict[str, list[str]]:
    """Best source views for each target view, from the scene's own model.

    Args:
        scene: views (and sparse points with per-view ``point_ids`` where known).
        num: at most this many sources per target (fewer if fewer views overlap).
        min_angle_deg: minimum triangulation angle for a shared point (or, without points, for
            the pair at the target's median depth) to count. COLMAP's default is 1 degree.
        names: targets to select for (default all views).
    Returns:
        ``{target name: [source names, best first]}``; a source never appears with score 0.
    """
    views = scene.views
    scores = _scores_from_points(scene, min_angle_deg)
    if scores is None or not scores.any():
        scores = _scores_from_poses(scene, min_angle_deg)
    wanted = set(names) if names is not None else None
    out: dict[str, list[str]] = {}
    for a, va in enumerate(views):
        if wanted is not None and va.name not in wanted:
            continue
        order = np.argsort(-scores[a], kind="stable")
        out[va.name] = [views[b].name for b in order[:num] if scores[a, b] > 0 and b != a]
    return out
