"""Coarse-to-fine pyramid for densification (a departure from the paper, see docs/solver.md).

The paper's single-scale propagation moves information at most ~10 px per iteration, so sparse
input (COLMAP's SfM points: 0.1–2 % of pixels) cannot be filled in 10 iterations. We solve on a
pyramid of 2x2-pooled maps, coarsest first, and hand each level's solution to the next finer one
as a *prior* for the pixels whose own measurement is less confident than the prior.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from idnrefine.geometry import norm3, rays, scale_intrinsics

Tensor = torch.Tensor

#: pooling weights are ``c ** SHARPNESS``: among measurements of similar confidence the block
#: averages (noise drops), one confident measurement among poor ones wins (outliers don't blend in)
SHARPNESS = 4.0


def next_size(h: int, w: int) -> tuple[int, int]:
    return (h + 1) // 2, (w + 1) // 2


def reaches_everywhere(measured: Tensor, reach: int) -> bool:
    """Whether every pixel lies within ``reach`` px (Chebyshev) of a measured one.

    Separable max-pooling of the ``(B, 1, H, W)`` bool mask: O(reach) per pixel, not O(reach²).
    """
    if bool(measured.all()):  # dense input: nothing to dilate (the pooling below is ~0.1 s at 4 MP)
        return True
    m = measured.to(torch.float32)
    k = 2 * reach + 1
    m = F.max_pool2d(m, (1, k), stride=1, padding=(0, reach)) if reach > 0 else m
    m = F.max_pool2d(m, (k, 1), stride=1, padding=(reach, 0)) if reach > 0 else m
    return bool((m > 0).all())


def want_coarser(measured: Tensor, reach: int, min_coverage: float = 0.5) -> bool:
    """Whether to add a coarser level below this one.

    Halve until at least ``min_coverage`` of the pixels carry data (plane fits need neighbours:
    0.5 % sparse input reaches ~70 % after four halvings) *and* every hole is within ``reach`` px
    of data (so that a few iterations fill it from its rim). Dense input with small holes stays
    at one or two levels: pooling blurs depth edges, and the finest level that can fill a hole is
    the most accurate one. Never below 2 px.
    """
    h, w = measured.shape[-2:]
    if max(h, w) <= 2:
        return False
    # one count (a float mean of the mask took 11 ms at 4 MP, its float copy included)
    count = int(measured.count_nonzero())
    if count == 0:
        return False
    if count < min_coverage * measured.numel():
        return True
    return count < measured.numel() and not reaches_everywhere(measured, reach)


def _pad_even(x: Tensor) -> Tensor:
    h, w = x.shape[-2:]
    return F.pad(x, (0, w % 2, 0, h % 2))


def _blocks(x: Tensor) -> Tensor:
    b, c, h, w = x.shape
    return x.view(b, c, h // 2, 2, w // 2, 2)


def pool(x: Tensor, weight: Tensor) -> tuple[Tensor, Tensor]:
    """Weighted 2x2 mean (odd sizes padded with zero weight).

    Args:
        x: ``(B, C, H, W)``; weight ``(B, 1, H, W)`` >= 0.
    Returns:
        ``(B, C, ceil(H/2), ceil(W/2))`` mean (0 where no weight) and the summed weight.
    """
    xw = _blocks(_pad_even(x * weight)).sum((3, 5))
    ws = _blocks(_pad_even(weight)).sum((3, 5))
    has = ws > 0
    return torch.where(has, xw / torch.where(has, ws, torch.ones_like(ws)), torch.zeros_like(xw)), ws


def downsample(
    depth: Tensor, normal: Tensor, conf_d: Tensor, conf_n: Tensor, image: Tensor, K: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """One pyramid level down: maps ``(B, C, H, W)`` -> ``(B, C, ceil(H/2), ceil(W/2))``, K for it.

    Depth and its confidence pool with weights ``c_d^SHARPNESS``; normals (renormalised) and their
    confidence with ``c_n^SHARPNESS``; the image by a plain mean of the pixels that exist.
    """
    wd = conf_d**SHARPNESS
    d2, _ = pool(depth, wd)
    cd2, _ = pool(conf_d, wd)
    wn = conf_n**SHARPNESS
    n2, _ = pool(normal, wn)
    cn2, _ = pool(conf_n, wn)
    norm = norm3(n2)
    good = norm > 1e-6
    n2 = torch.where(good, n2 / torch.where(good, norm, torch.ones_like(norm)), torch.zeros_like(n2))
    n2 = n2 + (~good).to(n2.dtype) * torch.tensor([0.0, 0.0, -1.0], dtype=n2.dtype, device=n2.device).view(1, 3, 1, 1)
    cn2 = torch.where(good, cn2, torch.zeros_like(cn2))
    img2, _ = pool(image, torch.ones_like(image[:, :1]))
    return d2, n2, cd2, cn2, img2, scale_intrinsics(K, 0.5)


def upsample_prior(
    depth_c: Tensor,
    normal_c: Tensor,
    conf_d_c: Tensor,
    conf_n_c: Tensor,
    image_c: Tensor,
    K_c: Tensor,
    image_f: Tensor,
    K_f: Tensor,
    sigma_color: float,
    max_color_exponent: float,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """A coarse level's solution as the prior of the next finer level (joint bilateral, along planes).

    Each fine pixel looks at its four nearest coarse pixels; each contributes the depth where the
    fine ray meets its plane (plane-induced, so slanted planes stay exact across the level change),
    weighted by bilinear position, colour similarity (capped like the affinity) and confidence.
    Nearest-parent upsampling instead leaves 2^L-px blocks in filled holes.

    Args:
        depth_c, conf_d_c, conf_n_c: ``(B, 1, h, w)``; normal_c, image_c ``(B, 3, h, w)``;
        image_f ``(B, 3, H, W)``; K_c, K_f ``(B, 3, 3)``.
    Returns:
        depth, normal, depth confidence, normal confidence at ``(H, W)``.
    """
    from idnrefine.solver.steps import propagate  # steps imports nothing from here; no cycle

    hc, wc = depth_c.shape[-2:]
    hf, wf = image_f.shape[-2:]
    dev, dt = depth_c.device, depth_c.dtype
    # fine u = 2 u_c + 0.5  =>  u_c = (u - 0.5) / 2
    vc = (torch.arange(hf, device=dev, dtype=dt) - 0.5) / 2
    uc = (torch.arange(wf, device=dev, dtype=dt) - 0.5) / 2
    v0, u0 = torch.floor(vc), torch.floor(uc)
    r_c = rays(K_c, hc, wc)
    r_f = rays(K_f, hf, wf)
    zero = torch.zeros_like(image_f[:, :1])
    num_d, den_d, num_n, den_n, wsum = zero, zero, torch.zeros_like(image_f), zero, zero
    for oy in (0, 1):
        for ox in (0, 1):
            iy, ix = v0 + oy, u0 + ox
            wy = (1 - (vc - iy).abs()) * ((iy >= 0) & (iy < hc)).to(dt)
            wx = (1 - (uc - ix).abs()) * ((ix >= 0) & (ix < wc)).to(dt)
            iy_, ix_ = iy.clamp(0, hc - 1).long(), ix.clamp(0, wc - 1).long()

            def g(x: Tensor, iy_: Tensor = iy_, ix_: Tensor = ix_) -> Tensor:
                return x[:, :, iy_[:, None], ix_[None, :]]

            d_g, n_g, cd_g, cn_g = g(depth_c), g(normal_c), g(conf_d_c), g(conf_n_c)
            colour = (((image_f - g(image_c)) ** 2).sum(1, keepdim=True) / sigma_color).clamp(max=max_color_exponent)
            wpos = (wy[:, None] * wx[None, :])[None, None] * torch.exp(-colour)
            d_p, ok = propagate(d_g, n_g, g(r_c), r_f)
            d_p = torch.where(ok, d_p, d_g)
            wpos = wpos * (d_g > 0).to(dt)
            num_d = num_d + wpos * cd_g * d_p
            den_d = den_d + wpos * cd_g
            num_n = num_n + wpos * cn_g * n_g
            den_n = den_n + wpos * cn_g
            wsum = wsum + wpos

    def ratio(a: Tensor, b: Tensor) -> Tensor:
        ok = b > 0
        return torch.where(ok, a / torch.where(ok, b, torch.ones_like(b)), torch.zeros_like(a))

    depth = ratio(num_d, den_d)
    normal = ratio(num_n, den_n)
    nn = norm3(normal)
    good = nn > 1e-6
    normal = torch.where(good, normal / torch.where(good, nn, torch.ones_like(nn)), torch.zeros_like(normal))
    normal = normal + (~good).to(dt) * torch.tensor([0.0, 0.0, -1.0], dtype=dt, device=dev).view(1, 3, 1, 1)
    return depth, normal, ratio(den_d, wsum), torch.where(good, ratio(den_n, wsum), zero)
