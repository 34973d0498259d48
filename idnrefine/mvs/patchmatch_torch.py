"""PatchMatch's kernels in torch: the same stage as the numba kernels, vectorised, for CUDA.

:func:`idnrefine.mvs.patchmatch.patch_match` runs one of two back ends per stage: the numba kernels
(the CPU default) or these functions (``device="cuda"``, ``backend="torch"``, or a machine without
numba). They follow the numba kernels step for step so the two give the same maps:

- the random numbers are the same splitmix64 hash of (seed, stage, iteration, pixel, draw),
  computed in int64 with wrap-around (:func:`hash_uniform`), so both draw the same hypotheses;
- one checkerboard colour is updated at once from the other colour's planes, as the numba kernel's
  parallel rows do, so there is no order to reproduce; the pixels are taken in chunks only to bound
  memory (a chunk reads the other colour and writes its own pixels);
- sequential "keep the new hypothesis if its cost is lower" is ``argmin`` over (current, new...),
  whose first index wins ties, as the strict ``<`` of the loop does.

The maths is float32 (the numba kernels' scalars are float64): NCC's moments are taken about the
window's mean, so float32 loses nothing where the one-pass ``E[s^2] - E[s]^2`` would.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch
import torch.nn.functional as F

Tensor = torch.Tensor


class StageConfig(Protocol):
    """The fields of :class:`~idnrefine.mvs.patchmatch.PatchMatchConfig` a stage reads (a protocol:
    this module does not import the driver's, which imports this one)."""

    sigma_spatial: float
    sigma_color: float
    bad_threshold: float
    n_good: int
    n_bad: int
    beta: float
    fallback_k: int


#: cost of a hypothesis a source cannot judge (as ``patchmatch.MAX_COST``)
MAX_COST = 2.0
#: elements of the largest per-chunk tensor ``(pixels, hypotheses, sources, window)``: 2^23 float32
#: are 32 MB (a few such tensors live at once); on CUDA 8x that
CHUNK_ELEMENTS = 1 << 23

_U64 = (1 << 64) - 1


def _s64(c: int) -> int:
    """An unsigned 64-bit constant as the int64 of the same bits."""
    c &= _U64
    return c - (1 << 64) if c >= 1 << 63 else c


_C1, _C2, _C3 = _s64(0x9E3779B97F4A7C15), _s64(0xBF58476D1CE4E5B9), _s64(0x94D049BB133111EB)


def _srl(z: Tensor, k: int) -> Tensor:
    """Logical right shift of int64 bits (torch's ``>>`` is arithmetic)."""
    return (z >> k) & ((1 << (64 - k)) - 1)


def hash_uniform(a: Tensor, b: int) -> Tensor:
    """The numba kernels' ``_hash(a, b)``: a uniform float64 in [0, 1) per int64 ``a`` (any shape).

    splitmix64's finaliser of ``a * C1 + b * C2`` (mod 2^64), int64 arithmetic wrapping as uint64."""
    z = a * _C1 + _s64(b * 0xBF58476D1CE4E5B9)
    z = (z ^ _srl(z, 30)) * _C2
    z = (z ^ _srl(z, 27)) * _C3
    z = z ^ _srl(z, 31)
    return _srl(z, 11).double() * (1.0 / 9007199254740992.0)


def facing(n: Tensor, ray: Tensor) -> Tensor:
    """Unit normals turned to face the camera: ``(..., 3)``, rays ``(..., 3)`` -> ``(..., 3)``."""
    n = n / (n.norm(dim=-1, keepdim=True) + 1e-12)
    return torch.where(((n * ray).sum(-1, keepdim=True) > 0), -n, n)


def random_normal(key: Tensor, salt: int, ray: Tensor) -> Tensor:
    """Normals uniform on the sphere, facing the camera: int64 ``key (...)``, ``ray (..., 3)``."""
    z = 2.0 * hash_uniform(key, salt) - 1.0
    phi = 2.0 * math.pi * hash_uniform(key, salt + 1)
    s = (1.0 - z * z).clamp_min(0).sqrt()
    n = torch.stack([s * phi.cos(), s * phi.sin(), z], -1).to(ray.dtype)
    return facing(n, ray)


def pixel_rays(kinv: Tensor, x: Tensor, y: Tensor) -> Tensor:
    """``K^-1 [x, y, 1]``: ``kinv (3, 3)``, ``x, y (...)`` -> ``(..., 3)``."""
    return x[..., None] * kinv[:, 0] + y[..., None] * kinv[:, 1] + kinv[:, 2]


def init_planes(h: int, w: int, kinv: Tensor, inv_near: float, inv_far: float, key: int) -> tuple[Tensor, Tensor]:
    """Random planes (the numba ``_init_kernel``): ``depth (h, w)``, ``normal (h, w, 3)`` on
    ``kinv``'s device, inverse depth uniform in ``[inv_far, inv_near]``."""
    dev = kinv.device
    y, x = torch.meshgrid(torch.arange(h, device=dev), torch.arange(w, device=dev), indexing="ij")
    p = key * (1 << 40) + y * w + x
    depth = 1.0 / (inv_far + (inv_near - inv_far) * hash_uniform(p, 1))
    ray = pixel_rays(kinv, x.to(kinv.dtype), y.to(kinv.dtype))
    return depth.to(kinv.dtype), random_normal(p, 2, ray)


def window_weights(
    ref: Tensor, wdy: Tensor, wdx: Tensor, sigma_s: float, sigma_c: float, min_var: float
) -> tuple[Tensor, Tensor]:
    """Normalised bilateral weights and the target window's weighted moments (``_weights_kernel``).

    Args:
        ref: ``(H, W)`` target intensities 0-255; wdy, wdx: ``(N,)`` int64 window offsets.
    Returns:
        ``wts (H, W, N)``, ``stats (H, W, 2)``: weighted mean and variance (-1 below ``min_var``).
    """
    h, w = ref.shape
    dev = ref.device
    ys = torch.arange(h, device=dev)[:, None, None]
    xs = torch.arange(w, device=dev)[None, :, None]
    vals = ref[(ys + wdy).clamp(0, h - 1), (xs + wdx).clamp(0, w - 1)]  # (H, W, N)
    d = vals - ref[..., None]
    spatial = (wdy * wdy + wdx * wdx).to(ref.dtype) / (2 * sigma_s * sigma_s)
    g = torch.exp(-spatial - d * d / (2 * sigma_c * sigma_c))
    g = g / g.sum(-1, keepdim=True)
    m = (g * vals).sum(-1)
    var = (g * (vals - m[..., None]) ** 2).sum(-1)
    return g, torch.stack([m, torch.where(var >= min_var, var, torch.full_like(var, -1.0))], -1)


@dataclass
class StageMaps:
    """One stage's inputs on the device (built by :func:`stage_maps`).

    Attributes:
        ref: ``(H, W)`` target; srcs: ``(S, Hs, Ws)`` sources; kinv: ``(3, 3)``; A: ``(S, 3, 3)``
        ``Ks R K^-1``; b: ``(S, 3)`` ``Ks t``; wts, stats: of :func:`window_weights`; wdy, wdx:
        ``(N,)`` window offsets; srcd: ``(S, Hs, Ws)`` sources' depths, Ainv ``(S, 3, 3)``, gw
        ``(S,)`` geometric weights (0: none), max_px: of the geometric pass.
    """

    ref: Tensor
    srcs: Tensor
    kinv: Tensor
    A: Tensor
    b: Tensor
    wts: Tensor
    stats: Tensor
    wdy: Tensor
    wdx: Tensor
    srcd: Tensor
    Ainv: Tensor
    gw: Tensor
    max_px: float


def stage_maps(
    ref: np.ndarray,
    srcs: np.ndarray,
    kinv: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    geo: tuple,
    wdy: np.ndarray,
    wdx: np.ndarray,
    sigma_s: float,
    sigma_c: float,
    min_var: float,
    device: torch.device,
) -> StageMaps:
    """The numpy maps of one stage (as the numba kernels take them) as :class:`StageMaps` on ``device``.

    ``geo``: ``(source depths (S, Hs, Ws), A^-1 (S, 3, 3), weights (S,), max_px)`` as the kernels'."""
    f = torch.float32

    def t(a, dtype=f):
        return torch.as_tensor(np.ascontiguousarray(a)).to(device=device, dtype=dtype)

    ref_t = t(ref)
    wdy_t, wdx_t = t(wdy, torch.int64), t(wdx, torch.int64)
    wts, stats = window_weights(ref_t, wdy_t, wdx_t, sigma_s, sigma_c, min_var)
    return StageMaps(
        ref=ref_t, srcs=t(srcs), kinv=t(kinv), A=t(A), b=t(b), wts=wts, stats=stats, wdy=wdy_t, wdx=wdx_t,
        srcd=t(geo[0]), Ainv=t(geo[1]), gw=t(geo[2]), max_px=float(geo[3]),
    )  # fmt: skip


def _bilinear(src: Tensor, su: Tensor, sv: Tensor) -> Tensor:
    """Bilinear samples of ``src (S, Hs, Ws)`` at pixels ``su, sv (P, M, S, K)`` (inside the image).

    ``grid_sample`` (align_corners: pixel centres at -1 and 1), 10x faster on the CPU than four
    gathers; its normalised float32 coordinates cost ~1e-3 of an intensity (0-255)."""
    s, hs, ws = src.shape
    p, m, _, k = su.shape
    g = torch.stack([su * (2.0 / (ws - 1)) - 1.0, sv * (2.0 / (hs - 1)) - 1.0], -1)  # (P, M, S, K, 2)
    g = g.permute(2, 0, 1, 3, 4).reshape(s, 1, p * m * k, 2)
    out = F.grid_sample(src[:, None], g, mode="bilinear", padding_mode="border", align_corners=True)
    return out.reshape(s, p, m, k).permute(1, 2, 0, 3)


def reprojection(m: StageMaps, x: Tensor, y: Tensor, d: Tensor) -> Tensor:
    """Forward-backward reprojection error (``_reprojection``), at most ``max_px``.

    Args:
        x, y: ``(P,)`` target pixels; d: ``(P, M)`` depths.
    Returns:
        ``(P, M, S)`` pixels.
    """
    hs, ws = m.srcd.shape[1], m.srcd.shape[2]
    Ap = torch.einsum("sij,pj->psi", m.A, torch.stack([x, y, torch.ones_like(x)], -1))  # (P, S, 3)
    X = d[:, :, None, None] * Ap[:, None] + m.b  # (P, M, S, 3): the point in each source's pixels
    z = X[..., 2]
    ok = z > 1e-9
    zs = torch.where(ok, z, torch.ones_like(z))
    u = X[..., 0] / zs
    v = X[..., 1] / zs
    iu = torch.floor(u + 0.5)
    iv = torch.floor(v + 0.5)
    ok = ok & (iu >= 0) & (iv >= 0) & (iu < ws) & (iv < hs)
    iu = iu.clamp(0, ws - 1).long()
    iv = iv.clamp(0, hs - 1).long()
    sidx = torch.arange(m.srcd.shape[0], device=d.device)
    ds = m.srcd[sidx, iv, iu]
    ok = ok & (ds > 0)
    q = torch.stack([ds * u - m.b[:, 0], ds * v - m.b[:, 1], ds - m.b[:, 2]], -1)  # (P, M, S, 3)
    r = (m.Ainv @ q[..., None]).squeeze(-1)
    ok = ok & (r[..., 2] > 1e-9)
    rz = torch.where(ok, r[..., 2], torch.ones_like(r[..., 2]))
    ex = r[..., 0] / rz - x[:, None, None]
    ey = r[..., 1] / rz - y[:, None, None]
    e = (ex * ex + ey * ey).sqrt().clamp_max(m.max_px)
    return torch.where(ok, e, torch.full_like(e, m.max_px))


def view_costs(m: StageMaps, x: Tensor, y: Tensor, d: Tensor, n: Tensor) -> Tensor:
    """Per-source ``1 - NCC`` (``_all_costs`` with every source): 2 where a source cannot judge.

    Args:
        x, y: ``(P,)`` integer-valued target pixels (float); d: ``(P, M)`` plane depths at them;
            n: ``(P, M, 3)`` plane normals.
    Returns:
        ``(P, M, S)`` costs in [0, 2], plus ``gw * reprojection error`` where the pass is geometric.
    """
    h, w = m.ref.shape
    _, hs, ws = m.srcs.shape
    xi, yi = x.long(), y.long()
    ray = pixel_rays(m.kinv, x, y)  # (P, 3)
    c = d * (n * ray[:, None]).sum(-1)  # plane n.X = c
    mv = (n @ m.kinv) / c[..., None]  # K^-T n / c: (P, M, 3)
    H = m.A + m.b[..., None] * mv[:, :, None, None, :]  # (P, M, S, 3, 3): H = A + b m^T
    u = (xi[:, None] + m.wdx).clamp(0, w - 1)  # (P, K)
    v = (yi[:, None] + m.wdy).clamp(0, h - 1)
    uf = u.to(d.dtype)[:, None, None]  # (P, 1, 1, K)
    vf = v.to(d.dtype)[:, None, None]

    def row(i: int, a: Tensor, bb: Tensor) -> Tensor:
        return H[..., i, 0, None] * a + H[..., i, 1, None] * bb + H[..., i, 2, None]

    # the window's centre must land inside the source
    xc, yc = x[:, None, None, None], y[:, None, None, None]
    zc = row(2, xc, yc)[..., 0]
    zcs = torch.where(zc > 1e-9, zc, torch.ones_like(zc))
    cu = row(0, xc, yc)[..., 0] / zcs
    cv = row(1, xc, yc)[..., 0] / zcs
    ok = (zc > 1e-9) & (cu >= 0) & (cv >= 0) & (cu <= ws - 1.0) & (cv <= hs - 1.0)
    z = row(2, uf, vf)  # (P, M, S, K)
    ok = ok & (z > 1e-9).all(-1)
    iz = 1.0 / torch.where(z > 1e-9, z, torch.ones_like(z))
    su = (row(0, uf, vf) * iz).clamp(0.0, ws - 1.001)
    sv = (row(1, uf, vf) * iz).clamp(0.0, hs - 1.001)
    del z, iz
    s = _bilinear(m.srcs, su, sv)  # (P, M, S, K)
    del su, sv
    g = m.wts[yi, xi][:, None, None]  # (P, 1, 1, K)
    refw = m.ref[v, u][:, None, None]
    st = m.stats[yi, xi]  # (P, 2)
    ms = (g * s).sum(-1, keepdim=True)
    sc = s - ms
    vs = (g * sc * sc).sum(-1)
    cov = (g * sc * (refw - st[:, 0, None, None, None])).sum(-1)
    vr = st[:, 1, None, None]
    ok = ok & (vr > 0) & (vs >= 1e-6)
    ncc = cov / (vr.clamp_min(1e-12) * vs.clamp_min(1e-12)).sqrt()
    cost = torch.where(ok, (1.0 - ncc).clamp(0.0, MAX_COST), torch.full_like(ncc, MAX_COST))
    if bool((m.gw > 0).any()):
        geo = (cost + m.gw * reprojection(m, x, y, d)).clamp_max(MAX_COST - 1e-3)
        cost = torch.where((m.gw > 0) & (cost < MAX_COST), geo, cost)
    return cost


def _chunks(total: int, per_item: int, device: torch.device) -> list[tuple[int, int]]:
    """``[start, stop)`` ranges of at most ``CHUNK_ELEMENTS / per_item`` items (8x on CUDA)."""
    budget = CHUNK_ELEMENTS * (8 if device.type == "cuda" else 1)
    step = max(1, budget // max(1, per_item))
    return [(i, min(total, i + step)) for i in range(0, total, step)]


def score(m: StageMaps, depth: Tensor, normal: Tensor, fallback_k: int) -> tuple[Tensor, Tensor]:
    """Per-source costs of the current planes and their cost (``_score_kernel``).

    Args:
        depth: ``(H, W)``; normal: ``(H, W, 3)``.
    Returns:
        ``vcost (S, H, W)``, ``cost (H, W)``: mean of the ``fallback_k`` lowest.
    """
    h, w = depth.shape
    s = m.srcs.shape[0]
    dev = depth.device
    y, x = torch.meshgrid(torch.arange(h, device=dev), torch.arange(w, device=dev), indexing="ij")
    y, x = y.reshape(-1), x.reshape(-1)
    out = torch.empty(h * w, s, device=dev, dtype=depth.dtype)
    dflat, nflat = depth.reshape(-1), normal.reshape(-1, 3)
    for a, e in _chunks(h * w, s * m.wdy.numel(), dev):
        out[a:e] = view_costs(m, x[a:e].to(depth.dtype), y[a:e].to(depth.dtype), dflat[a:e, None], nflat[a:e, None])[
            :, 0
        ]
    k = min(fallback_k, s)
    cost = out.sort(-1).values[:, :k].mean(-1)
    return out.T.reshape(s, h, w).contiguous(), cost.reshape(h, w)


@dataclass(frozen=True)
class PassParams:
    """Scalars of one checkerboard half-iteration (as ``_pass_kernel``'s arguments)."""

    colour: int
    it: int
    key: int
    inv_near: float
    inv_far: float
    perturb: float
    good_thr: float
    bad_thr: float
    n_good: int
    n_bad: int
    beta: float
    fallback_k: int


def checker_pass(
    m: StageMaps,
    regions: tuple[Tensor, Tensor, Tensor],
    depth: Tensor,
    normal: Tensor,
    vcost: Tensor,
    cost: Tensor,
    nviews: Tensor,
    p: PassParams,
) -> None:
    """One checkerboard half-iteration in place (``_pass_kernel``): the pixels of ``p.colour`` take the
    best of their plane, 8 propagated candidates and 6 refinements under per-pixel view weights.

    Args:
        regions: ``dy (8, 11)``, ``dx (8, 11)`` int64 and ``count (8,)`` of ``checkerboard_regions``.
        depth: ``(H, W)``; normal: ``(H, W, 3)``; vcost: ``(S, H, W)``; cost: ``(H, W)``;
            nviews: ``(H, W)`` int64. Updated at the pixels of ``p.colour``.
    """
    h, w = depth.shape
    s = m.srcs.shape[0]
    dev = depth.device
    dt = depth.dtype
    rdy, rdx, rcount = regions
    y, x = torch.meshgrid(torch.arange(h, device=dev), torch.arange(w, device=dev), indexing="ij")
    sel = ((x + y) % 2) == p.colour
    ys, xs = y[sel], x[sel]
    used = torch.arange(rdy.shape[1], device=dev)[None] < rcount[:, None]  # (8, 11)
    d_lo, d_hi = 1.0 / p.inv_near, 1.0 / p.inv_far
    per_pixel = 14 * s * m.wdy.numel()
    for a, e in _chunks(ys.numel(), per_pixel, dev):
        py, px = ys[a:e], xs[a:e]
        fx, fy = px.to(dt), py.to(dt)
        ray = pixel_rays(m.kinv, fx, fy)  # (P, 3)
        # 1. candidates: per region, the plane of the neighbour with the lowest cost
        qy = py[:, None, None] + rdy
        qx = px[:, None, None] + rdx  # (P, 8, 11)
        inb = used & (qx >= 0) & (qx < w) & (qy >= 0) & (qy < h)
        qyc, qxc = qy.clamp(0, h - 1), qx.clamp(0, w - 1)
        qc = torch.where(inb, cost[qyc, qxc], torch.full_like(qyc, math.inf, dtype=dt))
        k = qc.argmin(-1, keepdim=True)  # first of the lowest, as the loop's strict <
        has = inb.any(-1)
        by, bx = qyc.gather(-1, k)[..., 0], qxc.gather(-1, k)[..., 0]  # (P, 8)
        nq = normal[by, bx]  # (P, 8, 3)
        qray = pixel_rays(m.kinv, bx.to(dt), by.to(dt))
        den = (nq * ray[:, None]).sum(-1)
        dp = depth[by, bx] * (nq * qray).sum(-1) / torch.where(den < -1e-6, den, -torch.ones_like(den))
        valid = has & (den < -1e-6) & (dp >= d_lo) & (dp <= d_hi)
        dp = torch.where(valid, dp, torch.ones_like(dp))
        cc = view_costs(m, fx, fy, dp, nq)  # (P, 8, S)
        # 2. view weights from the candidates' cost matrix (ACMH)
        vm = valid[..., None]
        good = vm & (cc < p.good_thr)
        bad = vm & (cc > p.bad_thr)
        ng = good.sum(1)
        nb = bad.sum(1)
        lw = torch.where(good, torch.exp(-cc * cc / (2 * p.beta * p.beta)), torch.zeros_like(cc)).sum(1)
        wv = torch.where((ng > p.n_good) & (nb < p.n_bad), lw / ng.clamp_min(1), torch.zeros_like(lw))  # (P, S)
        nsel = (wv > 0).sum(-1)
        cur_v = vcost[:, py, px].T  # (P, S)
        # no source trusted: the fallback_k best sources of the current plane or a candidate
        best = torch.minimum(cur_v, torch.where(vm, cc, torch.full_like(cc, math.inf)).amin(1))
        lim = best.sort(-1).values[:, min(p.fallback_k, s) - 1 : min(p.fallback_k, s)]
        fb = ((best <= lim) & (best < MAX_COST)).to(dt)
        wv = torch.where((nsel == 0)[:, None], fb, wv)
        wsum = wv.sum(-1)
        active = wsum > 0
        ws_ = torch.where(active, wsum, torch.ones_like(wsum))
        # 3. the best of current and candidates under these weights
        cur = (wv * cur_v).sum(-1) / ws_
        cand = torch.where(valid, (wv[:, None] * cc).sum(-1) / ws_[:, None], torch.full_like(dp, math.inf))
        bi = torch.cat([cur[:, None], cand], 1).argmin(1)  # 0: keep the current plane
        take = bi > 0
        ci = (bi - 1).clamp_min(0)
        d0 = torch.where(take, dp.gather(1, ci[:, None])[:, 0], depth[py, px])
        n0 = torch.where(take[:, None], nq[torch.arange(len(ci), device=dev), ci], normal[py, px])
        v0 = torch.where(take[:, None], cc[torch.arange(len(ci), device=dev), ci], cur_v)
        cur = torch.minimum(cur, cand.amin(1))
        # 4. refinement: random and perturbed depths and normals (the numba kernel's draws)
        key = ((p.key * (1 << 20) + p.it * 2 + p.colour) * (1 << 24)) + py * w + px
        d_rand = (1.0 / (p.inv_far + (p.inv_near - p.inv_far) * hash_uniform(key, 11))).to(dt)
        r_n = random_normal(key, 12, ray)
        d_pert = (d0 * (1.0 + p.perturb * (2.0 * hash_uniform(key, 14).to(dt) - 1.0))).clamp(d_lo, d_hi)
        jitter = torch.stack([2.0 * hash_uniform(key, 15 + i).to(dt) - 1.0 for i in range(3)], -1)
        q_n = facing(n0 + p.perturb * jitter, ray)
        hd = torch.stack([d_rand, d0, d_rand, d_pert, d0, d_pert], 1)  # (P, 6)
        hn = torch.stack([n0, r_n, r_n, n0, q_n, q_n], 1)  # (P, 6, 3)
        hvalid = (hn * ray[:, None]).sum(-1) < -1e-6
        hc = view_costs(m, fx, fy, hd, hn)  # (P, 6, S)
        rc = torch.where(hvalid, (wv[:, None] * hc).sum(-1) / ws_[:, None], torch.full_like(hd, math.inf))
        ri = torch.cat([cur[:, None], rc], 1).argmin(1)
        rtake = ri > 0
        rj = (ri - 1).clamp_min(0)
        ar = torch.arange(len(rj), device=dev)
        d1 = torch.where(rtake, hd[ar, rj], d0)
        n1 = torch.where(rtake[:, None], hn[ar, rj], n0)
        v1 = torch.where(rtake[:, None], hc[ar, rj], v0)
        c1 = torch.minimum(cur, rc.amin(1))
        # pixels with no source to judge them keep everything (the kernel's `continue`)
        pa, xa = py[active], px[active]
        depth[pa, xa] = d1[active]
        normal[pa, xa] = n1[active]
        vcost[:, pa, xa] = v1[active].T
        cost[pa, xa] = c1[active]
        nviews[pa, xa] = nsel[active]


def run_stage(
    ref: np.ndarray,
    srcs: np.ndarray,
    kinv: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    geo: tuple,
    wdy: np.ndarray,
    wdx: np.ndarray,
    regions: tuple[np.ndarray, np.ndarray, np.ndarray],
    depth: np.ndarray,
    normal: np.ndarray,
    *,
    cfg: StageConfig,
    passes: list[tuple[int, int, float, float]],
    key: int,
    inv_near: float,
    inv_far: float,
    min_var: float,
    device: torch.device,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One stage of :func:`~idnrefine.mvs.patchmatch.patch_match` on ``device``: score the start
    planes, then the red-black half-iterations ``passes`` (``(iteration, colour, good threshold,
    perturbation)``, the driver's schedule). Arrays as the numba kernels take them.

    Returns:
        numpy ``depth (H, W)``, ``normal (H, W, 3)`` float64, ``cost (H, W)``, ``nviews (H, W)`` int64.
    """
    m = stage_maps(ref, srcs, kinv, A, b, geo, wdy, wdx, cfg.sigma_spatial, cfg.sigma_color, min_var, device)
    rdy, rdx, rcount = (torch.as_tensor(r, device=device) for r in regions)
    d = torch.as_tensor(depth, dtype=torch.float32, device=device).contiguous()
    n = torch.as_tensor(normal, dtype=torch.float32, device=device).contiguous()
    vcost, cost = score(m, d, n, cfg.fallback_k)
    nviews = torch.zeros(d.shape, dtype=torch.int64, device=device)
    for it, colour, good, perturb in passes:
        pp = PassParams(
            colour, it, key, inv_near, inv_far, perturb,
            good, cfg.bad_threshold, cfg.n_good, cfg.n_bad, cfg.beta, cfg.fallback_k,
        )  # fmt: skip
        checker_pass(m, (rdy, rdx, rcount), d, n, vcost, cost, nviews, pp)

    def back(t: Tensor, dtype=np.float64) -> np.ndarray:
        return t.cpu().numpy().astype(dtype)

    return back(d), back(n), back(cost), back(nviews, np.int64)
