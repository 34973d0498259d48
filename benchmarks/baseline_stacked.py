"""Baseline for ``benchmarks/solver.py``: one solver level in the style of the authors' PyTorch code.

The 16 shifted neighbours of depth, normal and both confidences are materialised with
``torch.stack`` (``(B, N, C, H, W)``) and each step is one vectorised expression over them. Same
maths as ``solve._solve_level`` (``tests/test_fast_level.py`` checks it); it is the
"straightforward PyTorch implementation" the fused kernels are measured against.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from idnrefine.geometry import (
    SLOPE_LIMIT,
    focal,
    neighbour_offsets,
    norm3,
    normal_to_slopes,
    plane_fit_quality,
    ray_step,
    shift,
    solve_slopes,
)
from idnrefine.geometry import rays as make_rays
from idnrefine.solver.affinity import bilateral_affinity
from idnrefine.solver.solve import _evolve
from idnrefine.solver.steps import MAX_DEPTH_RATIO, PLANE_EPS

Tensor = torch.Tensor

__all__ = ["stacked_level", "SLOPE_LIMIT"]


def _stack(x: Tensor, nb: list[tuple[int, int]]) -> Tensor:
    """``(B, C, H, W) -> (B, N, C, H, W)``: the N shifted copies."""
    return torch.stack([shift(x, dy, dx) for dy, dx in nb], 1)


def stacked_level(depth: Tensor, normal: Tensor, conf_d: Tensor, conf_n: Tensor, image: Tensor, K: Tensor, *,
                  iterations: int, offsets: Sequence[int] = (1, 3, 5, 10), alpha: float = 1.0,
                  sigma_spatial: float = 5.0, sigma_color: float = 50.0, anchor: str = "current",
                  decay: float = 0.9) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``iterations`` D-step / N-step pairs with stacked neighbours. Maps ``(B, C, H, W)`` as in ``solve``."""
    nb = neighbour_offsets(offsets)
    aff = bilateral_affinity(image, offsets, sigma_spatial, sigma_color)  # (B,N,H,W)
    r = make_rays(K, *depth.shape[-2:])  # (B,3,H,W)
    r_j = r[:, None] + torch.stack([ray_step(K, dy, dx) for dy, dx in nb], 1)  # (B,N,3,H,W)
    r_norm = norm3(r)
    f = focal(K)
    d0, n0, cd0, cn0 = depth, normal, conf_d, conf_n
    for _ in range(iterations):
        # ---- D-step
        ad, ac = (depth, conf_d) if anchor == "current" else (d0, cd0)
        D = _stack(depth, nb)[:, :, 0]
        Nj = _stack(normal, nb)
        CD = _stack(conf_d, nb)[:, :, 0]
        CN = _stack(conf_n, nb)[:, :, 0]
        num = (Nj * r_j).sum(2)
        den = (Nj * r[:, None]).sum(2)
        ok = den < -PLANE_EPS * r_norm
        ratio = num / torch.where(ok, den, -torch.ones_like(den))
        ok = ok & torch.isfinite(ratio) & (ratio > 1.0 / MAX_DEPTH_RATIO) & (ratio < MAX_DEPTH_RATIO) & (D > 0)
        d_ji = torch.where(ok, D * ratio, torch.zeros_like(D))
        cw = CD * CN * aff
        w = torch.where(ok, cw, torch.zeros_like(cw))
        fb = torch.where(~ok & (D > 0), cw, torch.zeros_like(cw))
        num_s = alpha * ac * ad + (w * d_ji).sum(1, keepdim=True)
        den_s = alpha * ac + w.sum(1, keepdim=True)
        vouch = torch.where(w > 0, CD * aff, torch.zeros_like(aff)).sum(1, keepdim=True)
        fb_num = (fb * D).sum(1, keepdim=True)
        fb_den = fb.sum(1, keepdim=True)
        fb_vouch = torch.where(fb > 0, CD * aff, torch.zeros_like(aff)).sum(1, keepdim=True)
        total = aff.sum(1, keepdim=True)
        has = den_s > 0
        new = torch.where(has, num_s / torch.where(has, den_s, torch.ones_like(den_s)), depth)
        use_fb = ~has & (depth <= 0) & (fb_den > 0)
        new = torch.where(use_fb, fb_num / torch.where(use_fb, fb_den, torch.ones_like(fb_den)), new)
        vouch = torch.where(use_fb, 0.1 * fb_vouch, vouch)
        sup = torch.where(total > 0, vouch / torch.where(total > 0, total, torch.ones_like(total)),
                          torch.zeros_like(total)).clamp(0, 1)
        depth = new
        conf_d = _evolve(conf_d, decay * sup, depth > 0)
        # ---- N-step
        an, anc = (normal, conf_n) if anchor == "current" else (n0, cn0)
        valid = depth > 0
        P = depth * r
        scale = f / torch.where(valid, depth, torch.ones_like(depth))
        Wj = _stack(conf_d, nb)[:, :, 0] * aff  # (B,N,H,W)
        Dl = (_stack(P, nb) - P[:, None]) * scale[:, None]  # (B,N,3,H,W)
        dp, dq, dz = Dl[:, :, 0], Dl[:, :, 1], Dl[:, :, 2]
        s11 = (Wj * dp * dp).sum(1, keepdim=True)
        s12 = (Wj * dp * dq).sum(1, keepdim=True)
        s22 = (Wj * dq * dq).sum(1, keepdim=True)
        t1 = (Wj * dp * dz).sum(1, keepdim=True)
        t2 = (Wj * dq * dz).sum(1, keepdim=True)
        szz = (Wj * dz * dz).sum(1, keepdim=True)
        sw = Wj.sum(1, keepdim=True)
        a_hat, b_hat = normal_to_slopes(an)
        prior = alpha * anc
        zero = torch.zeros_like(depth)
        ci = torch.where(valid, conf_d, zero)
        n_new, _ = solve_slopes(prior + ci * s11, ci * s12, prior + ci * s22, prior * a_hat + ci * t1,
                                prior * b_hat + ci * t2, normal, ray=r)
        n_new = torch.where(valid, n_new, normal)
        mean_j = torch.where(total > 0, sw / torch.where(total > 0, total, torch.ones_like(total)), zero)
        sup_n = (torch.minimum(ci, mean_j) * plane_fit_quality(n_new, s11, s12, s22, t1, t2, szz)).clamp(0, 1)
        normal = n_new
        conf_n = _evolve(conf_n, decay * sup_n, depth > 0)
    return depth, normal, conf_d, conf_n
