"""Fused inference kernels of one pyramid level: the D-step and N-step without autograd.

The torch reference (``solve._solve_level`` with ``steps.d_step`` / ``steps.n_step``) builds
~20 full-size temporaries per neighbour and step. Here each step is one pass over the image that
visits a pixel's 16 neighbours once and keeps every sum in registers:

* **CPU**: numba, ``prange`` over rows. Sums are accumulated in float64 whatever the map dtype
  (the maps stay in their dtype, so memory traffic is that of the input), which is why float32
  results agree with the float32 torch path to ~1e-6 rather than bit for bit.
* **CUDA**: Triton (:mod:`idnrefine.solver.fast_triton`), the same maths per pixel block.

Exactly the reference maths (``steps.py``, ``solve._evolve``): Jacobi D-step (every pixel reads
the previous iterate; the new depth and confidence go to second buffers), propagation validity
(``PLANE_EPS``, ``MAX_DEPTH_RATIO``), the order-0 fallback, support / vouch, ``plane_fit_quality``,
the normalised 2x2 solve with ``orient_to_camera``, slope clipping, the ``CONF_EPS`` floor, both
anchors, general ``K`` (rays ``K^-1 (u, v, 1)``, neighbour ray ``r_i + K^-1 (dx, dy, 0)``) and no
wrap-around (a neighbour outside the image does not exist). The N-step reads only the new depth
and depth confidence of the neighbours, so normals and their confidence are updated in place.

Measured (``benchmarks/solver.py``, 2 shared cores, float32, one run): 50 ms / iteration at
640x480 and 0.68 s at 2048x2048, 6.1x and 13.7x faster than the stacked-neighbour PyTorch
baseline (``benchmarks/baseline_stacked.py``) with 1/25 and 1/23 of its peak memory; ~30x above
the memory-bandwidth floor, i.e. compute bound in scalar code: LLVM does not vectorise these loops (checked in the assembly; unrolling the 16
neighbours with constant offsets gave only 1.5x). ``error_model="numpy"`` drops numba's
zero-division checks: every division here is guarded already.

Memory: the affinity is symmetric (``w_ij`` at ``i`` for offset ``(dy, dx)`` equals ``w_ji`` at
``j`` for ``(-dy, -dx)``, bit for bit), so :func:`compact_affinity` stores 8 of the 16 maps and the
kernels read "up" and "left" neighbours' weights at the neighbour. A level then needs the
8 affinity maps plus 8 state maps (depth x2, conf_d x2, normal x3, conf_n).
"""

from __future__ import annotations

import math
import os
import threading
import warnings
from typing import Sequence

import numpy as np
import torch

from idnrefine.geometry import SLOPE_LIMIT, FIT_SPREAD, neighbour_offsets
from idnrefine.solver.affinity import MAX_COLOR_EXPONENT
from idnrefine.solver.steps import MAX_DEPTH_RATIO, PLANE_EPS

Tensor = torch.Tensor

#: same values as ``solve.CONF_EPS`` and ``geometry.solve_slopes(rel_eps)`` (imported lazily
#: there to avoid a cycle: solve imports this module)
CONF_EPS = 1e-6
REL_EPS = 1e-6

try:  # numba is a dependency, but keep the package importable where its build is broken
    import numba
    from numba import njit, prange

    HAVE_NUMBA = True
    if "NUMBA_THREADING_LAYER" not in os.environ and "NUMBA_THREADING_LAYER_PRIORITY" not in os.environ:
        # measured on the dev machine: numba's OpenMP layer ran prange loops on one thread
        # (CPU time = wall time with 2 threads); the workqueue layer uses both cores (1.7x)
        numba.config.THREADING_LAYER_PRIORITY = ["tbb", "workqueue", "omp"]
except Exception:  # pragma: no cover - exercised only without numba
    HAVE_NUMBA = False
    numba = None

    def njit(*a, **k):  # type: ignore[no-redef]
        return (lambda f: f) if not (a and callable(a[0])) else a[0]

    prange = range  # type: ignore[assignment]


