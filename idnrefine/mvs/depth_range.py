"""The depth range a target view is swept over.

In order of preference:

1. ``--depth-range MIN MAX`` from the user;
2. the sparse points the view observes (a COLMAP model), only where the scene handed in carries
   them (``MvsOptions.plan_from="points"``; the default plans from the poses, because a view's SfM
   points miss its near surfaces): the 2nd-98th percentile of their depths, widened by
   :data:`NEAR_MARGIN`, :data:`FAR_MARGIN`;
3. triangulation from the poses alone: SIFT matches between the target and its :data:`RANGE_VIEWS`
   nearest similar views (ratio test, then the epipolar constraint of the *known* relative pose),
   triangulated with the known poses (optionally only those a third view confirms:
   :data:`VERIFY_PX`); the 2nd-98th percentile of the positive depths, widened by
   :data:`NEAR_MARGIN`, :data:`FAR_MARGIN`;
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
#: rule 3: the views triangulated against the target (:func:`range_candidates`' nearest ones)
RANGE_VIEWS = 2
#: > 0: rule 3 takes only the points verified in a third view (:func:`triangulate_tracks`), within
#: this reprojection error (px), when there are at least MIN_POINTS. Off (0: every pair's points):
#: at 2 px the tuning frames' ranges got tighter (inverse width over the sensor's 2-98 % range,
#: median 2.58 -> 2.32) but PatchMatch lost (12 tuning frames, Abs Rel / δ1 after the solver
#: 0.058 / 0.957 -> 0.063 / 0.945; docs/mvs.md): the near margin was chosen for unverified points
VERIFY_PX = 0.0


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


def _features(view: View, max_features: int) -> tuple[np.ndarray, np.ndarray | None]:
    """SIFT keypoints ``(2, N)`` and descriptors of a view's image."""
    k, d = cv2.SIFT.create(nfeatures=max_features).detectAndCompute(_gray(view.image), None)
    return np.array([kp.pt for kp in k], dtype=np.float64).reshape(-1, 2).T, d


def _relative(target: View, source: View) -> np.ndarray:
    """``source_from_target`` (4x4)."""
    return source.cam_from_world @ np.linalg.inv(target.cam_from_world)


