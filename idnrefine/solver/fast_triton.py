"""The fused level iteration as Triton kernels (CUDA): the maths of ``solver.fast`` per pixel block.

One program handles ``BLOCK`` pixels; each D-step / N-step visits the 16 neighbours once with
the sums in registers, in float32 (the maps' dtype on GPU), Jacobi double buffers for the D-step,
normals and their confidence updated in place by the N-step (it reads no neighbour normal).

Status: checked against the torch reference only under Triton's CPU interpreter
(``TRITON_INTERPRET=1``, ``tests/test_fast_triton.py``); on a CUDA device the same test runs
compiled. No timing on a GPU has been taken yet (``benchmarks/solver.py --device cuda``).
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import torch

from idnrefine.geometry import FIT_SPREAD, SLOPE_LIMIT, neighbour_offsets
from idnrefine.solver.steps import MAX_DEPTH_RATIO, PLANE_EPS

Tensor = torch.Tensor
CONF_EPS = 1e-6
REL_EPS = 1e-6
BLOCK = 256

try:
    import triton
    import triton.language as tl

    HAVE_TRITON = True
except Exception:  # pragma: no cover - CPU builds of torch ship no triton
    HAVE_TRITON = False


def available() -> bool:
    """Triton importable and a CUDA device present (the ``auto`` backend's test)."""
    return HAVE_TRITON and torch.cuda.is_available() and os.environ.get("IDNREFINE_NO_TRITON", "") == ""


if HAVE_TRITON:

    @triton.jit
    def _slopes(nx, ny, nz, limit):
        tiny = tl.where(nz < 0, -1e-6, 1e-6)
        nz = tl.where(tl.abs(nz) > 1e-6, nz, tiny)
        a = tl.minimum(tl.maximum(-nx / nz, -limit), limit)
        b = tl.minimum(tl.maximum(-ny / nz, -limit), limit)
        return a, b

    @triton.jit
    def _pixel_block(H, W, BLOCK: tl.constexpr):
        """This program's ``BLOCK`` flat pixel indices, their mask, rows, columns and ``H * W``."""
        p = tl.program_id(0) * BLOCK + tl.arange(0, BLOCK)
        HW = H * W
        return p, p < HW, p // W, p % W, HW

    @triton.jit
    def _load_kinv(kinv):
        """The nine entries of the row-major ``K^-1``."""
        return (
            tl.load(kinv + 0),
            tl.load(kinv + 1),
            tl.load(kinv + 2),
            tl.load(kinv + 3),
            tl.load(kinv + 4),
            tl.load(kinv + 5),
            tl.load(kinv + 6),
            tl.load(kinv + 7),
            tl.load(kinv + 8),
        )

    @triton.jit
    def _ray(k00, k01, k02, k10, k11, k12, k20, k21, k22, xf, yf):
        """``K^-1 (x, y, 1)``."""
        return k00 * xf + k01 * yf + k02, k10 * xf + k11 * yf + k12, k20 * xf + k21 * yf + k22

    @triton.jit
    def _neighbour(k, dxs, dys, aff, p, m, y, x, H, W, HW):
        """Neighbour ``k`` of each pixel: its offset, position, flat index, whether it lies inside
        the image (pixels outside get weight 0) and the affinity to it."""
        dy = tl.load(dys + k)
        dx = tl.load(dxs + k)
        yj = y + dy
        xj = x + dx
        inside = m & (yj >= 0) & (yj < H) & (xj >= 0) & (xj < W)
        a = tl.load(aff + k * HW + p, mask=inside, other=0.0)
        return dx, dy, xj, yj, yj * W + xj, inside, a

    @triton.jit
    def _d_kernel(
        depth,
        normal,
        cd,
        cn,
        ad,
        ac,
        aff,
        dys,
        dxs,
        kinv,
        H,
        W,
        NK,
        alpha,
        decay,
        plane_eps,
        ratio_max,
        conf_eps,
        blend,
        inv_full,
        out_d,
        out_cd,
        BLOCK: tl.constexpr,
        INVERSE: tl.constexpr,
    ):
        p, m, y, x, HW = _pixel_block(H, W, BLOCK)
        k00, k01, k02, k10, k11, k12, k20, k21, k22 = _load_kinv(kinv)
        rx, ry, rz = _ray(k00, k01, k02, k10, k11, k12, k20, k21, k22, x.to(tl.float32), y.to(tl.float32))
        lim = -plane_eps * tl.sqrt(tl.maximum(rx * rx + ry * ry + rz * rz, 1e-20))
        a_c = alpha * tl.load(ac + p, mask=m, other=0.0)
        a_d = tl.load(ad + p, mask=m, other=0.0)
        if INVERSE:  # mean="inverse": the weighted mean of inverse depths (steps.d_step)
            a_d = tl.where(a_d > 0.0, 1.0 / tl.where(a_d > 0.0, a_d, 1.0), 0.0)
        num = a_c * a_d
        den = a_c
        vouch = tl.zeros([BLOCK], dtype=tl.float32)
        total = tl.zeros([BLOCK], dtype=tl.float32)
        fb_num = tl.zeros([BLOCK], dtype=tl.float32)
        fb_den = tl.zeros([BLOCK], dtype=tl.float32)
        fb_vouch = tl.zeros([BLOCK], dtype=tl.float32)
        rmin = 1.0 / ratio_max
        for k in range(NK):
            dx, dy, xj, yj, j, inside, a = _neighbour(k, dxs, dys, aff, p, m, y, x, H, W, HW)
            d_j = tl.load(depth + j, mask=inside, other=0.0)
            nx = tl.load(normal + j, mask=inside, other=0.0)
            ny = tl.load(normal + HW + j, mask=inside, other=0.0)
            nz = tl.load(normal + 2 * HW + j, mask=inside, other=0.0)
            c_dj = tl.load(cd + j, mask=inside, other=0.0)
            c_nj = tl.load(cn + j, mask=inside, other=0.0)
            dxf = dx.to(tl.float32)
            dyf = dy.to(tl.float32)
            sx = k00 * dxf + k01 * dyf
            sy = k10 * dxf + k11 * dyf
            sz = k20 * dxf + k21 * dyf
            pden = nx * rx + ny * ry + nz * rz
            pnum = nx * (rx + sx) + ny * (ry + sy) + nz * (rz + sz)
            front = pden < lim
            ratio = pnum / tl.where(front, pden, -1.0)
            has_j = d_j > 0.0
            ok = front & (ratio > rmin) & (ratio < ratio_max) & has_j
            # blend (1.0): weight c_d w, slope scaled by c_n (steps.d_step); 0.0: the paper's planes
            cw = c_dj * (c_nj + blend * (1.0 - c_nj)) * a
            s_j = tl.minimum(c_nj * inv_full, 1.0)
            ratio = ratio - blend * (1.0 - s_j) * (ratio - 1.0)
            wv = tl.where(ok, cw, 0.0)
            fb = tl.where(has_j & (~ok), cw, 0.0)
            ca = c_dj * a
            val = d_j * ratio
            d_v = d_j
            if INVERSE:
                val = 1.0 / tl.where(ok, val, 1.0)
                d_v = 1.0 / tl.where(has_j, d_j, 1.0)
            num += wv * val
            den += wv
            vouch += tl.where(wv > 0.0, ca, 0.0)
            fb_num += fb * d_v
            fb_den += fb
            fb_vouch += tl.where(fb > 0.0, ca, 0.0)
            total += a
        d_i = tl.load(depth + p, mask=m, other=0.0)
        if INVERSE:  # weights over weighted inverse depths
            num, den = den, num
            fb_num, fb_den = fb_den, fb_num
            has = (den > 0.0) & (num > 0.0)
        else:
            has = den > 0.0
        new = tl.where(has, num / tl.where(has, den, 1.0), d_i)
        use_fb = (~has) & (d_i <= 0.0) & (fb_den > 0.0)
        new = tl.where(use_fb, fb_num / tl.where(use_fb, fb_den, 1.0), new)
        v = tl.where(use_fb, 0.1 * fb_vouch, vouch)
        sup = tl.where(total > 0.0, v / tl.where(total > 0.0, total, 1.0), 0.0)
        sup = decay * tl.minimum(tl.maximum(sup, 0.0), 1.0)
        c_i = tl.load(cd + p, mask=m, other=0.0)
        raised = tl.maximum(c_i, tl.maximum(sup, conf_eps))
        c_new = tl.where(sup > 0.0, raised, c_i)
        tl.store(out_d + p, new, mask=m)
        tl.store(out_cd + p, tl.where(new > 0.0, c_new, 0.0), mask=m)

    @triton.jit
    def _n_kernel(
        depth,
        cd,
        normal,
        cn,
        an,
        anc,
        aff,
        dys,
        dxs,
        kinv,
        H,
        W,
        NK,
        focal,
        alpha,
        decay,
        limit,
        rel_eps,
        fit_spread,
        conf_eps,
        BLOCK: tl.constexpr,
    ):
        p, m, y, x, HW = _pixel_block(H, W, BLOCK)
        k00, k01, k02, k10, k11, k12, k20, k21, k22 = _load_kinv(kinv)
        rx, ry, rz = _ray(k00, k01, k02, k10, k11, k12, k20, k21, k22, x.to(tl.float32), y.to(tl.float32))
        d_i = tl.load(depth + p, mask=m, other=0.0)
        valid = d_i > 0.0
        px = d_i * rx
        py = d_i * ry
        pz = d_i * rz
        scale = focal / tl.where(valid, d_i, 1.0)
        s11 = tl.zeros([BLOCK], dtype=tl.float32)
        s12 = tl.zeros([BLOCK], dtype=tl.float32)
        s22 = tl.zeros([BLOCK], dtype=tl.float32)
        t1 = tl.zeros([BLOCK], dtype=tl.float32)
        t2 = tl.zeros([BLOCK], dtype=tl.float32)
        szz = tl.zeros([BLOCK], dtype=tl.float32)
        sw = tl.zeros([BLOCK], dtype=tl.float32)
        total = tl.zeros([BLOCK], dtype=tl.float32)
        for k in range(NK):
            dx, dy, xj, yj, j, inside, a = _neighbour(k, dxs, dys, aff, p, m, y, x, H, W, HW)
            wk = tl.load(cd + j, mask=inside, other=0.0) * a
            d_j = tl.load(depth + j, mask=inside, other=0.0)
            qx, qy, qz = _ray(k00, k01, k02, k10, k11, k12, k20, k21, k22, xj.to(tl.float32), yj.to(tl.float32))
            dp = (d_j * qx - px) * scale
            dq = (d_j * qy - py) * scale
            dz = (d_j * qz - pz) * scale
            s11 += wk * dp * dp
            s12 += wk * dp * dq
            s22 += wk * dq * dq
            t1 += wk * dp * dz
            t2 += wk * dq * dz
            szz += wk * dz * dz
            sw += wk
            total += a
        ox = tl.load(normal + p, mask=m, other=0.0)
        oy = tl.load(normal + HW + p, mask=m, other=0.0)
        oz = tl.load(normal + 2 * HW + p, mask=m, other=-1.0)
        a_hat, b_hat = _slopes(
            tl.load(an + p, mask=m, other=0.0),
            tl.load(an + HW + p, mask=m, other=0.0),
            tl.load(an + 2 * HW + p, mask=m, other=-1.0),
            limit,
        )
        prior = alpha * tl.load(anc + p, mask=m, other=0.0)
        ci = tl.where(valid, tl.load(cd + p, mask=m, other=0.0), 0.0)
        a11 = prior + ci * s11
        a12 = ci * s12
        a22 = prior + ci * s22
        b1 = prior * a_hat + ci * t1
        b2 = prior * b_hat + ci * t2
        s = a11 + a22
        ok_s = (s > 0.0) & (s < 3.4e38)  # finite (NaN fails s > 0)
        s = tl.where(ok_s, s, 1.0)
        a11 = a11 / s
        a12 = a12 / s
        a22 = a22 / s
        b1 = b1 / s
        b2 = b2 / s
        det = a11 * a22 - a12 * a12
        ok = valid & ok_s & (det > rel_eps) & (det < 3.4e38)
        det = tl.where(ok, det, 1.0)
        sa = tl.minimum(tl.maximum(tl.where(ok, (a22 * b1 - a12 * b2) / det, 0.0), -limit), limit)
        sb = tl.minimum(tl.maximum(tl.where(ok, (a11 * b2 - a12 * b1) / det, 0.0), -limit), limit)
        inv = 1.0 / tl.sqrt(sa * sa + sb * sb + 1.0)
        nnx = sa * inv
        nny = sb * inv
        nnz = -inv
        away = (nnx * rx + nny * ry + nnz * rz) > 0.0
        nnx = tl.where(away, -nnx, nnx)
        nny = tl.where(away, -nny, nny)
        nnz = tl.where(away, -nnz, nnz)
        nnx = tl.where(ok, nnx, ox)
        nny = tl.where(ok, nny, oy)
        nnz = tl.where(ok, nnz, oz)
        tl.store(normal + p, nnx, mask=m)
        tl.store(normal + HW + p, nny, mask=m)
        tl.store(normal + 2 * HW + p, nnz, mask=m)
        qa, qb = _slopes(nnx, nny, nnz, limit)
        res = qa * qa * s11 + 2 * qa * qb * s12 + qb * qb * s22 - 2 * qa * t1 - 2 * qb * t2 + szz
        spread = s11 + s22
        okq = spread > 0.0
        rho = tl.where(okq, tl.maximum(res, 0.0) / tl.where(okq, spread, 1.0), 0.0)
        q = tl.where(okq, 1.0 / (1.0 + rho / fit_spread), 0.0)
        mean_j = tl.where(total > 0.0, sw / tl.where(total > 0.0, total, 1.0), 0.0)
        sup = decay * tl.minimum(tl.maximum(tl.minimum(ci, mean_j) * q, 0.0), 1.0)
        c_i = tl.load(cn + p, mask=m, other=0.0)
        raised = tl.maximum(c_i, tl.maximum(sup, conf_eps))
        c_new = tl.where(sup > 0.0, raised, c_i)
        tl.store(cn + p, tl.where(valid, c_new, 0.0), mask=m)


def solve_level_triton(
    depth: Tensor,
    normal: Tensor,
    conf_d: Tensor,
    conf_n: Tensor,
    image: Tensor,
    K: Tensor,
    *,
    iterations: int,
    offsets: Sequence[int],
    alpha: float,
    sigma_spatial: float,
    sigma_color: float,
    anchor: str,
    decay: float,
    affinity: Tensor | None = None,
    propagation: str = "plane",
    full_slope: float = 1.0,
    mean: str = "depth",
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``solve._solve_level`` with the Triton kernels (float32, no gradient); arguments as there.

    Runs on CUDA tensors, or on CPU tensors under ``TRITON_INTERPRET=1``.
    """
    if not HAVE_TRITON:
        raise RuntimeError("the triton backend needs triton (shipped with CUDA builds of torch)")
    from idnrefine.solver.affinity import bilateral_affinity

    out_dtype = depth.dtype
    dev = depth.device
    f32 = torch.float32
    b, _, h, w = depth.shape
    nb = neighbour_offsets(offsets)
    dys = torch.tensor([d for d, _ in nb], dtype=torch.int32, device=dev)
    dxs = torch.tensor([e for _, e in nb], dtype=torch.int32, device=dev)
    if affinity is None:
        affinity = bilateral_affinity(image.to(f32), offsets, sigma_spatial, sigma_color)
    kinv = torch.linalg.inv(K.to(f32))
    focal = torch.sqrt(K[:, 0, 0] * K[:, 1, 1]).to(f32)
    grid = (triton.cdiv(h * w, BLOCK),)
    outs = []
    for i in range(b):
        d = depth[i, 0].to(f32).contiguous().clone()
        cd = conf_d[i, 0].to(f32).contiguous().clone()
        n = normal[i].to(f32).contiguous().clone()
        cn = conf_n[i, 0].to(f32).contiguous().clone()
        aff = affinity[i].to(f32).contiguous()
        ki = kinv[i].contiguous()
        d0, cd0, n0, cn0 = (d.clone(), cd.clone(), n.clone(), cn.clone()) if anchor == "initial" else (None,) * 4
        d_next, cd_next = torch.empty_like(d), torch.empty_like(cd)
        for _ in range(iterations):
            ad, ac = (d, cd) if anchor == "current" else (d0, cd0)
            _d_kernel[grid](
                d,
                n,
                cd,
                cn,
                ad,
                ac,
                aff,
                dys,
                dxs,
                ki,
                h,
                w,
                len(nb),
                float(alpha),
                float(decay),
                PLANE_EPS,
                MAX_DEPTH_RATIO,
                CONF_EPS,
                1.0 if propagation == "blend" else 0.0,  # blend: 1, the paper's planes: 0
                1.0 / full_slope if propagation == "blend" else 0.0,
                d_next,
                cd_next,
                BLOCK=BLOCK,
                INVERSE=mean == "inverse",
            )
            d, d_next = d_next, d
            cd, cd_next = cd_next, cd
            an, anc = (n, cn) if anchor == "current" else (n0, cn0)
            _n_kernel[grid](
                d,
                cd,
                n,
                cn,
                an,
                anc,
                aff,
                dys,
                dxs,
                ki,
                h,
                w,
                len(nb),
                float(focal[i]),
                float(alpha),
                float(decay),
                SLOPE_LIMIT,
                REL_EPS,
                FIT_SPREAD,
                CONF_EPS,
                BLOCK=BLOCK,
            )
        outs.append((d, n, cd, cn))
    d = torch.stack([o[0] for o in outs])[:, None].to(out_dtype)
    n = torch.stack([o[1] for o in outs]).to(out_dtype)
    cd = torch.stack([o[2] for o in outs])[:, None].to(out_dtype)
    cn = torch.stack([o[3] for o in outs])[:, None].to(out_dtype)
    return d, n, cd, cn