def _jit(fn):
    """``njit(parallel=True, fastmath=False, cache=True)``; without caching where no cache dir is writable.

    numba caches next to the source, else in ``NUMBA_CACHE_DIR`` / the user cache; where neither
    is writable (read-only install, no home) it refuses ``cache=True``, and we compile per process.
    """
    if not HAVE_NUMBA:
        return fn
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return njit(parallel=True, fastmath=False, cache=True, error_model="numpy")(fn)
    except Exception:
        return njit(parallel=True, fastmath=False, cache=False, error_model="numpy")(fn)


# ----------------------------------------------------------------------------- kernels (numba)

def _affinity_kernel(image, offs, sigma_spatial, sigma_color, cap, out):
    """``out[2m]`` = weight to the neighbour ``(o_m, 0)`` below, ``out[2m+1]`` to ``(0, o_m)`` right."""
    c, h, w = image.shape
    for y_ in prange(h):
        y = np.int64(y_)  # prange's index may be unsigned: uint64 + int64 would be float64
        for m in range(offs.shape[0]):
            o = offs[m]
            for x in range(w):
                for which in range(2):
                    yy = y + o if which == 0 else y
                    xx = x if which == 0 else x + o
                    if yy >= h or xx >= w:
                        out[2 * m + which, y, x] = 0.0
                        continue
                    d2 = 0.0
                    for ch in range(c):
                        t = np.float64(image[ch, y, x]) - np.float64(image[ch, yy, xx])
                        d2 += t * t
                    colour = min(d2 / sigma_color, cap)
                    out[2 * m + which, y, x] = math.exp(-o / sigma_spatial - colour)