def _pair_points(
    target: View, source: View, f1: tuple, f2: tuple, max_epipolar_px: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """SIFT matches (ratio test, then the epipolar constraint of the *known* relative pose)
    triangulated with the known poses.

    Returns:
        ``(M,)`` indices of the target's keypoints, ``(3, M)`` points in the target camera (in
        front of both cameras) and ``(2, M)`` the matched keypoints in the source.
    """
    none = np.zeros(0, np.int64), np.zeros((3, 0)), np.zeros((2, 0))
    (k1, d1), (k2, d2) = f1, f2
    if d1 is None or d2 is None or k1.shape[1] < 8 or k2.shape[1] < 8:
        return none
    matches = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d1, d2, k=2)
    good = [m[0] for m in matches if len(m) == 2 and m[0].distance < 0.8 * m[1].distance]
    if len(good) < 8:
        return none
    i1 = np.array([m.queryIdx for m in good], np.int64)
    p1 = k1[:, i1]
    p2 = k2[:, [m.trainIdx for m in good]]
    # the known pose gives the fundamental matrix: matches off their epipolar line are wrong
    T = _relative(target, source)
    R, t = T[:3, :3], T[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    Fm = np.linalg.inv(source.K).T @ tx @ R @ np.linalg.inv(target.K)
    h1 = np.vstack([p1, np.ones(p1.shape[1])])
    h2 = np.vstack([p2, np.ones(p2.shape[1])])
    lines = Fm @ h1
    dist = np.abs((lines * h2).sum(0)) / np.maximum(np.linalg.norm(lines[:2], axis=0), 1e-12)
    keep = dist < max_epipolar_px
    if keep.sum() < 8:
        return none
    P1 = target.K @ np.eye(4)[:3]
    P2 = source.K @ T[:3]
    X = cv2.triangulatePoints(P1, P2, p1[:, keep], p2[:, keep])
    X = X[:3] / np.where(np.abs(X[3:]) > 1e-12, X[3:], 1e-12)
    z2 = world_to_camera(X.T, T)[:, 2]
    ok = np.isfinite(X).all(0) & (X[2] > 0) & (z2 > 0)
    return i1[keep][ok], X[:, ok], p2[:, keep][:, ok]


def triangulate_depths(
    target: View, source: View, max_features: int = 2000, max_epipolar_px: float = 2.0
) -> np.ndarray:
    """Rule 3 for one pair: depths (in the target camera) of SIFT matches triangulated with the known poses.

    Returns:
        ``(M,)`` positive depths (may be empty).
    """
    f1, f2 = _features(target, max_features), _features(source, max_features)
    return _pair_points(target, source, f1, f2, max_epipolar_px)[1][2]


def triangulate_tracks(
    target: View,
    sources: list[View],
    max_features: int = 2000,
    max_epipolar_px: float = 2.0,
    max_reprojection_px: float = 2.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Rule 3: every pair's triangulated depths, and those verified in a third view.

    A target keypoint matched in two sources is triangulated from each pair; its point is verified
    where it reprojects into the other source within ``max_reprojection_px`` of the keypoint
    matched there. A mis-match along one pair's epipolar line is a point at a wrong depth that the
    other view sees elsewhere; with the short baselines of a video's neighbouring frames those are
    the range's far-off ends (a near end of 0.09 m where the nearest surface is 1.5 m away).

    Returns:
        ``(all_depths, verified_depths)``, each ``(M,)``, in the target camera; nothing is
        verified (empty) where ``max_reprojection_px <= 0``.
    """
    f_t = _features(target, max_features)
    pairs = [(s, *_pair_points(target, s, f_t, _features(s, max_features), max_epipolar_px)) for s in sources]
    everything = np.concatenate([X[2] for _, _, X, _ in pairs]) if pairs else np.zeros(0)
    verified = verified_depths(target, pairs, max_reprojection_px) if max_reprojection_px > 0 else np.zeros(0)
    return everything, verified


def verified_depths(target: View, pairs: list[tuple], max_reprojection_px: float) -> np.ndarray:
    """The depths of :func:`triangulate_tracks`' verified points.

    Args:
        pairs: per source ``(source, target keypoint indices (M,), points in the target camera
            (3, M), matched source keypoints (2, M))``, as :func:`_pair_points` gives them.
    Returns:
        ``(V,)`` depths of the points (of every pair) that another pair's view confirms.
    """
    verified = []
    for a, (_, idx_a, X_a, _) in enumerate(pairs):
        ok = np.zeros(idx_a.size, bool)
        for b, (src_b, idx_b, _, p_b) in enumerate(pairs):
            if a == b or idx_b.size == 0:
                continue
            _, ia, ib = np.intersect1d(idx_a, idx_b, return_indices=True)
            if ia.size == 0:
                continue
            Xb = world_to_camera(X_a[:, ia].T, _relative(target, src_b))  # (n, 3) in source b
            q = src_b.K @ Xb.T
            with np.errstate(divide="ignore", invalid="ignore"):
                err = np.linalg.norm(q[:2] / q[2:] - p_b[:, ib], axis=0)
            ok[ia] |= (Xb[:, 2] > 0) & (err < max_reprojection_px)
        verified.append(X_a[2, ok])
    return np.concatenate(verified) if verified else np.zeros(0)


def auto_depth_range(target: View, sources: list[View], scene: Scene) -> tuple[tuple[float, float, float], str]:
    """Rules 2-4 for one target.

    Returns:
        ``((near, far, typical), rule)``: the sweep range, the median scene depth (for source
        selection) and ``rule``, one of ``"sparse-points"``, ``"triangulated"``, ``"assumed"``.
    """
    r = range_from_points(target, scene)
    if r is not None:
        return r, "sparse-points"
    z_all = z_verified = np.zeros(0)
    if sources:
        z_all, z_verified = triangulate_tracks(target, sources[:RANGE_VIEWS], max_reprojection_px=VERIFY_PX)
    z = z_verified if z_verified.size >= MIN_POINTS else z_all  # z_verified is empty unless VERIFY_PX > 0
    if z.size >= MIN_POINTS:
        lo_hi = _widen(*np.percentile(z, [RANGE_PERCENTILE, 100 - RANGE_PERCENTILE]))
        return (*lo_hi, float(np.median(z))), "triangulated"
    if sources:
        base = float(np.linalg.norm(target.center - sources[0].center))
    else:
        base = 0.0
    base = base if base > 0 else 1.0
    return (ASSUMED_NEAR * base, ASSUMED_FAR * base, float(np.sqrt(ASSUMED_NEAR * ASSUMED_FAR)) * base), "assumed"


def range_candidates(
    target: View, views: list[View], num: int | None = None, max_axis_angle_deg: float = 30.0
) -> list[View]:
    """Views to triangulate a target's depth range with, before the range (and hence the source
    selection, which needs it) is known: the nearest camera centres that look the same way
    (optical axes within ``max_axis_angle_deg``) and do not sit on the target (baseline at least a
    quarter of the median nearest-neighbour spacing)."""
    num = RANGE_VIEWS if num is None else num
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
