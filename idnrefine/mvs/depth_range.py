"""The depth range a target view is swept over.

In order of preference:

1. ``--depth-range MIN MAX`` from the user;
2. the sparse points the view observes (a COLMAP model), only where the scene handed in carries
   them (``MvsOptions.plan_from="points"``; the default plans from the poses, because a view's SfM
   points miss its near surfaces): the 2nd-98th percentile of their depths, widened by
   :data:`NEAR_MARGIN`, :data:`FAR_MARGIN`;
3. triangulation from the poses alone: SIFT matches between the target and its best source view
   (ratio test, then the epipolar constraint of the *known* relative pose), triangulated with the
   known poses; the 2nd-98th percentile of the positive depths, widened by :data:`NEAR_MARGIN`, :data:`FAR_MARGIN`;
4. a stated assumption when nothing can be triangulated: the scene lies between
   :data:`ASSUMED_NEAR` and :data:`ASSUMED_FAR` times the baseline to the best source
   (the useful triangulation angles of a stereo pair).
"""

from __future__ import annotations

import cv2
import numpy as np

from idnrefine.geometry import world_to_camera
from idnrefine.records import Scene, View

#: factors by which a measured range is widened (points miss the nearest/farthest surfaces, and the
#: near end matters most: texture-less floors close to the camera give few features; the far end is
#: cheap because planes are uniform in inverse depth)
NEAR_MARGIN, FAR_MARGIN = 2.0, 1.25
#: percentile of the measured depths taken as the range's ends (``q`` and ``100 - q``), ignoring a few
#: mis-triangulated points. A lower percentile or wider margins cover the rare near object (3 of 138
#: tuning frames of hololens-000 have depth below the near end) but give texture-poor pixels false
#: near minima on the others: 1st percentile 0.077 -> 0.090 Abs Rel after the solver, near x3 / far
#: x1.5 0.080 -> 0.093, far x1.5 alone 0.077 -> 0.082 (16 tuning frames, docs/mvs.md)
RANGE_PERCENTILE = 2.0
#: the assumption of rule 4, in units of the target-source baseline
ASSUMED_NEAR, ASSUMED_FAR = 2.0, 100.0
#: minimum number of triangulated points for rule 3 to be trusted
MIN_POINTS = 30


def _widen(lo: float, hi: float) -> tuple[float, float]:
    return float(lo / NEAR_MARGIN), float(hi * FAR_MARGIN)


def range_from_points(view: View, scene: Scene) -> tuple[float, float, float] | None:
    """Rule 2: ``(near, far, typical)`` from the scene points the view observes, or None."""
    if scene.points is None or view.point_ids is None or len(view.point_ids) < MIN_POINTS:
        return None
    X = np.asarray(scene.points)[np.asarray(view.point_ids)]
    z = world_to_camera(X, view.cam_from_world)[:, 2]
    z = z[np.isfinite(z) & (z > 0)]
    if z.size < MIN_POINTS:
        return None
    return (*_widen(*np.percentile(z, [RANGE_PERCENTILE, 100 - RANGE_PERCENTILE])), float(np.median(z)))


def _gray(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)


def triangulate_depths(
    target: View, source: View, max_features: int = 2000, max_epipolar_px: float = 2.0
) -> np.ndarray:
    """Rule 3: depths (in the target camera) of SIFT matches triangulated with the known poses.

    Returns:
        ``(M,)`` positive depths (may be empty).
    """
    sift = cv2.SIFT.create(nfeatures=max_features)
    k1, d1 = sift.detectAndCompute(_gray(target.image), None)
    k2, d2 = sift.detectAndCompute(_gray(source.image), None)
    if d1 is None or d2 is None or len(k1) < 8 or len(k2) < 8:
        return np.zeros(0)
    matches = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d1, d2, k=2)
    good = [m[0] for m in matches if len(m) == 2 and m[0].distance < 0.8 * m[1].distance]
    if len(good) < 8:
        return np.zeros(0)
    p1 = np.array([k1[m.queryIdx].pt for m in good], dtype=np.float64).T  # (2, M)
    p2 = np.array([k2[m.trainIdx].pt for m in good], dtype=np.float64).T
    # the known pose gives the fundamental matrix: matches off their epipolar line are wrong
    T = source.cam_from_world @ np.linalg.inv(target.cam_from_world)
    R, t = T[:3, :3], T[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    Fm = np.linalg.inv(source.K).T @ tx @ R @ np.linalg.inv(target.K)
    h1 = np.vstack([p1, np.ones(p1.shape[1])])
    h2 = np.vstack([p2, np.ones(p2.shape[1])])
    lines = Fm @ h1
    dist = np.abs((lines * h2).sum(0)) / np.maximum(np.linalg.norm(lines[:2], axis=0), 1e-12)
    keep = dist < max_epipolar_px
    if keep.sum() < 8:
        return np.zeros(0)
    P1 = target.K @ np.eye(4)[:3]
    P2 = source.K @ T[:3]
    X = cv2.triangulatePoints(P1, P2, p1[:, keep], p2[:, keep])
    X = X[:3] / np.where(np.abs(X[3:]) > 1e-12, X[3:], 1e-12)
    z1 = X[2]
    z2 = world_to_camera(X.T, T)[:, 2]
    ok = np.isfinite(z1) & (z1 > 0) & (z2 > 0)
    return z1[ok]


def auto_depth_range(target: View, sources: list[View], scene: Scene) -> tuple[tuple[float, float, float], str]:
    """Rules 2-4 for one target.

    Returns:
        ``((near, far, typical), rule)``: the sweep range, the median scene depth (for source
        selection) and ``rule``, one of ``"sparse-points"``, ``"triangulated"``, ``"assumed"``.
    """
    r = range_from_points(target, scene)
    if r is not None:
        return r, "sparse-points"
    z = np.concatenate([triangulate_depths(target, s) for s in sources[:2]]) if sources else np.zeros(0)
    if z.size >= MIN_POINTS:
        lo_hi = _widen(*np.percentile(z, [RANGE_PERCENTILE, 100 - RANGE_PERCENTILE]))
        return (*lo_hi, float(np.median(z))), "triangulated"
    if sources:
        base = float(np.linalg.norm(target.center - sources[0].center))
    else:
        base = 0.0
    base = base if base > 0 else 1.0
    return (ASSUMED_NEAR * base, ASSUMED_FAR * base, float(np.sqrt(ASSUMED_NEAR * ASSUMED_FAR)) * base), "assumed"


def range_candidates(target: View, views: list[View], num: int = 2, max_axis_angle_deg: float = 30.0) -> list[View]:
    """Views to triangulate a target's depth range with, before the range (and hence the source
    selection, which needs it) is known: the nearest camera centres that look the same way
    (optical axes within ``max_axis_angle_deg``) and do not sit on the target (baseline at least a
    quarter of the median nearest-neighbour spacing)."""
    others = [v for v in views if v.name != target.name]
    if not others:
        return []
    c = np.stack([v.center for v in others])
    dist = np.linalg.norm(c - target.center, axis=1)
    axis = lambda v: v.world_from_cam[:3, 2]  # noqa: E731
    cos = np.array([float(axis(v) @ axis(target)) for v in others])
    spacing = float(np.median(np.sort(dist)[: max(1, min(5, len(dist)))]))
    ok = (cos >= np.cos(np.deg2rad(max_axis_angle_deg))) & (dist >= 0.25 * spacing) & (dist > 0)
    order = [i for i in np.argsort(dist) if ok[i]]
    return [others[i] for i in order[:num]]