def _d_kernel(depth, normal, cd, cn, ad, ac, aff, ach, aat, dys, dxs, kinv, alpha, decay, plane_eps,
              ratio_max, conf_eps, out_d, out_cd):
    """One Jacobi D-step + ``_evolve`` of conf_d; reads the current maps, writes ``out_d``, ``out_cd``.

    Per row, neighbours outer and pixels inner: the inner loop streams contiguous memory without
    bounds tests (each neighbour's valid x-range is cut in advance) and without branches (selects);
    per-pixel sums live in row buffers that stay in L1. (Measured: LLVM still keeps this loop
    scalar, ~9 ns per neighbour visit on the 2-core dev machine; the module docstring.)
    """
    h, w = depth.shape
    nk = dys.shape[0]
    ratio_min = 1.0 / ratio_max
    for y_ in prange(h):
        y = np.int64(y_)  # prange's index may be unsigned: uint64 + int64 would be float64
        rx = np.empty(w)
        ry = np.empty(w)
        rz = np.empty(w)
        lim = np.empty(w)
        num = np.empty(w)
        den = np.empty(w)
        vouch = np.zeros(w)
        total = np.zeros(w)
        fb_num = np.zeros(w)
        fb_den = np.zeros(w)
        fb_vouch = np.zeros(w)
        for x in range(w):
            rx[x] = kinv[0, 0] * x + kinv[0, 1] * y + kinv[0, 2]
            ry[x] = kinv[1, 0] * x + kinv[1, 1] * y + kinv[1, 2]
            rz[x] = kinv[2, 0] * x + kinv[2, 1] * y + kinv[2, 2]
            lim[x] = -plane_eps * math.sqrt(max(rx[x] * rx[x] + ry[x] * ry[x] + rz[x] * rz[x], 1e-20))
            a_c = alpha * np.float64(ac[y, x])
            num[x] = a_c * np.float64(ad[y, x])
            den[x] = a_c
        for k in range(nk):
            dy = dys[k]
            dx = dxs[k]
            yj = y + dy
            if yj < 0 or yj >= h:
                continue  # the neighbour row does not exist: weight 0 in every sum
            x0 = max(0, -dx)
            x1 = min(w, w - dx)
            c = ach[k]
            ay = yj if aat[k] else y
            ao = dx if aat[k] else 0
            # ray of j as r_i + K^-1 (dx, dy, 0), like the reference
            sx = kinv[0, 0] * dx + kinv[0, 1] * dy
            sy = kinv[1, 0] * dx + kinv[1, 1] * dy
            sz = kinv[2, 0] * dx + kinv[2, 1] * dy
            for x in range(x0, x1):
                xj = x + dx
                a = np.float64(aff[c, ay, x + ao])
                d_j = np.float64(depth[yj, xj])
                nx = np.float64(normal[0, yj, xj])
                ny = np.float64(normal[1, yj, xj])
                nz = np.float64(normal[2, yj, xj])
                c_dj = np.float64(cd[yj, xj])
                pden = nx * rx[x] + ny * ry[x] + nz * rz[x]
                pnum = nx * (rx[x] + sx) + ny * (ry[x] + sy) + nz * (rz[x] + sz)
                front = pden < lim[x]
                ratio = pnum / (pden if front else -1.0)
                # the range test also rejects inf and NaN, i.e. it is the reference's isfinite too;
                # bitwise & (no short circuit) keeps the loop free of branches
                has_j = d_j > 0.0
                ok = front & (ratio > ratio_min) & (ratio < ratio_max) & has_j
                cw = c_dj * np.float64(cn[yj, xj]) * a
                wv = cw if ok else 0.0
                fb = cw if (has_j & (ok ^ True)) else 0.0
                ca = c_dj * a
                num[x] += wv * (d_j * ratio)
                den[x] += wv
                vouch[x] += ca if wv > 0.0 else 0.0
                fb_num[x] += fb * d_j
                fb_den[x] += fb
                fb_vouch[x] += ca if fb > 0.0 else 0.0
                total[x] += a
        for x in range(w):
            d_i = np.float64(depth[y, x])
            has = den[x] > 0.0
            new = num[x] / den[x] if has else d_i
            v = vouch[x]
            if (not has) and d_i <= 0.0 and fb_den[x] > 0.0:
                new = fb_num[x] / fb_den[x]
                v = 0.1 * fb_vouch[x]
            sup = v / total[x] if total[x] > 0.0 else 0.0
            sup = decay * min(max(sup, 0.0), 1.0)
            c_i = np.float64(cd[y, x])
            # store first, then test the stored value: has_depth is "depth > 0" of the map
            out_d[y, x] = new
            if out_d[y, x] > 0:
                out_cd[y, x] = max(c_i, max(sup, conf_eps)) if sup > 0.0 else c_i
            else:
                out_cd[y, x] = 0.0


def _slopes(nx, ny, nz, limit):
    """``geometry.normal_to_slopes`` for one normal."""
    if abs(nz) <= 1e-6:
        nz = -1e-6 if nz < 0 else 1e-6
    a = min(max(-nx / nz, -limit), limit)
    b = min(max(-ny / nz, -limit), limit)
    return a, b


