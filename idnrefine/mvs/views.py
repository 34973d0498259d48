"""Source views for plane-sweep stereo from poses alone (posed folders without sparse points).

The confidence layer's :func:`idnrefine.confidence.select_source_views` is used wherever a COLMAP
model provides shared points. Without points it scores pairs by overlap times an angle term that
saturates at 4 degrees and only falls beyond 30: on a hand-held video that picks partners ten or more
frames away, whose motion blur, rotation and occlusions ruin photometric matching (measured on
hololens-000: initial Abs Rel 0.3-20 per view against 0.14-0.3 with near partners). Stereo wants the
*best* triangulation angle, not the largest, so here a pair scores (as MVSNet's view selection)

    overlap x exp(-(θ - θ0)² / (2 σ²)) x exp(-ρ² / (2 σ_ρ²)),   σ = σ_below for θ < θ0, else σ_above,

with θ the median triangulation angle of the target's frustum samples at its typical depth and
``overlap`` the share of samples (at near, typical and far depth) the candidate sees and ρ the
relative rotation angle. The partners are then picked greedily for coverage too
(:func:`select_sources`): past the first two, a candidate counts for the samples the views already
picked leave seen fewer than twice.
"""

from __future__ import annotations

import numpy as np

from idnrefine.records import View

#: preferred triangulation angle and the widths below / above it, degrees. MVSNet uses 5, 1, 10 on
#: DTU (sharp images, turntable baselines); a blurred hand-held video wants nearer partners: measured
#: on the training part of hololens-000, 3 degrees picks the 1-3 frame neighbours that match best.
THETA0, SIGMA_BELOW, SIGMA_ABOVE = 3.0, 1.0, 3.0
#: width of the penalty on the relative rotation, degrees: rotated partners see the target's
#: fronto-parallel windows distorted and, on a head-mounted camera, blurred by the fast turn
SIGMA_ROTATION = 15.0
#: source selection rewards a candidate for the target's frustum samples that fewer than
#: COVERAGE_NEED of the views already picked see (``select_sources``): top-scored partners of a
#: camera moving forward all lie ahead and none sees the image's margins, where the depth then
#: comes from nothing (see docs/mvs.md, "Source selection for coverage")
COVERAGE_WEIGHT, COVERAGE_NEED = 1.0, 2
#: frustum samples per side (a samples x samples grid of rays at each of the three depths)
FRUSTUM_SAMPLES = 12


def _frustum_seen(
    target: View, candidates: list[View], depths: tuple[float, float, float], samples: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which of the target's frustum samples each candidate sees.

    Returns:
        ``seen`` ``(C, 3 depths, M)`` bool, the samples ``X`` ``(3 depths, 3, M)`` in the world and
        the candidates' ``cam_from_world`` ``(C, 4, 4)``.
    """
    uu, vv = np.meshgrid(np.linspace(0, target.width - 1, samples), np.linspace(0, target.height - 1, samples))
    r = np.linalg.inv(target.K) @ np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)])  # (3, M)
    wfc = target.world_from_cam
    X = np.stack([wfc[:3, :3] @ (r * d) + wfc[:3, 3:4] for d in depths])  # (3 depths, 3, M)
    T = np.stack([c.cam_from_world for c in candidates])  # (C, 4, 4)
    K = np.stack([c.K for c in candidates])
    P = np.einsum("cij,kjm->ckim", T[:, :3, :3], X) + T[:, None, :3, 3:4]  # (C, 3 depths, 3, M)
    q = np.einsum("cij,ckjm->ckim", K, P)
    z = q[:, :, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = q[:, :, 0] / z, q[:, :, 1] / z
    hw = np.array([[c.height, c.width] for c in candidates], dtype=np.float64)
    seen = (z > 0) & (u >= -0.5) & (v >= -0.5) & (u <= hw[:, 1, None, None] - 0.5) & (v <= hw[:, 0, None, None] - 0.5)
    return seen, X, T


def pair_scores(
    target: View, candidates: list[View], depths: tuple[float, float, float], samples: int = FRUSTUM_SAMPLES
) -> np.ndarray:
    """Score of each candidate as a source for ``target``.

    Args:
        depths: ``(near, typical, far)`` depths of the target's scene.
    Returns:
        ``(len(candidates),)`` scores in [0, 1]; 0 for the target itself.
    """
    return _scores(target, candidates, depths, samples)[0]


def _scores(
    target: View, candidates: list[View], depths: tuple[float, float, float], samples: int
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`pair_scores` and the ``seen`` samples of :func:`_frustum_seen`."""
    if not candidates:
        return np.zeros(0), np.zeros((0, 3, samples * samples), bool)
    seen, X, T = _frustum_seen(target, candidates, depths, samples)
    wfc = target.world_from_cam
    overlap = seen.mean(axis=(1, 2))
    mid = X[1]  # (3, M) at the typical depth
    ca = target.center[:, None]
    cb = np.stack([c.center for c in candidates])[:, :, None]  # (C, 3, 1)
    ra, rb = mid - ca, mid[None] - cb
    cos = (ra[None] * rb).sum(1) / np.maximum(np.linalg.norm(ra, axis=0)[None] * np.linalg.norm(rb, axis=1), 1e-12)
    theta = np.rad2deg(np.arccos(np.clip(np.median(cos, axis=1), -1, 1)))
    sigma = np.where(theta < THETA0, SIGMA_BELOW, SIGMA_ABOVE)
    R = np.einsum("cij,jk->cik", T[:, :3, :3], wfc[:3, :3])  # candidate_from_target rotations
    rot = np.rad2deg(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    score = overlap * np.exp(-((theta - THETA0) ** 2) / (2 * sigma**2)) * np.exp(-(rot**2) / (2 * SIGMA_ROTATION**2))
    same = np.array([c.name == target.name for c in candidates])
    return np.where(same | (theta < 1e-3), 0.0, score), seen


def select_sources(
    target: View,
    views: list[View],
    depths: tuple[float, float, float],
    num: int = 3,
    min_score: float = 1e-3,
    coverage: float | None = None,
) -> list[str]:
    """The ``num`` best source views for ``target`` (names, in the order picked).

    Greedy: each pick maximises ``score x (1 - coverage + coverage x novelty)``, ``novelty`` the
    share of the candidate's frustum samples that fewer than :data:`COVERAGE_NEED` of the views
    already picked see; ``coverage`` None: :data:`COVERAGE_WEIGHT`, 0: the ``num`` best scores.
    """
    coverage = COVERAGE_WEIGHT if coverage is None else coverage
    s, seen = _scores(target, views, depths, FRUSTUM_SAMPLES)
    seen = seen.reshape(len(views), seen.shape[1] * seen.shape[2])
    count = np.zeros(seen.shape[1], np.int64)
    chosen: list[int] = []
    for _ in range(min(num, len(views))):
        under = count < COVERAGE_NEED
        with np.errstate(divide="ignore", invalid="ignore"):
            novelty = np.nan_to_num((seen & under).sum(1) / seen.sum(1))
        util = np.where(s > min_score, s * (1.0 - coverage + coverage * novelty), -1.0)
        util[chosen] = -1.0
        # ties (e.g. nothing new to see anywhere, coverage 1): the better score, then the first
        i = int(np.lexsort((np.arange(len(s)), -s, -util))[0])
        if util[i] < 0.0:
            break
        chosen.append(i)
        count += seen[i]
    return [views[i].name for i in chosen]
