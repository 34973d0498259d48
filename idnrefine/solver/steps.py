"""The two closed-form steps of one solver iteration (docs/solver.md), as pure torch functions.

Both loop over the 16 checkerboard neighbours and accumulate sums, so memory stays at a few
``H x W`` maps whatever the neighbourhood. This is the differentiable reference implementation.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from idnrefine.geometry import (
    neighbour_offsets,
    norm3,
    normal_to_slopes,
    plane_fit_quality,
    plane_fit_sums,
    ray_step,
    shift,
    solve_slopes,
)

Tensor = torch.Tensor

#: a propagation is dropped unless the plane is seen at less than ~84° from head-on at pixel i:
#: ``n_j · r_i / |r_i| < -PLANE_EPS``
PLANE_EPS = 0.1
#: and unless it changes the neighbour's depth by less than this factor either way. A relative
#: guard (scale-free, not a metric clamp). Measured on the TUM frame with 30 % of the depth hidden
#: in blobs: with (0.01, 4) normals fitted to sensor noise or across depth edges extrapolate
#: whole holes to a wrong layer (Abs Rel 0.060, worse than nearest-neighbour filling at 0.038);
#: with (0.1, 1.5) Abs Rel is 0.026. Real slanted surfaces within 84° pass both guards.
MAX_DEPTH_RATIO = 1.5


def _safe_den(den: Tensor, ok: Tensor) -> Tensor:
    # where() alone would still back-propagate NaN from the discarded branch
    return torch.where(ok, den, -torch.ones_like(den))


def propagate(depth_j: Tensor, normal_j: Tensor, ray_j: Tensor, ray_i: Tensor) -> tuple[Tensor, Tensor]:
    """Depth at pixel ``i`` of the plane through ``d_j r_j`` with normal ``n_j``.

    ``d_{j→i} = d_j (n_j · r_j) / (n_j · r_i)``; invalid where the plane is seen edge-on or from
    behind, or the result is not positive, finite and within ``MAX_DEPTH_RATIO`` of ``d_j``.

    Args:
        depth_j: ``(B, 1, H, W)``; normal_j ``(B, 3, H, W)``; ray_j, ray_i ``(B, 3, H, W)``.
    Returns:
        ``d_{j→i} (B, 1, H, W)`` (0 where invalid) and the bool validity mask.
    """
    num = (normal_j * ray_j).sum(1, keepdim=True)
    den = (normal_j * ray_i).sum(1, keepdim=True)
    ok = den < -PLANE_EPS * norm3(ray_i)
    ratio = num / _safe_den(den, ok)
    ok = ok & torch.isfinite(ratio) & (ratio > 1.0 / MAX_DEPTH_RATIO) & (ratio < MAX_DEPTH_RATIO) & (depth_j > 0)
    d = torch.where(ok, depth_j * ratio, torch.zeros_like(depth_j))
    return d, ok


def d_step(
    depth: Tensor,
    normal: Tensor,
    conf_d: Tensor,
    conf_n: Tensor,
    anchor_depth: Tensor,
    anchor_conf: Tensor,
    rays: Tensor,
    K: Tensor,
    affinity: Tensor,
    offsets: Sequence[int],
    alpha: float,
    propagation: str = "plane",
    full_slope: float = 1.0,
    mean: str = "depth",
) -> tuple[Tensor, Tensor]:
    """D-step: depth from the data term and the neighbours' planes (normals fixed).

    ``propagation="plane"`` (the paper):
    ``d_i ← (α c_i^a d̂_i + Σ_j c_d,j c_n,j w_ij d_{j→i}) / (α c_i^a + Σ_j c_d,j c_n,j w_ij)``
    with the neighbours' own confidences inside the sum (the supplementary's form).
    ``propagation="blend"``: each neighbour counts with ``c_d,j w_ij`` and propagates
    ``d_j (1 + s_j (d_{j→i}/d_j - 1))``, ``s_j = min(1, c_n,j / full_slope)``: as much of its plane's
    slope as its normal is trusted,
    so a neighbour with an unsure normal lends its depth flat instead of lending nothing (and its
    wrong slope is not extrapolated across a hole; docs/solver.md).
    ``mean="inverse"``: the same weights average inverse depths (a weighted harmonic mean,
    ``d_i ← Σ w / Σ (w / d)``): inverse depth is affine in the image along a plane, so this is
    the mean that interpolates planes, and where surfaces at different depths meet in a hole it
    does not float the fill out to a depth between them weighted by how far they are (docs/solver.md).

    Args:
        depth, conf_d, conf_n, anchor_depth, anchor_conf: ``(B, 1, H, W)``.
        normal, rays: ``(B, 3, H, W)``; K ``(B, 3, 3)``; affinity ``(B, N, H, W)``.
    Returns:
        new depth ``(B, 1, H, W)`` (unchanged where no term has weight) and the support
        ``Σ_j c_d,j w_ij / Σ_j w_ij`` over the valid propagations, in [0, 1]: how well the
        neighbours vouch for the pixel. (Not ``c_d c_n``: with the product, a region of filled
        pixels of confidence ``c`` would support only ``c²`` and confidence would collapse.)
    """
    inverse = mean == "inverse"

    def value(d: Tensor) -> Tensor:  # what is averaged: depth, or inverse depth (0 where no depth)
        if not inverse:
            return d
        return torch.where(d > 0, 1.0 / torch.where(d > 0, d, torch.ones_like(d)), torch.zeros_like(d))

    num = alpha * anchor_conf * value(anchor_depth)
    den = alpha * anchor_conf
    blend = propagation == "blend"
    c_prod = conf_d if blend else conf_d * conf_n
    vouch = torch.zeros_like(depth)
    total = torch.zeros_like(depth)
    # order-0 fallback for pixels no valid plane reaches (all neighbours' planes edge-on, e.g.
    # normals fitted to noise): their depth, used only where nothing else has weight
    fb_num, fb_den, fb_vouch = torch.zeros_like(depth), torch.zeros_like(depth), torch.zeros_like(depth)
    for k, (dy, dx) in enumerate(neighbour_offsets(offsets)):
        aff = affinity[:, k : k + 1]
        d_j = shift(depth, dy, dx)
        d_ji, ok = propagate(d_j, shift(normal, dy, dx), rays + ray_step(K, dy, dx), rays)
        if blend:
            s_j = (shift(conf_n, dy, dx) / full_slope).clamp(max=1.0)
            d_ji = torch.where(ok, d_j + s_j * (d_ji - d_j), d_ji)
        cw = shift(c_prod, dy, dx) * aff
        w = torch.where(ok, cw, torch.zeros_like(aff))
        fb = torch.where(~ok & (d_j > 0), cw, torch.zeros_like(aff))
        fb_num = fb_num + fb * value(d_j)
        fb_den = fb_den + fb
        fb_vouch = fb_vouch + torch.where(fb > 0, shift(conf_d, dy, dx) * aff, torch.zeros_like(aff))
        num = num + w * value(d_ji)
        den = den + w
        # only neighbours that actually moved the depth vouch for it
        vouch = vouch + torch.where(w > 0, shift(conf_d, dy, dx) * aff, torch.zeros_like(aff))
        total = total + aff
    if inverse:  # the mean of inverse depths, inverted: weights over weighted inverses
        num, den, fb_num, fb_den = den, num, fb_den, fb_num
    has = (den > 0) & (num > 0) if inverse else den > 0
    new = torch.where(has, num / torch.where(has, den, torch.ones_like(den)), depth)
    use_fb = ~has & (depth <= 0) & (fb_den > 0)
    new = torch.where(use_fb, fb_num / torch.where(use_fb, fb_den, torch.ones_like(fb_den)), new)
    # a fallback fill is vouched for ten times less than a plane propagation
    vouch = torch.where(use_fb, 0.1 * fb_vouch, vouch)
    support = torch.where(
        total > 0, vouch / torch.where(total > 0, total, torch.ones_like(total)), torch.zeros_like(total)
    )
    return new, support.clamp(0, 1)


def n_step(
    depth: Tensor,
    normal: Tensor,
    conf_d: Tensor,
    anchor_normal: Tensor,
    anchor_conf: Tensor,
    rays: Tensor,
    K: Tensor,
    affinity: Tensor,
    offsets: Sequence[int],
    alpha: float,
) -> tuple[Tensor, Tensor]:
    """N-step: each normal by weighted local plane fitting (depths fixed), in closed form.

    Offsets are in units of the pixel footprint at ``i`` (``Δ · f / d_i``, docs/solver.md), so the
    fit is scale-free and ``α`` weighs the prior slopes against neighbours ~``o`` pixels away.

    Args:
        depth, conf_d, anchor_conf: ``(B, 1, H, W)``; normal, anchor_normal, rays ``(B, 3, H, W)``.
    Returns:
        new normal ``(B, 3, H, W)`` (old one where the system is singular or depth missing) and
        the support ``min(c_d,i, Σ_j c_d,j w_ij / Σ_j w_ij) · q`` in [0, 1]: a fit is as good as
        the worse of its centre and its neighbours, times its planarity ``q``
        (:func:`geometry.plane_fit_quality`).
    """
    valid = depth > 0
    S = plane_fit_sums(depth, rays, K, conf_d, offsets, affinity)
    a_hat, b_hat = normal_to_slopes(anchor_normal)
    prior = alpha * anchor_conf
    zero = torch.zeros_like(depth)
    ci = torch.where(valid, conf_d, zero)
    new, _ = solve_slopes(
        prior + ci * S.s11,
        ci * S.s12,
        prior + ci * S.s22,
        prior * a_hat + ci * S.t1,
        prior * b_hat + ci * S.t2,
        normal,
        ray=rays,
    )
    new = torch.where(valid, new, normal)
    mean_j = torch.where(S.total > 0, S.weight / torch.where(S.total > 0, S.total, torch.ones_like(S.total)), zero)
    # a fit across a depth edge must not lend its plane to the D-step
    support = torch.minimum(ci, mean_j) * plane_fit_quality(new, S.s11, S.s12, S.s22, S.t1, S.t2, S.szz)
    return new, support.clamp(0, 1)