def _n_kernel(depth, cd, normal, cn, an, anc, aff, ach, aat, dys, dxs, kinv, focal, alpha, decay,
              limit, rel_eps, fit_spread, conf_eps):
    """One N-step + ``_evolve`` of conf_n on the new depth; ``normal`` and ``cn`` in place.

    Loop structure as :func:`_d_kernel`: the weighted moment sums of the plane fit in row buffers.
    """
    h, w = depth.shape
    nk = dys.shape[0]
    for y_ in prange(h):
        y = np.int64(y_)
        px = np.empty(w)
        py = np.empty(w)
        pz = np.empty(w)
        scale = np.empty(w)
        s11 = np.zeros(w)
        s12 = np.zeros(w)
        s22 = np.zeros(w)
        t1 = np.zeros(w)
        t2 = np.zeros(w)
        szz = np.zeros(w)
        sw = np.zeros(w)
        total = np.zeros(w)
        for x in range(w):
            d_i = np.float64(depth[y, x])
            px[x] = d_i * (kinv[0, 0] * x + kinv[0, 1] * y + kinv[0, 2])
            py[x] = d_i * (kinv[1, 0] * x + kinv[1, 1] * y + kinv[1, 2])
            pz[x] = d_i * (kinv[2, 0] * x + kinv[2, 1] * y + kinv[2, 2])
            scale[x] = focal / (d_i if d_i > 0.0 else 1.0)
        for k in range(nk):
            dy = dys[k]
            dx = dxs[k]
            yj = y + dy
            if yj < 0 or yj >= h:
                continue
            x0 = max(0, -dx)
            x1 = min(w, w - dx)
            c = ach[k]
            ay = yj if aat[k] else y
            ao = dx if aat[k] else 0
            qx = kinv[0, 1] * yj + kinv[0, 2]
            qy = kinv[1, 1] * yj + kinv[1, 2]
            qz = kinv[2, 1] * yj + kinv[2, 2]
            for x in range(x0, x1):
                xj = x + dx
                a = np.float64(aff[c, ay, x + ao])
                wk = np.float64(cd[yj, xj]) * a
                d_j = np.float64(depth[yj, xj])
                sc = scale[x]
                dp = (d_j * (kinv[0, 0] * xj + qx) - px[x]) * sc
                dq = (d_j * (kinv[1, 0] * xj + qy) - py[x]) * sc
                dz = (d_j * (kinv[2, 0] * xj + qz) - pz[x]) * sc
                s11[x] += wk * dp * dp
                s12[x] += wk * dp * dq
                s22[x] += wk * dq * dq
                t1[x] += wk * dp * dz
                t2[x] += wk * dq * dz
                szz[x] += wk * dz * dz
                sw[x] += wk
                total[x] += a
        for x in range(w):
            d_i = np.float64(depth[y, x])
            valid = d_i > 0.0
            rx = kinv[0, 0] * x + kinv[0, 1] * y + kinv[0, 2]
            ry = kinv[1, 0] * x + kinv[1, 1] * y + kinv[1, 2]
            rz = kinv[2, 0] * x + kinv[2, 1] * y + kinv[2, 2]
            a_hat, b_hat = _slopes(np.float64(an[0, y, x]), np.float64(an[1, y, x]), np.float64(an[2, y, x]), limit)
            prior = alpha * np.float64(anc[y, x])
            ci = np.float64(cd[y, x]) if valid else 0.0
            # geometry.solve_slopes: normalise, then the 2x2 solve, else keep the old normal
            a11 = prior + ci * s11[x]
            a12 = ci * s12[x]
            a22 = prior + ci * s22[x]
            b1 = prior * a_hat + ci * t1[x]
            b2 = prior * b_hat + ci * t2[x]
            s = a11 + a22
            if valid and s > 0.0 and math.isfinite(s):
                a11 /= s
                a12 /= s
                a22 /= s
                b1 /= s
                b2 /= s
                det = a11 * a22 - a12 * a12
                if det > rel_eps and math.isfinite(det):
                    sa = min(max((a22 * b1 - a12 * b2) / det, -limit), limit)
                    sb = min(max((a11 * b2 - a12 * b1) / det, -limit), limit)
                    inv = 1.0 / math.sqrt(sa * sa + sb * sb + 1.0)
                    nnx, nny, nnz = sa * inv, sb * inv, -inv
                    if nnx * rx + nny * ry + nnz * rz > 0.0:  # orient_to_camera
                        nnx, nny, nnz = -nnx, -nny, -nnz
                    normal[0, y, x] = nnx
                    normal[1, y, x] = nny
                    normal[2, y, x] = nnz
            # plane_fit_quality of the stored (dtype-rounded) normal
            qa, qb = _slopes(np.float64(normal[0, y, x]), np.float64(normal[1, y, x]), np.float64(normal[2, y, x]),
                             limit)
            res = (qa * qa * s11[x] + 2 * qa * qb * s12[x] + qb * qb * s22[x] - 2 * qa * t1[x] - 2 * qb * t2[x]
                   + szz[x])
            spread = s11[x] + s22[x]
            q = 1.0 / (1.0 + (max(res, 0.0) / spread) / fit_spread) if spread > 0.0 else 0.0
            mean_j = sw[x] / total[x] if total[x] > 0.0 else 0.0
            sup = decay * min(max(min(ci, mean_j) * q, 0.0), 1.0)
            c_i = np.float64(cn[y, x])
            if valid:
                cn[y, x] = max(c_i, max(sup, conf_eps)) if sup > 0.0 else c_i
            else:
                cn[y, x] = 0.0


