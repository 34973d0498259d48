"""Geometric (multi-view) consistency of depth maps: the paper's inference-time confidence.

For every pixel of a target view we ask each source view whether it agrees with the target's 3D
point. One source view gives one of three answers:

- **evidence** in [0, 1]: the point lands inside the source, the source has depth there and the
  point is not hidden behind the source's surface. Agreement is ``max(0, 1 - err / (τ d))`` with
  ``err = |z - d_src|`` the depth difference in the source camera and ``d = z`` the point's depth
  there. A point clearly *in front of* the source's surface lies in space the source saw as empty:
  that is evidence 0 (a free-space violation), not an occlusion.
- **occluded**: the point is behind the source's surface by more than ``τ``: the source sees
  something closer and cannot tell. No evidence either way, *unless* the source's own points,
  splatted into the target, land on the target's ray in front of the target's point: then the
  target's measurement says "empty" where the source saw a surface and the target gets evidence 0.
  This second test is what catches outliers that lie *behind* the true surface, which the first
  test alone always excuses as occlusions.
- **unobserved**: the point falls outside the source, behind its camera, or on a pixel where the
  source has no depth. No evidence.

Views are combined over the observed answers only (``min`` as in the paper, or a robust rule);
pixels without any evidence get a neutral value. Everything is vectorised torch, ``(B, 1, H, W)``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from idnrefine import geometry

Tensor = torch.Tensor

#: default relative depth tolerance. Real MVS depth and poses agree to a few tenths of a percent
#: (the hololens sample reprojects to a median 0.3-0.4 %); τ = 2 % keeps such agreement at
#: ~0.8 confidence while a point 2 % or more off gets 0.
DEFAULT_TAU = 0.02

#: combination rules understood by :func:`combine_evidence`
RULES = ("min", "kth", "mean")


@dataclass
class SourceEvidence:
    """What one source view says about each target pixel.

    Attributes:
        depth: ``(B, 1, H, W)`` depth agreement in [0, 1] (meaningful where ``observed``).
        normal: ``(B, 1, H, W)`` normal agreement in [0, 1], or None when a view has no normals.
        observed: ``(B, 1, H, W)`` bool: this source gives evidence for the pixel.
    """

    depth: Tensor
    normal: Tensor | None
    observed: Tensor


def _splat_min_depth(points_tgt: Tensor, K_tgt: Tensor, valid: Tensor, h: int, w: int) -> Tensor:
    """Z-buffer of points in the target camera: nearest depth per target pixel (inf where none).

    Args:
        points_tgt: ``(B, 3, Hs, Ws)`` source points in the target camera frame.
        K_tgt: ``(B, 3, 3)``.
        valid: ``(B, 1, Hs, Ws)`` bool.
    Returns:
        ``(B, 1, H, W)``.
    """
    b = points_tgt.shape[0]
    uv, z = geometry.project(points_tgt, K_tgt)
    out = torch.full((b, h * w), float("inf"), device=z.device, dtype=z.dtype)
    # each point covers the 4 pixels around it: a one-pixel splat leaves gaps wherever the source
    # samples the surface more sparsely than the target, and gaps would excuse outliers
    for u in (torch.floor(uv[:, 0]), torch.floor(uv[:, 0]) + 1):
        for v in (torch.floor(uv[:, 1]), torch.floor(uv[:, 1]) + 1):
            ok = valid[:, 0] & torch.isfinite(u) & torch.isfinite(v) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
            idx = torch.where(ok, v.clamp(0, h - 1) * w + u.clamp(0, w - 1), torch.zeros_like(u)).long().flatten(1)
            zz = torch.where(ok, z[:, 0], torch.full_like(z[:, 0], float("inf"))).flatten(1)
            out.scatter_reduce_(1, idx, zz, reduce="amin", include_self=True)
    return out.view(b, 1, h, w)


def source_evidence(
    depth: Tensor,
    K: Tensor,
    cam_from_world: Tensor,
    src_depth: Tensor,
    src_K: Tensor,
    src_cam_from_world: Tensor,
    *,
    tau: float = DEFAULT_TAU,
    normal: Tensor | None = None,
    src_normal: Tensor | None = None,
    max_normal_angle_deg: float = 30.0,
    free_space: bool = True,
) -> SourceEvidence:
    """Consistency of a target depth map with one source view.

    Args:
        depth: ``(B, 1, H, W)`` target depth (0 / non-finite = missing).
        K, cam_from_world: ``(B, 3, 3)``, ``(B, 4, 4)`` of the target.
        src_depth: ``(B, 1, Hs, Ws)`` source depth; any resolution.
        src_K, src_cam_from_world: ``(B, 3, 3)``, ``(B, 4, 4)`` of the source.
        tau: relative depth tolerance (``err / d`` at which agreement reaches 0).
        normal, src_normal: optional ``(B, 3, H, W)`` / ``(B, 3, Hs, Ws)`` camera-frame normals;
            with both, normal agreement is ``max(0, 1 - angle / max_normal_angle_deg)`` times the
            depth agreement (a normal is only checked where its depth agrees).
        free_space: also splat the source into the target to catch points behind the surface.
    Returns:
        :class:`SourceEvidence` with ``(B, 1, H, W)`` maps.
    """
    h, w = depth.shape[-2:]
    valid = geometry.valid_depth(depth)
    d = torch.where(valid, depth, torch.zeros_like(depth))
    src_valid = geometry.valid_depth(src_depth)
    sd = torch.where(src_valid, src_depth, torch.zeros_like(src_depth))

    src_from_tgt = geometry.relative_pose(cam_from_world, src_cam_from_world)
    uv, z = geometry.reproject_depth(d, K, src_from_tgt, src_K)
    # bilinear is exact on smooth surfaces (nearest is off by half a pixel's slope), but blends
    # foreground and background across depth edges and holes: use it only where the four
    # neighbours all have depth and agree with the nearest one
    d_near, inside = geometry.sample(sd, uv, mode="nearest")
    d_lin, _ = geometry.sample(sd, uv, mode="bilinear")
    full, _ = geometry.sample(src_valid.to(sd.dtype), uv, mode="bilinear")
    smooth = (full > 1 - 1e-4) & ((d_lin - d_near).abs() <= tau * d_near)
    d_src = torch.where(smooth, d_lin, d_near)
    has_src = inside & geometry.valid_depth(d_src) & (z > 0)
    zs = torch.where(has_src, z, torch.ones_like(z))
    rel = (zs - d_src) / zs  # > 0: target point behind the source's surface
    agree = (1.0 - rel.abs() / tau).clamp(min=0.0)
    occluded = rel > tau
    observed = valid & has_src & ~occluded

    if free_space:
        tgt_from_src = geometry.relative_pose(src_cam_from_world, cam_from_world)
        pts = geometry.transform_points(tgt_from_src, geometry.unproject(sd, src_K))
        zbuf = _splat_min_depth(pts, K, src_valid, h, w)
        violated = valid & torch.isfinite(zbuf) & (zbuf < d * (1.0 - tau))
        # a target point that the source sees through (in front) already has evidence 0;
        # here we add the points the source "excused" as occluded
        newly = violated & occluded & valid & has_src
        observed = observed | newly
        agree = torch.where(newly, torch.zeros_like(agree), agree)

    agree = torch.where(observed, agree, torch.zeros_like(agree))

    n_agree = None
    if normal is not None and src_normal is not None:
        n_src, _ = geometry.sample(src_normal, uv, mode="nearest")
        n_in_src = geometry.rotate(src_from_tgt, normal)
        cos = (n_in_src * n_src).sum(1, keepdim=True).clamp(-1.0, 1.0)
        angle = torch.rad2deg(torch.acos(cos))
        n_agree = (1.0 - angle / max_normal_angle_deg).clamp(min=0.0) * agree
        n_agree = torch.where(observed, n_agree, torch.zeros_like(n_agree))
    return SourceEvidence(depth=agree, normal=n_agree, observed=observed)


#: :func:`estimate_tau`: agreement tolerance as a multiple of the views' typical disagreement, and
#: the largest disagreement counted as "the same surface" when measuring it
TAU_NOISE_FACTOR = 3.0
TAU_MAX = 0.10


def estimate_tau(
    depth: Tensor,
    K: Tensor,
    cam_from_world: Tensor,
    src_depths: Sequence[Tensor],
    src_Ks: Sequence[Tensor],
    src_cam_from_worlds: Sequence[Tensor],
    *,
    floor: float = DEFAULT_TAU,
) -> float:
    """A tolerance fitted to how well these views agree where they see the same surface.

    Poses a pixel or two off epipolar (device or SLAM poses) bias each view's depth by a few per
    cent: a fixed 2 % then rejects correct depth. This measures the median relative disagreement
    ``|z - d_src| / z`` over target pixels that land on a source's depth within :data:`TAU_MAX`
    (outliers and other surfaces excluded), and returns ``TAU_NOISE_FACTOR`` times it, between
    ``floor`` and :data:`TAU_MAX`.
    """
    valid = geometry.valid_depth(depth)
    d = torch.where(valid, depth, torch.zeros_like(depth))
    rels = []
    for sd, sK, sT in zip(src_depths, src_Ks, src_cam_from_worlds):
        src_valid = geometry.valid_depth(sd)
        sdc = torch.where(src_valid, sd, torch.zeros_like(sd))
        uv, z = geometry.reproject_depth(d, K, geometry.relative_pose(cam_from_world, sT), sK)
        d_src, inside = geometry.sample(sdc, uv, mode="nearest")
        ok = valid & inside & geometry.valid_depth(d_src) & (z > 0)
        rel = ((z - d_src) / torch.where(ok, z, torch.ones_like(z))).abs()
        rels.append(rel[ok & (rel < TAU_MAX)])
    both = torch.cat(rels) if rels else depth.new_zeros(0)
    if both.numel() < 100:
        return float(floor)
    return float(min(max(floor, TAU_NOISE_FACTOR * float(both.median())), TAU_MAX))


def combine_evidence(
    evidence: Tensor, observed: Tensor, *, rule: str = "kth", k: int = 2, unobserved: float | Tensor = 1.0
) -> tuple[Tensor, Tensor]:
    """Combine per-source agreement into one confidence.

    Args:
        evidence: ``(B, S, H, W)`` agreement of each of ``S`` sources, in [0, 1].
        observed: ``(B, S, H, W)`` bool, which sources give evidence.
        rule: ``"min"`` (the paper: every observing view must agree), ``"kth"`` (the ``k``-th best
            agreement among observing views, or their minimum where fewer than ``k`` observe:
            COLMAP's ``filter_min_num_consistent`` in soft form) or ``"mean"``. ``"kth"`` with
            ``k = 2`` is the default: one source's own outliers, or an edge it sees differently,
            zero a pixel under ``"min"``, while two independent views rarely agree on a wrong
            depth. Measured on the demo scene (well-measured pixels, after the solver): Abs Rel
            0.0040 with ``"min"``, 0.0024 with ``"kth"``.
        k: for ``"kth"``.
        unobserved: value (scalar or ``(B, 1, H, W)``) for pixels no source observes.
    Returns:
        ``confidence (B, 1, H, W)`` and the number of observing sources ``(B, 1, H, W)`` (int64).
    """
    if rule not in RULES:
        raise ValueError(f"unknown rule {rule!r}; expected one of {RULES}")
    n_obs = observed.sum(1, keepdim=True)
    if evidence.shape[1] == 0:
        conf = evidence.new_zeros(evidence.shape[0], 1, *evidence.shape[-2:])
    elif rule == "min":
        conf = torch.where(observed, evidence, torch.full_like(evidence, 2.0)).amin(1, keepdim=True)
    elif rule == "mean":
        conf = (evidence * observed).sum(1, keepdim=True) / n_obs.clamp(min=1)
    else:
        # sort observed agreements descending; unobserved sort last as -1
        srt = torch.where(observed, evidence, torch.full_like(evidence, -1.0)).sort(1, descending=True).values
        kk = torch.clamp(torch.minimum(n_obs, torch.full_like(n_obs, max(int(k), 1))), min=1) - 1
        conf = srt.gather(1, kk)
    none = n_obs == 0
    neutral = torch.as_tensor(unobserved, dtype=evidence.dtype, device=evidence.device)
    conf = torch.where(none, neutral, conf).clamp(0.0, 1.0)
    return conf, n_obs


@dataclass
class GeometricConfidence:
    """Result of :func:`geometric_confidence`.

    Attributes:
        depth: ``(B, 1, H, W)`` depth confidence in [0, 1] (``unobserved`` where no evidence,
            0 where the target has no depth).
        normal: ``(B, 1, H, W)`` normal confidence, or None without normals.
        observed: ``(B, 1, H, W)`` number of source views with evidence (int64).
        tau: the relative tolerance used.
    """

    depth: Tensor
    normal: Tensor | None
    observed: Tensor
    tau: float = DEFAULT_TAU


def geometric_confidence(
    depth: Tensor,
    K: Tensor,
    cam_from_world: Tensor,
    src_depths: Sequence[Tensor],
    src_Ks: Sequence[Tensor],
    src_cam_from_worlds: Sequence[Tensor],
    *,
    tau: float = DEFAULT_TAU,
    rule: str = "kth",
    k: int = 2,
    unobserved: float | Tensor = 1.0,
    normal: Tensor | None = None,
    src_normals: Sequence[Tensor | None] | None = None,
    max_normal_angle_deg: float = 30.0,
    free_space: bool = True,
    adaptive_tau: bool = False,
) -> GeometricConfidence:
    """Geometric consistency of a target depth map with several source views.

    Args:
        depth: ``(B, 1, H, W)``; K ``(B, 3, 3)``; cam_from_world ``(B, 4, 4)``.
        src_depths, src_Ks, src_cam_from_worlds: per source ``(B, 1, Hs, Ws)``, ``(B, 3, 3)``,
            ``(B, 4, 4)`` (sources may differ in resolution).
        tau, free_space, max_normal_angle_deg: see :func:`source_evidence`.
        rule, k, unobserved: see :func:`combine_evidence`.
        normal, src_normals: optional normals for the normal confidence.
        adaptive_tau: widen ``tau`` to the views' own disagreement (:func:`estimate_tau`).
    Returns:
        :class:`GeometricConfidence` (``tau`` the tolerance used).
    """
    src_normals = list(src_normals) if src_normals is not None else [None] * len(src_depths)
    if adaptive_tau and src_depths:
        tau = estimate_tau(depth, K, cam_from_world, src_depths, src_Ks, src_cam_from_worlds, floor=tau)
    ev_d, ev_n, obs = [], [], []
    for sd, sK, sT, sn in zip(src_depths, src_Ks, src_cam_from_worlds, src_normals):
        e = source_evidence(
            depth,
            K,
            cam_from_world,
            sd,
            sK,
            sT,
            tau=tau,
            normal=normal,
            src_normal=sn,
            max_normal_angle_deg=max_normal_angle_deg,
            free_space=free_space,
        )
        ev_d.append(e.depth)
        obs.append(e.observed)
        # a source without normals still vouches for the normal through its depth
        ev_n.append(e.normal if e.normal is not None else e.depth)
    valid = geometry.valid_depth(depth)
    if not ev_d:
        neutral = torch.as_tensor(unobserved, dtype=depth.dtype, device=depth.device).expand_as(depth)
        conf = torch.where(valid, neutral, torch.zeros_like(depth))
        n = torch.zeros_like(depth, dtype=torch.int64)
        return GeometricConfidence(conf, conf.clone() if normal is not None else None, n, tau)
    E, O = torch.cat(ev_d, 1), torch.cat(obs, 1)
    conf_d, n_obs = combine_evidence(E, O, rule=rule, k=k, unobserved=unobserved)
    conf_d = torch.where(valid, conf_d, torch.zeros_like(conf_d))
    conf_n = None
    if normal is not None:
        conf_n, _ = combine_evidence(torch.cat(ev_n, 1), O, rule=rule, k=k, unobserved=unobserved)
        conf_n = torch.where(valid, conf_n, torch.zeros_like(conf_n))
    return GeometricConfidence(conf_d, conf_n, n_obs, tau)