if HAVE_NUMBA:
    _slopes = njit(cache=True, inline="always", error_model="numpy")(_slopes)
    _affinity_nb = _jit(_affinity_kernel)
    _d_nb = _jit(_d_kernel)
    _n_nb = _jit(_n_kernel)


# ------------------------------------------------------------------------------- host side

def neighbour_table(offsets: Sequence[int], compact: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per neighbour ``k`` (order of :func:`geometry.neighbour_offsets`): ``dy, dx``, the affinity
    channel and whether it is read at the neighbour ``j`` (compact storage) or at ``i``.

    Returns:
        four ``(N,)`` int arrays ``dys, dxs, channel, at_j``.
    """
    nb = neighbour_offsets(offsets)
    dys = np.array([d for d, _ in nb], np.int64)
    dxs = np.array([e for _, e in nb], np.int64)
    if not compact:
        return dys, dxs, np.arange(len(nb), dtype=np.int64), np.zeros(len(nb), np.int64)
    ch = np.empty(len(nb), np.int64)
    at_j = np.empty(len(nb), np.int64)
    for k, (dy, dx) in enumerate(nb):
        m = k // 4
        ch[k] = 2 * m + (0 if dx == 0 else 1)  # vertical -> "down" channel, horizontal -> "right"
        at_j[k] = 1 if (dy < 0 or dx < 0) else 0  # up/left: the weight stored at the neighbour
    return dys, dxs, ch, at_j


def compact_affinity(image: np.ndarray, offsets: Sequence[int], sigma_spatial: float, sigma_color: float,
                     dtype=np.float32, max_color_exponent: float = MAX_COLOR_EXPONENT) -> np.ndarray:
    """Half of :func:`affinity.bilateral_affinity` (the down and right neighbours), by symmetry.

    Args:
        image: ``(C, H, W)`` guide.
    Returns:
        ``(2 * len(offsets), H, W)``: channel ``2m`` weighs ``(o_m, 0)``, ``2m + 1`` weighs ``(0, o_m)``.
    """
    _require_numba()
    image = np.ascontiguousarray(image)
    offs = np.array([int(o) for o in offsets], np.int64)
    out = np.empty((2 * len(offs),) + image.shape[1:], dtype=dtype)
    with _LAUNCH:
        _affinity_nb(image, offs, float(sigma_spatial), float(sigma_color), float(max_color_exponent), out)
    return out


#: the workqueue threading layer must not be entered by two threads at once (it aborts the
#: process): kernel launches from threaded callers (e.g. dask threads) take turns
_LAUNCH = threading.Lock()


def _require_numba() -> None:
    if not HAVE_NUMBA:
        raise RuntimeError("the numba backend needs numba (pip install numba)")


def set_threads(n: int) -> None:
    """Threads of the numba kernels (a worker process of ``idnrefine.parallel`` sets 1)."""
    if HAVE_NUMBA:
        numba.set_num_threads(max(1, min(int(n), numba.config.NUMBA_NUM_THREADS)))


def solve_level_numba(depth: Tensor, normal: Tensor, conf_d: Tensor, conf_n: Tensor, image: Tensor, K: Tensor, *,
                      iterations: int, offsets: Sequence[int], alpha: float, sigma_spatial: float,
                      sigma_color: float, anchor: str, decay: float, affinity: Tensor | None = None
                      ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``solve._solve_level`` with the numba kernels (CPU, no gradient). Same arguments, same results.

    Args:
        depth, conf_d, conf_n: ``(B, 1, H, W)``; normal, image ``(B, 3, H, W)``; K ``(B, 3, 3)``;
        affinity: optional ``(B, 4 len(offsets), H, W)`` full affinity (reused when the caller has
            it); else the compact half is computed here.
    Returns:
        depth, normal, conf_d, conf_n like the inputs (new tensors; inputs are not modified).
    """
    _require_numba()
    b, _, h, w = depth.shape
    np_dtype = np.float64 if depth.dtype == torch.float64 else np.float32
    kinv_t = torch.linalg.inv(K)  # in the maps' dtype, like geometry.rays
    focal = torch.sqrt(K[:, 0, 0] * K[:, 1, 1])
    outs_d, outs_n, outs_cd, outs_cn = [], [], [], []
    for i in range(b):
        def arr(t: Tensor) -> np.ndarray:
            return np.ascontiguousarray(t[i].detach().cpu().numpy().astype(np_dtype, copy=False))

        d = arr(depth[:, 0]).copy()
        cd = arr(conf_d[:, 0]).copy()
        n = arr(normal).copy()
        cn = arr(conf_n[:, 0]).copy()
        if affinity is not None:
            aff = arr(affinity)
            dys, dxs, ch, at_j = neighbour_table(offsets, compact=False)
        else:
            aff = compact_affinity(arr(image), offsets, sigma_spatial, sigma_color, dtype=np_dtype)
            dys, dxs, ch, at_j = neighbour_table(offsets, compact=True)
        kinv = kinv_t[i].detach().cpu().numpy().astype(np.float64)
        f = float(focal[i])
        if anchor == "initial":
            d0, cd0, n0, cn0 = arr(depth[:, 0]), arr(conf_d[:, 0]), arr(normal), arr(conf_n[:, 0])
        d_next = np.empty_like(d)
        cd_next = np.empty_like(cd)
        for _ in range(iterations):
            ad, ac = (d, cd) if anchor == "current" else (d0, cd0)
            with _LAUNCH:
                _d_nb(d, n, cd, cn, ad, ac, aff, ch, at_j, dys, dxs, kinv, float(alpha), float(decay), PLANE_EPS,
                      MAX_DEPTH_RATIO, CONF_EPS, d_next, cd_next)
            d, d_next = d_next, d
            cd, cd_next = cd_next, cd
            an, anc = (n, cn) if anchor == "current" else (n0, cn0)
            with _LAUNCH:
                _n_nb(d, cd, n, cn, an, anc, aff, ch, at_j, dys, dxs, kinv, f, float(alpha), float(decay),
                      SLOPE_LIMIT, REL_EPS, FIT_SPREAD, CONF_EPS)
        del d_next, cd_next
        outs_d.append(torch.from_numpy(d))
        outs_n.append(torch.from_numpy(n))
        outs_cd.append(torch.from_numpy(cd))
        outs_cn.append(torch.from_numpy(cn))
    dev = depth.device

    def stack(xs: list[Tensor], one: bool) -> Tensor:
        t = xs[0][None] if len(xs) == 1 else torch.stack(xs)
        t = t[:, None] if one else t
        return t.to(dev)

    return stack(outs_d, True), stack(outs_n, False), stack(outs_cd, True), stack(outs_cn, True)


def numba_available() -> bool:
    return HAVE_NUMBA and os.environ.get("IDNREFINE_NO_NUMBA", "") == ""
