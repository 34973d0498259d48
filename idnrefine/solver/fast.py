"""Fused inference kernels of the solver: D-step, N-step, plane-fit normals, pyramid, affinity.

The torch reference (``solve._solve_level`` with ``steps.d_step`` / ``steps.n_step``) builds
~20 full-size temporaries per neighbour and step. Here each step is one pass over the image that
visits a pixel's 16 neighbours once and keeps every sum in per-block row buffers:

* **CPU**: numba, ``prange`` over blocks of rows (the D- and N-steps: ``BLOCK_PIXELS`` pixels a
  block, whose rows are one flat span per neighbour, :func:`_block_span`; elsewhere rows). Per
  block, neighbours outer and pixels inner, on 0-based 1-D slices, branch-free (selects): LLVM
  vectorises these loops (AVX2/AVX-512). Indexing a
  2-D array with a signed ``x + dx`` made numba emit a negative-index wrap-around test per load,
  which kept the loops scalar (4.7x slower, measured). The neighbour loops, the per-pixel
  epilogues (the D-step's means, the N-step's 2x2 solve), the affinity and the upsampling compute
  in the maps' dtype, as the torch reference does (float64 epilogues were a third of the N-step's
  time at 4 MP); the N-step adds a neighbour and its opposite in one pass; the D-step's neighbour
  loop exists once per propagation and mean (:func:`_d_sums`, inlined with constant flags: LLVM
  neither unswitched nor folded those loop-invariant tests, so the plane propagation paid for the
  blend's arithmetic, 0.83x measured); the rays in
  float64, from float column numbers (AVX2 converts no 4 int64 to doubles: an ``x`` in the
  arithmetic kept those loops scalar). ``exp`` is a polynomial LLVM vectorises (:func:`_exp`).
  No fastmath flags: with ``{"contract"}`` (fused multiply-adds) a process that compiled the
  kernels and one that loaded them from numba's cache gave different results (measured), and
  a rerun must reproduce a run byte for byte. Float32 results agree with
  the float32 torch path to ~1e-5 (normals: a few ill-conditioned fits per image flip in either
  implementation, ``tests/test_fast_level.py``), float64 to rounding.
  The plane fit of a sparse level (at most :data:`FIT_AT_FRACTION` of its pixels with depth) visits
  only those pixels (:func:`_fit_at_kernel`), the span kernel's results bit for bit.
* **CUDA**: Triton (:mod:`idnrefine.solver.fast_triton`), the same maths per pixel block, for the
  D- and N-steps; the pyramid's pooling and upsampling stay in torch on the GPU.

Exactly the reference maths (``steps.py``, ``solve._evolve``): Jacobi D-step (every pixel reads
the previous iterate; the new depth and confidence go to second buffers), propagation validity
(``PLANE_EPS``, ``MAX_DEPTH_RATIO``), the order-0 fallback, support / vouch, ``plane_fit_quality``,
the normalised 2x2 solve with ``orient_to_camera``, slope clipping, the ``CONF_EPS`` floor, both
anchors, general ``K`` (rays ``K^-1 (u, v, 1)``, neighbour ray ``r_i + K^-1 (dx, dy, 0)``) and no
wrap-around (a neighbour outside the image does not exist). The N-step reads only the new depth
and depth confidence of the neighbours, so normals and their confidence are updated in place.
Two departures in rounding only: the plane fit forms ``P_j - P_i`` as
``(d_j - d_i) r_j + d_i (r_j - r_i)``, without the cancellation of two nearly equal points that
costs the float32 reference ~5e-5 relative; and float32 levels keep their weights as bfloat16
(:data:`BF16_AFFINITY`; against float32 weights, 4 iterations on noisy input: depth <= 3e-4
relative, median 3e-6, normals <= 7e-3, ``tests/test_fast_level.py``).

Measured: see ``benchmarks/README.md`` (``python benchmarks/solver.py``).
``error_model="numpy"`` drops numba's zero-division checks: every division here is guarded.

Memory: the affinity is symmetric (``w_ij`` at ``i`` for offset ``(dy, dx)`` equals ``w_ji`` at
``j`` for ``(-dy, -dx)``, bit for bit), so :func:`compact_affinity` stores 8 of the 16 maps and the
kernels read "up" and "left" neighbours' weights at the neighbour; in float32 as bfloat16, half
the bytes (each weight widened by a bitcast where the inner loop reads it). A level then needs the 8 affinity maps
(at 2 bytes a weight) plus 8 state maps (depth x2, conf_d x2, normal x3, conf_n). ``solve`` hands the
kernels the maps it owns (``own=True``: no copies in, a batch of one shares the kernels' buffers
out), the upsampling kernel applies ``take_prior`` in place (``merge``), and freed heap pages go
back to the OS between stages (:func:`release_free_memory`): 196 MB over the inputs for the whole
default solve at 2048x2048 (260 with float32 weights; ``benchmarks/README.md``). The large maps ask
Linux for 2 MB pages before they are first written (:func:`huge_pages`).
"""

from __future__ import annotations

import math
import os
import sys
import threading
import warnings
from collections.abc import Sequence
from typing import Any, NamedTuple, cast

import numpy as np
import torch

from idnrefine.geometry import FIT_SPREAD, SLOPE_LIMIT, neighbour_offsets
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
        cast(Any, numba.config).THREADING_LAYER_PRIORITY = ["tbb", "workqueue", "omp"]  # set from env at runtime
except Exception:  # pragma: no cover - exercised only without numba
    HAVE_NUMBA = False
    numba = None  # type: ignore[assignment]

    def njit(*a, **k):  # type: ignore[no-redef]
        return (lambda f: f) if not (a and callable(a[0])) else a[0]

    prange = range  # type: ignore[misc]


def jit_kernel(fn, *, fastmath: bool = False):
    """``njit(parallel=True, fastmath=fastmath, cache=True)``; without caching where no cache dir is
    writable. The solver's kernels and ``mvs.patchmatch``'s (``fastmath=True``) both use it.

    numba caches next to the source, else in ``NUMBA_CACHE_DIR`` / the user cache; where neither
    is writable (read-only install, no home) it refuses ``cache=True``, and we compile per process.
    """
    if not HAVE_NUMBA:
        return fn
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return njit(parallel=True, fastmath=fastmath, cache=True, error_model="numpy")(fn)
    except Exception:
        return njit(parallel=True, fastmath=fastmath, cache=False, error_model="numpy")(fn)


# ----------------------------------------------------------------------------- bfloat16 weights

#: float32 levels keep their affinity as bfloat16 (a float32's high 16 bits, round to nearest):
#: half the memory of the largest buffer of a level (2048x2048: 128 -> 64 MB), exactly float32's
#: range (the capped weights across edges, ~e^-22, stay nonzero) at 8 significant bits (relative
#: error <= 2^-9 = 0.2 %: the weight a 1-grey-level change of the guide makes is 4 %). float64
#: levels keep float64 weights, so the float64 path stays the reference's to rounding.
BF16_AFFINITY = True


def _weight(a):
    """An affinity weight as a float: ``a`` itself, or a bfloat16 ``a`` (``uint16``) widened."""
    if isinstance(a, np.uint16):
        return np.array(np.uint32(a) << np.uint32(16), np.uint32).view(np.float32)[()]
    return a


def _exp(x):
    """``exp(x)`` for ``x <= 0`` in the dtype of ``x`` (float64: within 2 ulp of ``math.exp``, 0 below
    -708; float32: within 2 ulp of float32's, 0 below -87). In the
    kernels a polynomial that LLVM vectorises: numba's ``math.exp`` is a scalar libm call per
    lane without SVML, which kept the affinity and upsampling loops scalar."""
    return math.exp(x) if x >= -708.0 else 0.0


def _narrow_weight(v, dst):
    """``v`` as an element of ``dst``: bfloat16 bits (a float32's upper 16 bits, rounded to nearest
    even) where ``dst`` is ``uint16``, else ``v`` itself."""
    if dst.dtype == np.uint16:
        u = int(np.array(v, np.float32).view(np.uint32))
        return np.uint16((u + 0x7FFF + ((u >> 16) & 1)) >> 16)
    return v


def _store_weights(dst, vals):
    """``dst[:] = vals``, each narrowed by :func:`_narrow_weight`."""
    for i in range(dst.shape[0]):
        dst[i] = _narrow_weight(vals[i], dst)


if HAVE_NUMBA:
    from llvmlite import ir as _ir
    from numba.core import types as _nbt
    from numba.extending import intrinsic, overload

    def _bitcast(src, dst, ir_type, doc):
        """An intrinsic reinterpreting a ``src`` scalar's bits as ``dst`` (vectorises, no memory)."""

        @intrinsic
        def cast(typingctx, x):
            def codegen(context, builder, signature, args):
                return builder.bitcast(args[0], ir_type)

            return dst(src), codegen

        cast.__doc__ = doc
        return cast

    _bits_to_f32 = _bitcast(_nbt.uint32, _nbt.float32, _ir.FloatType(), "The float32 whose bits are the uint32.")
    _f32_bits = _bitcast(_nbt.float32, _nbt.uint32, _ir.IntType(32), "The bits of the float32 as a uint32.")
    _f64_bits = _bitcast(_nbt.float64, _nbt.int64, _ir.IntType(64), "The bits of the float64 as an int64.")
    _bits_f64 = _bitcast(_nbt.int64, _nbt.float64, _ir.DoubleType(), "The float64 whose bits are the int64.")

    @overload(_exp, inline="always")
    def _exp_ov(x):
        if x == _nbt.float32:

            def vexp32(x):
                # as below with float32's 1.5 * 2^23 shifter, Cody-Waite ln 2 and a degree-7
                # Taylor polynomial (|r| <= ln 2 / 2: truncation 5e-9, below float32's rounding)
                lo = np.float32(-87.0)
                xc = max(x, lo)
                sh = np.float32(12582912.0)
                kd = xc * np.float32(1.4426950408889634) + sh
                n = kd - sh
                r = (xc - n * np.float32(0.693145751953125)) - n * np.float32(1.428606765330187e-06)
                p = np.float32(1.0 / 5040.0)
                p = p * r + np.float32(1.0 / 720.0)
                p = p * r + np.float32(1.0 / 120.0)
                p = p * r + np.float32(1.0 / 24.0)
                p = p * r + np.float32(1.0 / 6.0)
                p = p * r + np.float32(0.5)
                p = p * r + np.float32(1.0)
                p = p * r + np.float32(1.0)
                scale = _bits_to_f32((_f32_bits(kd) + np.uint32(127)) << np.uint32(23))
                return scale * p if x >= lo else np.float32(0.0)

            return vexp32

        def vexp(x):
            # 2^n p(r), n = round(x / ln 2) by the 1.5 * 2^52 shifter (its low bits hold n, so
            # 2^n is a shift of them: no float-int conversion, which AVX2 lacks for 4 doubles)
            xc = max(x, -708.0)
            kd = xc * 1.4426950408889634 + 6755399441055744.0
            n = kd - 6755399441055744.0
            r = (xc - n * 0.6931471803691238) - n * 1.9082149292705877e-10
            p = 1.0 / 479001600.0
            p = p * r + 1.0 / 39916800.0
            p = p * r + 1.0 / 3628800.0
            p = p * r + 1.0 / 362880.0
            p = p * r + 1.0 / 40320.0
            p = p * r + 1.0 / 5040.0
            p = p * r + 1.0 / 720.0
            p = p * r + 1.0 / 120.0
            p = p * r + 1.0 / 24.0
            p = p * r + 1.0 / 6.0
            p = p * r + 0.5
            p = p * r + 1.0
            p = p * r + 1.0
            scale = _bits_f64((_f64_bits(kd) + np.int64(1023)) << np.int64(52))
            return scale * p if x >= -708.0 else 0.0

        return vexp

    @overload(_weight, inline="always")
    def _weight_ov(a):
        if a == _nbt.uint16:
            return lambda a: _bits_to_f32(np.uint32(a) << np.uint32(16))
        return lambda a: a

    @overload(_narrow_weight, inline="always")
    def _narrow_weight_ov(v, dst):
        if dst.dtype == _nbt.uint16:

            def narrow(v, dst):
                u = _f32_bits(v)
                return np.uint16((u + np.uint32(0x7FFF) + ((u >> np.uint32(16)) & np.uint32(1))) >> np.uint32(16))

            return narrow
        return lambda v, dst: v

    @overload(_store_weights, inline="always")
    def _store_weights_ov(dst, vals):
        def store(dst, vals):
            for i in range(dst.shape[0]):
                dst[i] = _narrow_weight(vals[i], dst)

        return store


# ----------------------------------------------------------------------------- kernels (numba)


def _affinity_row3(image, y, yy, xo, n, cst, row):
    """:func:`_affinity_kernel`'s weights of one row and neighbour for a 3-channel guide in one loop:
    row ``y`` against row ``yy`` shifted by ``xo``, ``n`` pixels (the rest of ``row`` 0); ``cst``:
    the kernel's constants. The colour distance sums the channels in the channel passes' order
    (``0 + t0^2`` is ``t0^2``), so it is their weight bit for bit."""
    inv_sc, cp, spatial, zero = cst[0], cst[1], cst[2], cst[3]
    A0 = image[0, y, 0:n]
    A1 = image[1, y, 0:n]
    A2 = image[2, y, 0:n]
    B0 = image[0, yy, xo : xo + n]
    B1 = image[1, yy, xo : xo + n]
    B2 = image[2, yy, xo : xo + n]
    for i in range(n):
        t0 = A0[i] - B0[i]
        t1 = A1[i] - B1[i]
        t2 = A2[i] - B2[i]
        d = ((zero + t0 * t0) + t1 * t1) + t2 * t2
        v = _exp(spatial - min(d * inv_sc, cp))
        row[i] = _narrow_weight(v, row)
    for i in range(n, row.shape[0]):
        row[i] = _narrow_weight(zero, row)


def _affinity_kernel(image, offs, sigma_spatial, sigma_color, cap, out):
    """``out[2m]`` = weight to the neighbour ``(o_m, 0)`` below, ``out[2m+1]`` to ``(0, o_m)`` right.

    Per row and offset, channels outer and pixels inner on 0-based row slices (1.8x faster than
    pixel-outer with bounds tests, measured); a 3-channel guide (every colour image) in one pass
    per row instead: the colour distance, the weight and its bfloat16 rounding in one loop, the
    same sums in the same order, so the same weights bit for bit (0.87x at 2048x2048, alternated).
    """
    c, h, w = image.shape
    dt = image.dtype  # the level's dtype: float32 weights are stored as bfloat16 anyway
    for y_ in prange(h):
        y = np.int64(y_)  # prange's index may be unsigned: uint64 + int64 would be float64
        d2 = np.empty(w, dt)
        vals = np.empty(w, dt)
        cst = np.empty(4, dt)  # constants in dt: a Python float would promote the loops to float64
        cst[0] = 1.0 / sigma_color
        cst[1] = cap
        cst[3] = 0.0
        inv_sc, cp, zero = cst[0], cst[1], cst[3]
        for m in range(offs.shape[0]):
            o = offs[m]
            cst[2] = -o / sigma_spatial
            spatial = cst[2]
            for which in range(2):
                ch_out = 2 * m + which
                yy = y + o if which == 0 else y
                n = (w if yy < h else 0) if which == 0 else max(w - o, 0)
                xo = 0 if which == 0 else o
                if n > 0 and c == 3:
                    _affinity_row3(image, y, yy, xo, n, cst, out[ch_out, y])
                    continue
                for x in range(w):
                    d2[x] = zero
                if n > 0:
                    for ch in range(c):
                        A = image[ch, y, 0:n]
                        B = image[ch, yy, xo : xo + n]
                        for i in range(n):
                            t = A[i] - B[i]
                            d2[i] += t * t
                for i in range(n):
                    vals[i] = _exp(spatial - min(d2[i] * inv_sc, cp))
                for i in range(n, w):
                    vals[i] = zero
                _store_weights(out[ch_out, y], vals)


def _block_span(k, y0, y1, h, w, dys, dxs, aat, cut):
    """Neighbour ``k`` of the rows ``[y0, y1)`` seen as one flat span: ``[lo, hi)`` in the block's
    flat pixel numbers, and the flat offsets ``g`` of the neighbours' maps and ``ga`` of the
    weights (compact storage keeps "up"/"left" at ``j``), both added to a block pixel number.

    Rows whose neighbour row does not exist are left out; so are the first / last pixels whose
    neighbour would lie before the first or after the last pixel of the maps. A pixel whose
    neighbour is past its row's end stays in: its flat neighbour is a pixel of the next (or
    previous) row, and its weight is 0 (``compact_affinity`` stores 0 for neighbours outside the
    image), so it adds exactly +0 to every sum (all of them are >= 0). One span per neighbour
    and block instead of one per row: each span costs the vectoriser's overlap checks and a
    scalar remainder. ``cut`` (single-row blocks): cut the span to the pixels whose neighbour is
    inside the row instead, which needs nothing of the weights.
    """
    dy = dys[k]
    dx = dxs[k]
    ya = max(y0, -dy)
    yb = min(y1, h - dy)
    g = (y0 + dy) * w + dx
    ga = g if aat[k] else y0 * w
    lo = (ya - y0) * w
    hi = (yb - y0) * w
    if cut and hi > lo:  # one row: the pixels whose neighbour is inside it
        lo = max(0, -dx)
        hi = min(w, w - dx)
    lo = max(lo, -g)
    hi = min(hi, h * w - g)
    return lo, hi, g, ga


def _block_count(rows_per_block, h):
    """Rows per block (at least 1, at most ``h``) and the number of blocks of an ``h``-row map."""
    nr = max(1, min(rows_per_block, h))
    return nr, (h + nr - 1) // nr


def _block(b_, nr, h, w):
    """Block ``b_`` of ``nr``-row blocks: its rows ``[y0, y1)``, its pixel count, and whether its
    spans are cut to their row (single-row blocks, :func:`_block_span`)."""
    y0 = np.int64(b_) * nr  # prange's index may be unsigned: uint64 + int64 would be float64
    y1 = min(y0 + nr, h)
    return y0, y1, (y1 - y0) * w, nr == 1


def _chunk(t_, n_blocks, nch, nr, h):
    """Chunk ``t_`` of ``nch`` runs of consecutive ``nr``-row blocks (:func:`_d_kernel`): its index
    as int64, its blocks ``[b_lo, b_hi)`` and rows ``[Y0, Y1)``."""
    t = np.int64(t_)  # prange's index may be unsigned (see _block)
    b_lo = t * n_blocks // nch
    b_hi = (t + 1) * n_blocks // nch
    return t, b_lo, b_hi, b_lo * nr, min(b_hi * nr, h)


def _held(y, Y0, reach, L):
    """Where a chunk starting at row ``Y0`` holds its result row ``y`` (:func:`_d_kernel`): its first
    ``reach`` rows each in a slot of their own, the others in a ring of ``L`` slots after them."""
    return y - Y0 if y < Y0 + reach else reach + y % L


def _write_back(out_d, out_cd, held_d, held_c, t, y_from, y_to, Y0, reach, L):
    """Rows ``[y_from, y_to)`` of chunk ``t`` from where they are held into the maps; returns ``y_to``
    (or ``y_from`` if the range is empty)."""
    y = y_from
    while y < y_to:
        i = _held(y, Y0, reach, L)
        out_d[y] = held_d[t, i]
        out_cd[y] = held_c[t, i]
        y += 1
    return y


def _totals_kernel(aff, ach, aat, dys, dxs, rows_per_block, out):
    """``out`` ``(H, W)``: per pixel the sum of its neighbours' affinity weights ``sum_k a_k``, over
    the spans and in the order the D- and N-steps visit them (blocks of ``rows_per_block`` rows,
    :func:`_block_span`; the neighbour table's order), so bit for bit the total each step summed
    per iteration. It depends on the affinity only: made once per level, it is one read-modify-write
    stream fewer in both steps' neighbour loops (~0.94x each at 2048x2048)."""
    h, w = out.shape
    nk = dys.shape[0]
    nr_max, n_blocks = _block_count(rows_per_block, h)
    hw = h * w
    AF = aff.reshape(aff.shape[0], hw)
    OF = out.reshape(hw)
    for b_ in prange(n_blocks):
        y0, y1, n, cut = _block(b_, nr_max, h, w)
        TO = OF[y0 * w : y1 * w]
        TO[:] = 0.0
        for k in range(nk):
            lo, hi, g, ga = _block_span(k, y0, y1, h, w, dys, dxs, aat, cut)
            if hi <= lo:
                continue
            A = AF[ach[k], ga + lo : ga + hi]
            T = TO[lo:hi]
            for i in range(hi - lo):
                T[i] += _weight(A[i])


def _ray_step(kinv, dx, dy, step):
    """``K^-1 (dx, dy, 0)``'s x and y rounded to the dtype of ``step`` (a 2-buffer): the loops stay
    in it. Its z is 0: the kernels take ``K^-1``'s last row as (0, 0, 1) (:func:`unit_rz`)."""
    step[0] = kinv[0, 0] * dx + kinv[0, 1] * dy
    step[1] = kinv[1, 0] * dx + kinv[1, 1] * dy
    return step[0], step[1]


def _plane_test(nx, ny, nz, rx, ry, sx, sy, lim, d_j, r_min, r_max, minus_one, zero):
    """Whether neighbour ``j``'s plane (normal ``n``, ray ``r_i + s``) reaches pixel ``i`` (ray ``r``)
    in front of it with a plausible depth ratio, and the ratio's numerator and denominator.

    Rays' z is 1 and the step's z 0 (:func:`unit_rz`), so the z terms are ``n_z`` itself: bit for
    bit ``n_z * 1`` and ``n_z * (1 + 0)``, two multiplications fewer per neighbour.

    ``r_min < pnum / pd < r_max`` is tested without dividing (``pd < 0`` flips the tests): the
    D-step's divisions were its cost (3 -> 1 per neighbour: 1.1-1.25x, measured). NaN and inf fail
    these tests as they failed the ratio's (the reference's isfinite); bitwise ``&`` (no short
    circuit) keeps the caller's loop free of branches. ``minus_one``, ``zero``: constants in the
    maps' dtype (a Python float would promote a float32 loop to float64).
    Returns:
        ``pnum, pd, ok`` (``pd`` is -1 where the plane is not in front).
    """
    pden = nx * rx + ny * ry + nz
    pnum = nx * (rx + sx) + ny * (ry + sy) + nz
    front = pden < lim
    pd = pden if front else minus_one
    return pnum, pd, front & (pnum < r_min * pd) & (pnum > r_max * pd) & (d_j > zero)


def _d_sums(rows, cst, blend, inverse):
    """The D-step's sums over one neighbour's row span: ``rows`` its 0-based row slices (weights,
    the neighbour's maps, pixel i's rays and sums), ``cst`` the ray step and constants.

    ``blend``, ``inverse``: the propagation and the mean, passed as constants so that each of the
    four inlined copies keeps only its own arithmetic (LLVM neither unswitches nor folds these
    loop-invariant tests itself: the plane propagation ran the blend's arithmetic with a zero
    factor). The blend is the reference's formula (``steps.d_step``) as written there."""
    A, DJ, NX, NY, NZ, CD, CN, RX, RY, LIM, NUM, DEN, VO = rows
    sx, sy, r_min, r_max, minus_one, zero, one, inv_full = cst
    for i in range(DJ.shape[0]):
        a = _weight(A[i])
        d_j = DJ[i]
        pnum, pd, ok = _plane_test(
            NX[i], NY[i], NZ[i], RX[i], RY[i], sx, sy, LIM[i], d_j, r_min, r_max, minus_one, zero
        )
        c_nj = CN[i]
        ca = CD[i] * a
        if blend:
            # blend: weight c_d w (not c_d c_n w), the slope scaled by s_j = min(1, c_n / full)
            # (steps.d_step): d_j + s_j (d_ji - d_j) = d_j eff, eff pd = pd + s_j (pnum - pd)
            e_pd = pd + min(c_nj * inv_full, one) * (pnum - pd)
            cw = ca
        else:
            e_pd = pnum
            cw = CD[i] * c_nj * a
        wv = cw if ok else zero
        # one division for both means: 1 / (d_j eff) = pd / (d_j eff pd)
        dep = d_j * e_pd
        if inverse:
            nu = pd if ok else one
            de = dep if ok else one
        else:
            nu = dep
            de = pd
        val = nu / de
        NUM[i] += wv * val
        DEN[i] += wv
        VO[i] += ca if wv > zero else zero


def _d_kernel(
    depth,
    normal,
    cd,
    cn,
    ad,
    ac,
    aff,
    ach,
    aat,
    tot,
    dys,
    dxs,
    kinv,
    alpha,
    decay,
    plane_eps,
    ratio_max,
    conf_eps,
    blend,
    inverse,
    out_d,
    out_cd,
    rows_per_block,
    chunks,
):
    """One Jacobi D-step + ``_evolve`` of conf_d; reads the current maps, writes ``out_d``, ``out_cd``,
    which may be ``depth`` and ``cd`` themselves (rows are held back until no block reads them).
    ``tot``: each pixel's weight total (:func:`affinity_totals`); rays' z is 1 (:func:`unit_rz`);
    ``chunks``: how many runs of consecutive blocks go in parallel (:func:`d_chunks`).

    ``blend`` > 0: ``propagation="blend"`` with that full-slope confidence (``steps.d_step``), 0: the
    paper's plane propagation. ``inverse``: ``mean="inverse"``, the weighted mean of inverse depths.

    Per block of ``rows_per_block`` rows, neighbours outer and pixels inner: the inner loop streams
    contiguous 0-based slices of the flat maps without bounds tests (each neighbour's span is cut
    in advance, :func:`_block_span`) and without branches (selects), so LLVM vectorises it;
    per-pixel sums live in the block's buffers. One span per block and neighbour rather than per
    row: each span pays the vectoriser's overlap checks and a scalar remainder (D-step 0.78-0.81x
    at 640x480, 0.94-0.96x at 2048x2048, bit-identical). The neighbour loop and the epilogue compute
    in the maps' dtype (like the torch reference); the prologue's rays in float64, per row.
    """
    h, w = depth.shape
    nk = dys.shape[0]
    dt = depth.dtype
    # constants in the maps' dtype: a Python float would promote the float32 loop to float64
    cst = np.empty(9, dt)
    cst[0] = 0.0
    cst[1] = -1.0
    cst[2] = 1.0 / ratio_max
    cst[3] = ratio_max
    cst[4] = 1.0
    cst[5] = 1.0 / blend if blend > 0.0 else 0.0
    cst[6] = 0.1
    cst[7] = decay
    cst[8] = conf_eps
    zero = cst[0]
    minus_one = cst[1]
    r_min = cst[2]
    r_max = cst[3]
    one = cst[4]
    inv_full = cst[5]
    tenth, dec, ceps = cst[6], cst[7], cst[8]
    blended = blend > 0.0  # propagation="blend": only a flag now (each mode has its own loop)
    xs = np.arange(w).astype(np.float64)
    # blocks of rows as one span per neighbour (see _block_span): rows_per_block 1 cuts each span
    # to the pixels whose neighbour is inside the row, as any affinity needs
    nr_max, n_blocks = _block_count(rows_per_block, h)
    hw = h * w
    DF = depth.reshape(hw)
    NXF = normal[0].reshape(hw)
    NYF = normal[1].reshape(hw)
    NZF = normal[2].reshape(hw)
    CDF = cd.reshape(hw)
    CNF = cn.reshape(hw)
    AF = aff.reshape(aff.shape[0], hw)
    TF = tot.reshape(hw)  # the weights' sum per pixel (_totals_kernel)
    # In place: out_d / out_cd may be depth / cd themselves (the level keeps no second pair of
    # maps, 2 maps fewer). Each of ``nch`` chunks of consecutive blocks runs its blocks in order and
    # holds their results (_held: a ring of L rows) until no later block of the chunk reads those
    # rows (``reach`` rows past a block: |dy| and the rows a span's |dx| wraps across, at most); a
    # chunk's first and last ``reach`` rows, which the chunks beside it read, are written after every
    # chunk is done. So every block reads the maps as they were: a Jacobi step, as before.
    reach = 0
    for k in range(nk):
        reach = max(reach, abs(dys[k]) + (abs(dxs[k]) + w - 1) // w)
    L = reach + nr_max
    nch = max(1, min(n_blocks, chunks))
    held_d = np.empty((nch, reach + L, w), dt)  # per chunk: its first rows, then a ring (_held)
    held_c = np.empty((nch, reach + L, w), dt)
    for t_ in prange(nch):
        t, b_lo, b_hi, Y0, Y1 = _chunk(t_, n_blocks, nch, nr_max, h)
        wb = Y0 + reach  # the next row to write back from the ring
        for b_ in range(b_lo, b_hi):
            y0, y1, n, cut = _block(b_, nr_max, h, w)
            # rows no block from this one on reads (nor the next chunk: below Y1 - reach)
            wb = _write_back(out_d, out_cd, held_d, held_c, t, wb, min(y0 - reach, Y1 - reach), Y0, reach, L)
            rx = np.empty(n, dt)
            ry = np.empty(n, dt)
            lim = np.empty(n, dt)
            num = np.empty(n, dt)
            den = np.empty(n, dt)
            vouch = np.zeros(n, dt)
            fb_num = np.zeros(n, dt)
            fb_den = np.zeros(n, dt)
            fb_vouch = np.zeros(n, dt)
            step = np.empty(2, dt)
            n_holes = 0
            for y in range(y0, y1):
                o = (y - y0) * w
                DR = depth[y]
                ADR = ad[y]
                ACR = ac[y]
                c0 = kinv[0, 1] * y + kinv[0, 2]
                c1 = kinv[1, 1] * y + kinv[1, 2]
                c2 = kinv[2, 1] * y + kinv[2, 2]
                RXr = rx[o : o + w]
                RYr = ry[o : o + w]
                LIMr = lim[o : o + w]
                NUMr = num[o : o + w]
                DENr = den[o : o + w]
                # row slices and float columns (an int-to-float per lane does not vectorise): this loop
                # vectorises; the same float64 arithmetic as per pixel
                for x in range(w):
                    n_holes += 1 if DR[x] <= 0.0 else 0
                    fx = xs[x]
                    qx = kinv[0, 0] * fx + c0
                    qy = kinv[1, 0] * fx + c1
                    qz = kinv[2, 0] * fx + c2
                    RXr[x] = qx
                    RYr[x] = qy
                    LIMr[x] = -plane_eps * math.sqrt(max(qx * qx + qy * qy + qz * qz, 1e-20))
                    a_c = alpha * np.float64(ACR[x])
                    a_d = np.float64(ADR[x])
                    NUMr[x] = a_c * ((1.0 / (a_d if a_d > 0.0 else 1.0) if a_d > 0.0 else 0.0) if inverse else a_d)
                    DENr[x] = a_c
            holes = n_holes > 0
            for k in range(nk):
                lo, hi, g, ga = _block_span(k, y0, y1, h, w, dys, dxs, aat, cut)
                if hi <= lo:
                    continue  # no pixel of the block has this neighbour: weight 0 in every sum
                dx = dxs[k]
                # ray of j as r_i + K^-1 (dx, dy, 0), like the reference (its z step is 0: unit_rz)
                sx, sy = _ray_step(kinv, dx, dys[k], step)
                # 0-based 1-D slices: numba's negative-index wrap-around test on a signed index is a
                # branch per load that kept LLVM from vectorising (4.7x, measured)
                A = AF[ach[k], ga + lo : ga + hi]  # weights: _weight(A[i]) (bfloat16 or float)
                DJ = DF[g + lo : g + hi]
                NX = NXF[g + lo : g + hi]
                NY = NYF[g + lo : g + hi]
                NZ = NZF[g + lo : g + hi]
                CD = CDF[g + lo : g + hi]
                CN = CNF[g + lo : g + hi]
                RX = rx[lo:hi]
                RY = ry[lo:hi]
                LIM = lim[lo:hi]
                NUM = num[lo:hi]
                DEN = den[lo:hi]
                VO = vouch[lo:hi]
                FN = fb_num[lo:hi]
                FD = fb_den[lo:hi]
                FV = fb_vouch[lo:hi]
                rows = (A, DJ, NX, NY, NZ, CD, CN, RX, RY, LIM, NUM, DEN, VO)
                cs = (sx, sy, r_min, r_max, minus_one, zero, one, inv_full)
                # the loop specialised per mode (_d_sums): D-step 0.83x for the plane propagation
                if blended:
                    if inverse:
                        _d_sums(rows, cs, True, True)
                    else:
                        _d_sums(rows, cs, True, False)
                elif inverse:
                    _d_sums(rows, cs, False, True)
                else:
                    _d_sums(rows, cs, False, False)
                if holes:
                    # the fallback of a pixel without depth that no plane reached: the mean depth of
                    # the neighbours that have one. Only blocks with such a pixel need it (few, after
                    # the first iterations), so it is a second pass rather than 3 more sums in the first
                    for i in range(hi - lo):
                        a = _weight(A[i])
                        d_j = DJ[i]
                        ok = _plane_test(
                            NX[i],
                            NY[i],
                            NZ[i],
                            RX[i],
                            RY[i],
                            sx,
                            sy,
                            LIM[i],
                            d_j,
                            r_min,
                            r_max,
                            minus_one,
                            zero,
                        )[2]
                        has_j = d_j > zero
                        c_nj = CN[i]
                        cw = CD[i] * a if blended else CD[i] * c_nj * a  # as in _d_sums
                        fb = cw if (has_j & (ok ^ True)) else zero
                        if inverse:
                            d_v = one / (d_j if has_j else one)
                        else:
                            d_v = d_j
                        FN[i] += fb * d_v
                        FD[i] += fb
                        FV[i] += CD[i] * a if fb > zero else zero
            # epilogue without branches (selects; a discarded division by 0 is harmless under
            # error_model="numpy"), so that it vectorises too; in the maps' dtype (8 lanes, not 4)
            for y in range(y0, y1):
                o = (y - y0) * w
                DR = depth[y]
                CDR = cd[y]
                NUMr = num[o : o + w]
                DENr = den[o : o + w]
                FNr = fb_num[o : o + w]
                FDr = fb_den[o : o + w]
                FVr = fb_vouch[o : o + w]
                VOr = vouch[o : o + w]
                TOr = TF[y * w : y * w + w]
                # the block's rows wait in the chunk's buffers until no block reads them any more
                slot = _held(y, Y0, reach, L)
                OD = held_d[t, slot]
                OCD = held_c[t, slot]
                for x in range(w):
                    d_i = DR[x]
                    nm = NUMr[x]
                    dn = DENr[x]
                    fn = FNr[x]
                    fd = FDr[x]
                    if inverse:  # weights over weighted inverse depths
                        nm, dn, fn, fd = dn, nm, fd, fn
                    tt = TOr[x]
                    has = (dn > zero) & (nm > zero) if inverse else dn > zero
                    use_fb = (has ^ True) & (d_i <= zero) & (fd > zero)
                    new = nm / (dn if has else one) if has else d_i
                    new = fn / (fd if use_fb else one) if use_fb else new
                    v = tenth * FVr[x] if use_fb else VOr[x]
                    sup = v / (tt if tt > zero else one) if tt > zero else zero
                    sup = dec * min(max(sup, zero), one)
                    c_i = CDR[x]
                    kept = max(c_i, max(sup, ceps)) if sup > zero else c_i
                    OD[x] = new
                    # has_depth is "depth > 0" of the stored map
                    OCD[x] = kept if new > zero else zero

        _write_back(out_d, out_cd, held_d, held_c, t, wb, Y1 - reach, Y0, reach, L)
    for t_ in prange(nch):  # the chunks' boundary rows, now that no block reads them
        t, _, _, Y0, Y1 = _chunk(t_, n_blocks, nch, nr_max, h)
        _write_back(out_d, out_cd, held_d, held_c, t, Y0, min(Y0 + reach, Y1), Y0, reach, L)
        _write_back(out_d, out_cd, held_d, held_c, t, max(Y0 + reach, Y1 - reach), Y1, Y0, reach, L)


def _fit_terms(a, d_j, c_j, d_i, sc, rx, ry, sx, sy, gx, gy):
    """Neighbour ``j``'s plane-fit weight ``c_j a`` and its offset ``(dp, dq, dz)`` from pixel ``i``
    in pixel-footprint units: ``P_j - P_i = (d_j - d_i) r_j + d_i (r_j - r_i)``, no cancellation
    of two nearly equal points (in float32 that cost ~5e-5 relative at f ~ 500 px).

    Scaled by ``sc = f / d_i``, the second term is ``f (r_j - r_i) = (gx, gy, 0)``: the same for
    every pixel with depth (pixels without one have no fit), and 0 in z as rays' z is 1
    (:func:`unit_rz`), so ``dz`` is ``e`` itself: five multiplications and one stream fewer per
    neighbour. In float32 bit for bit the per-pixel ``d_i sc`` it replaces (that rounds to f); in
    float64 ``d_i (f / d_i)`` could be an ulp off f, so float64 results moved by ~1e-11."""
    e = (d_j - d_i) * sc
    return c_j * a, e * (rx + sx) + gx, e * (ry + sy) + gy, e


def _fit_one(aff, depth, cd, own, sums, x0, x1, nb):
    """Adds neighbour ``nb = (affinity channel, weights' flat offset, maps' flat offset,
    K^-1 (dx, dy, 0)'s x and y, f times them)`` of the block's pixels ``[x0, x1)`` to the plane-fit
    sums ``sums``; ``aff`` ``(C, H W)``, ``depth``, ``cd`` ``(H W,)`` (flat maps,
    :func:`_block_span`); ``own``: the block's depth, footprint scales and rays' x and y. 0-based
    1-D slices, so that the loop vectorises (:func:`_d_kernel`)."""
    if x1 <= x0:
        return
    c, ga, g, sx, sy, gx, gy = nb
    DIr, SCr, RXr, RYr = own
    s11, s12, s22, t1, t2, szz, sw = sums
    A = aff[c, ga + x0 : ga + x1]  # weights: _weight(A[i]) (bfloat16 or float)
    DJ = depth[g + x0 : g + x1]
    CD = cd[g + x0 : g + x1]
    DI = DIr[x0:x1]
    SC = SCr[x0:x1]
    RX = RXr[x0:x1]
    RY = RYr[x0:x1]
    S11 = s11[x0:x1]
    S12 = s12[x0:x1]
    S22 = s22[x0:x1]
    T1 = t1[x0:x1]
    T2 = t2[x0:x1]
    SZZ = szz[x0:x1]
    SW = sw[x0:x1]
    for i in range(x1 - x0):
        a = _weight(A[i])
        wk, dp, dq, dz = _fit_terms(a, DJ[i], CD[i], DI[i], SC[i], RX[i], RY[i], sx, sy, gx, gy)
        S11[i] += wk * dp * dp
        S12[i] += wk * dp * dq
        S22[i] += wk * dq * dq
        T1[i] += wk * dp * dz
        T2[i] += wk * dq * dz
        SZZ[i] += wk * dz * dz
        SW[i] += wk


def _fit_pair(aff, depth, cd, own, sums, x0, x1, nb, nb2):
    """:func:`_fit_one` for two neighbours in one pass (the first's terms added first, as two passes)."""
    c, ga, g, sx, sy, gx, gy = nb
    c2, ga2, g2, tx, ty, hx, hy = nb2
    DIr, SCr, RXr, RYr = own
    s11, s12, s22, t1, t2, szz, sw = sums
    A = aff[c, ga + x0 : ga + x1]
    DJ = depth[g + x0 : g + x1]
    CD = cd[g + x0 : g + x1]
    A2 = aff[c2, ga2 + x0 : ga2 + x1]
    DJ2 = depth[g2 + x0 : g2 + x1]
    CD2 = cd[g2 + x0 : g2 + x1]
    DI = DIr[x0:x1]
    SC = SCr[x0:x1]
    RX = RXr[x0:x1]
    RY = RYr[x0:x1]
    S11 = s11[x0:x1]
    S12 = s12[x0:x1]
    S22 = s22[x0:x1]
    T1 = t1[x0:x1]
    T2 = t2[x0:x1]
    SZZ = szz[x0:x1]
    SW = sw[x0:x1]
    for i in range(x1 - x0):
        di = DI[i]
        sci = SC[i]
        rxi = RX[i]
        ryi = RY[i]
        a = _weight(A[i])
        wk, dp, dq, dz = _fit_terms(a, DJ[i], CD[i], di, sci, rxi, ryi, sx, sy, gx, gy)
        a2 = _weight(A2[i])
        wk2, dp2, dq2, dz2 = _fit_terms(a2, DJ2[i], CD2[i], di, sci, rxi, ryi, tx, ty, hx, hy)
        S11[i] = (S11[i] + wk * dp * dp) + wk2 * dp2 * dp2
        S12[i] = (S12[i] + wk * dp * dq) + wk2 * dp2 * dq2
        S22[i] = (S22[i] + wk * dq * dq) + wk2 * dq2 * dq2
        T1[i] = (T1[i] + wk * dp * dz) + wk2 * dp2 * dz2
        T2[i] = (T2[i] + wk * dq * dz) + wk2 * dq2 * dz2
        SZZ[i] = (SZZ[i] + wk * dz * dz) + wk2 * dz2 * dz2
        SW[i] = (SW[i] + wk) + wk2


def _slopes_t(nx, ny, nz, limit, tiny, one):
    """``geometry.normal_to_slopes`` for one normal, in the dtype of its arguments (``tiny`` = 1e-6,
    ``one`` = 1 in that dtype)."""
    nz = (-tiny if nz < 0 else tiny) if abs(nz) <= tiny else nz
    r = -one / nz
    return min(max(nx * r, -limit), limit), min(max(ny * r, -limit), limit)


def _n_constants(like, limit, alpha, decay, rel_eps, fit_spread, conf_eps, focal):
    """The N-step's constants in the dtype of the maps ``like`` (a Python float would promote a
    float32 loop to float64): 0, 1, 2, limit, 1e-6, alpha, decay, rel_eps, fit_spread, conf_eps,
    inf at 0-10, focal at 17; 11-16 are the row's ray terms, which :func:`_n_kernel` sets per row."""
    cst = np.empty(18, like.dtype)
    cst[0] = 0.0
    cst[1] = 1.0
    cst[2] = 2.0
    cst[3] = limit
    cst[4] = 1e-6
    cst[5] = alpha
    cst[6] = decay
    cst[7] = rel_eps
    cst[8] = fit_spread
    cst[9] = conf_eps
    cst[10] = math.inf
    cst[17] = focal
    return cst


def _fit_solve(m11, m12, m22, m1, m2, an0, an1, an2, prior, ci, valid, ux, uy, uz, n0, n1, n2,
               zero, one, lim, tiny, rel, inf):  # fmt: skip
    """The N-step's normalised 2x2 solve for one pixel (:func:`_n_kernel`'s epilogue, shared with
    :func:`_fit_at_kernel`): from the plane-fit sums ``m..``, the prior normal ``an`` weighted by
    ``prior`` and the fit by ``ci``; ``u`` the pixel's ray (``orient_to_camera``), ``n`` the normal
    kept where the fit is singular; the constants (``rel`` = rel_eps, ``tiny`` = 1e-6) in the maps'
    dtype, as scalars (read from an array in the loop, they would be reloaded after every store).
    Returns the normal and whether it was fitted (``good``)."""
    a_hat, b_hat = _slopes_t(an0, an1, an2, lim, tiny, one)
    a11 = prior + ci * m11
    a12 = ci * m12
    a22 = prior + ci * m22
    b1 = prior * a_hat + ci * m1
    b2 = prior * b_hat + ci * m2
    s = a11 + a22
    good = valid & (s > zero) & (abs(s) < inf)
    det = a11 * a22 - a12 * a12
    # det of the trace-normalised system > rel_eps, without dividing by the trace first
    good = good & (det > rel * s * s) & (abs(det) < inf)
    rd = one / (det if good else one)
    sa = min(max((a22 * b1 - a12 * b2) * rd, -lim), lim)
    sb = min(max((a11 * b2 - a12 * b1) * rd, -lim), lim)
    inv = one / math.sqrt(sa * sa + sb * sb + one)
    flip = (sa * ux + sb * uy - uz) > zero  # orient_to_camera
    inv = -inv if flip else inv
    v0 = sa * inv if good else n0
    v1 = sb * inv if good else n1
    v2 = -inv if good else n2
    return v0, v1, v2, good


def _fit_quality(v0, v1, v2, m11, m12, m22, m1, m2, mzz, sw, tt, zero, one, two, lim, tiny, fsp):
    """``plane_fit_quality`` of normal ``v`` against one pixel's plane-fit sums ``m..`` and the
    neighbours' mean weight ``sw / tt`` (``tt`` the weights' total, :func:`_totals_kernel`):
    returns ``(q, mean_j)``; constants as :func:`_fit_solve` (``fsp`` = fit_spread)."""
    qa, qb = _slopes_t(v0, v1, v2, lim, tiny, one)
    res = qa * qa * m11 + two * qa * qb * m12 + qb * qb * m22 - two * qa * m1 - two * qb * m2 + mzz
    spread = m11 + m22
    sfs = (spread if spread > zero else one) * fsp
    q = sfs / (sfs + max(res, zero)) if spread > zero else zero  # 1 / (1 + res / sfs)
    mean_j = sw / (tt if tt > zero else one) if tt > zero else zero
    return q, mean_j


def _n_kernel(
    depth,
    cd,
    normal,
    cn,
    an,
    anc,
    aff,
    ach,
    aat,
    tot,
    dys,
    dxs,
    kinv,
    focal,
    alpha,
    decay,
    limit,
    rel_eps,
    fit_spread,
    conf_eps,
    fit,
    rows_per_block,
):
    """One N-step + ``_evolve`` of conf_n on the new depth; ``normal`` and ``cn`` in place.

    ``fit=True`` is ``geometry.normals_from_depth`` instead (no data term, the pixel's own weight
    ignored, ``normal`` holding the fallback): ``cn`` becomes the fit's support. ``tot``, rays' z:
    as :func:`_d_kernel`.

    Loop structure as :func:`_d_kernel` (blocks of rows, one span per neighbour): the weighted
    moment sums of the plane fit in the block's buffers (maps' dtype), the 2x2 solve per pixel and
    row in the maps' dtype too and without branches.
    """
    h, w = depth.shape
    nk = dys.shape[0]
    dt = depth.dtype
    xs = np.arange(w).astype(dt)  # column numbers as floats (int64-to-float does not vectorise)
    xs64 = np.arange(w).astype(np.float64)
    # blocks of rows as one span per neighbour (_block_span, as in _d_kernel)
    nr_max, n_blocks = _block_count(rows_per_block, h)
    hw = h * w
    DF = depth.reshape(hw)
    CDF = cd.reshape(hw)
    AF = aff.reshape(aff.shape[0], hw)
    TF = tot.reshape(hw)  # the weights' sum per pixel (_totals_kernel)
    for b_ in prange(n_blocks):
        y0, y1, n, cut = _block(b_, nr_max, h, w)
        cst = _n_constants(depth, limit, alpha, decay, rel_eps, fit_spread, conf_eps, focal)
        zero, one, two, lim, tiny, alp, dec = cst[0], cst[1], cst[2], cst[3], cst[4], cst[5], cst[6]
        rel, fsp, ceps, inf, fdt = cst[7], cst[8], cst[9], cst[10], cst[17]
        rx = np.empty(n, dt)
        ry = np.empty(n, dt)
        scale = np.empty(n, dt)
        s11 = np.zeros(n, dt)
        s12 = np.zeros(n, dt)
        s22 = np.zeros(n, dt)
        t1 = np.zeros(n, dt)
        t2 = np.zeros(n, dt)
        szz = np.zeros(n, dt)
        sw = np.zeros(n, dt)
        step = np.empty(2, dt)
        for y in range(y0, y1):
            o = (y - y0) * w
            DR = depth[y]
            q0 = kinv[0, 1] * y + kinv[0, 2]
            q1 = kinv[1, 1] * y + kinv[1, 2]
            RXr = rx[o : o + w]
            RYr = ry[o : o + w]
            SCr = scale[o : o + w]
            for x in range(w):  # float columns: an int-to-float per lane does not vectorise
                d_i = np.float64(DR[x])
                fx = xs64[x]
                RXr[x] = kinv[0, 0] * fx + q0
                RYr[x] = kinv[1, 0] * fx + q1
                SCr[x] = focal / (d_i if d_i > 0.0 else 1.0)
        sums = (s11, s12, s22, t1, t2, szz, sw)
        own = (DF[y0 * w : y1 * w], scale, rx, ry)  # rays' z: 1 (unit_rz)
        k = 0
        while k < nk:
            x0, x1, g, ga = _block_span(k, y0, y1, h, w, dys, dxs, aat, cut)
            sx, sy = _ray_step(kinv, dxs[k], dys[k], step)  # r_j - r_i = K^-1 (dx, dy, 0)
            # a neighbour and the opposite one (the next in the table) in one pass where both
            # exist: the pixel's own values and the 8 sums are loaded and stored once for two (the
            # loop is bound by its loads and stores); the same sums in the same order as two passes
            k += 1
            if x1 <= x0:
                continue
            nb = (ach[k - 1], ga, g, sx, sy, fdt * sx, fdt * sy)  # f (r_j - r_i): _fit_terms
            lo = hi = x1  # the range both exist in: none
            if k < nk and dys[k] == -dys[k - 1] and dxs[k] == -dxs[k - 1]:
                x02, x12, g2, ga2 = _block_span(k, y0, y1, h, w, dys, dxs, aat, cut)
                if x12 > x02 and min(x1, x12) > max(x0, x02):
                    tx, ty = _ray_step(kinv, dxs[k], dys[k], step)
                    nb2 = (ach[k], ga2, g2, tx, ty, fdt * tx, fdt * ty)
                    k += 1
                    lo = max(x0, x02)
                    hi = min(x1, x12)
                    _fit_pair(AF, DF, CDF, own, sums, lo, hi, nb, nb2)
                    # outside [lo, hi) at most one of the two exists
                    _fit_one(AF, DF, CDF, own, sums, x02, lo, nb2)
                    _fit_one(AF, DF, CDF, own, sums, hi, x12, nb2)
            _fit_one(AF, DF, CDF, own, sums, x0, lo, nb)
            _fit_one(AF, DF, CDF, own, sums, hi, x1, nb)
        # epilogue per row: 0-based row slices in, row buffers out (copied back below), selects
        # instead of branches and reciprocals instead of repeated divisions: it vectorises (20.9 ->
        # 8.1 ms for the whole N-step at 640x480, one thread). With anchor="current" ``an`` IS
        # ``normal``: every pixel reads its prior before the copy-back, as in the reference.
        o0 = np.empty(w, dt)
        o1 = np.empty(w, dt)
        o2 = np.empty(w, dt)
        oc = np.empty(w, dt)
        gd = np.empty(w, dt)
        cis = np.empty(w, dt)
        for y in range(y0, y1):
            o = (y - y0) * w
            DR = depth[y]
            N0 = normal[0, y]
            N1 = normal[1, y]
            N2 = normal[2, y]
            AN0 = an[0, y]
            AN1 = an[1, y]
            AN2 = an[2, y]
            ANC = anc[y]
            CDR = cd[y]
            CNR = cn[y]
            S11r = s11[o : o + w]
            S12r = s12[o : o + w]
            S22r = s22[o : o + w]
            T1r = t1[o : o + w]
            T2r = t2[o : o + w]
            SZZr = szz[o : o + w]
            SWr = sw[o : o + w]
            TOr = TF[y * w : y * w + w]
            # the 2x2 solve in the maps' dtype: in float64 it was half of the N-step's time at 4 MP
            # (4-wide divisions and a square root per pixel); the float32 torch reference solves in
            # float32 too. Constants in that dtype (a Python float would promote the loop)
            cst[11] = kinv[0, 0]
            cst[12] = kinv[1, 0]
            cst[13] = kinv[2, 0]
            cst[14] = kinv[0, 1] * y + kinv[0, 2]
            cst[15] = kinv[1, 1] * y + kinv[1, 2]
            cst[16] = kinv[2, 1] * y + kinv[2, 2]
            k00, k10, k20, c0, c1, c2 = cst[11], cst[12], cst[13], cst[14], cst[15], cst[16]
            for x in range(w):
                d_i = DR[x]
                valid = d_i > zero
                fx = xs[x]
                ux = k00 * fx + c0
                uy = k10 * fx + c1
                uz = k20 * fx + c2
                ci = (one if fit else CDR[x]) if valid else zero
                v0, v1, v2, good = _fit_solve(
                    S11r[x], S12r[x], S22r[x], T1r[x], T2r[x], AN0[x], AN1[x], AN2[x], alp * ANC[x],
                    ci, valid, ux, uy, uz, N0[x], N1[x], N2[x], zero, one, lim, tiny, rel, inf,
                )  # fmt: skip
                o0[x] = v0
                o1[x] = v1
                o2[x] = v2
                gd[x] = one if good else zero
                cis[x] = ci
            for x in range(w):
                # the confidence in a second pass: one loop kept 40 values on the stack per 8 pixels
                # (register pressure, from the assembly); split, the N-step 0.95-0.97x at 2048²
                good = gd[x] > zero
                ci = cis[x]
                valid = DR[x] > zero
                q, mean_j = _fit_quality(
                    o0[x], o1[x], o2[x], S11r[x], S12r[x], S22r[x], T1r[x], T2r[x], SZZr[x], SWr[x], TOr[x],
                    zero, one, two, lim, tiny, fsp,
                )  # fmt: skip
                sup = dec * min(max(min(ci, mean_j) * q, zero), one)
                c_i = CNR[x]
                kept = max(c_i, max(sup, ceps)) if sup > zero else c_i
                support = min(max(mean_j * q, zero), one) if good else zero
                oc[x] = support if fit else (kept if valid else zero)
            N0[:] = o0
            N1[:] = o1
            N2[:] = o2
            CNR[:] = oc


def _fit_at_kernel(depth, cd, normal, sup, aff, ach, aat, tot, dys, dxs, kinv, focal, limit, rel_eps, fit_spread):
    """:func:`_n_kernel`'s plane fit (``fit=True``, ``alpha`` 0) visiting only the pixels with depth:
    bit for bit its normals and support, for levels where few pixels have depth (sparse points),
    whose fit the span loops computed at every pixel and discarded.

    ``normal`` holds the fallback and ``sup`` zeros, as :func:`_n_kernel`'s callers give them; a
    pixel without depth keeps both (the span kernel writes them back unchanged). Per pixel the
    neighbours are added in the table's order, as the span passes add them (a pair pass adds the
    first neighbour's terms first); a neighbour outside the image is left out, where the span
    loops add its weight-0 terms: +0, which leaves every sum as it is (no sum is -0).
    """
    h, w = depth.shape
    nk = dys.shape[0]
    dt = depth.dtype
    hw = h * w
    DF = depth.reshape(hw)
    CDF = cd.reshape(hw)
    AF = aff.reshape(aff.shape[0], hw)
    TF = tot.reshape(hw)
    cst = _n_constants(depth, limit, 0.0, 1.0, rel_eps, fit_spread, 0.0, focal)
    zero, one, two, lim, tiny = cst[0], cst[1], cst[2], cst[3], cst[4]
    rel, fsp, inf, fdt = cst[7], cst[8], cst[10], cst[17]
    # per neighbour K^-1 (dx, dy, 0)'s x, y and f times them (_fit_terms), rounded as _n_kernel's
    nb = np.empty((nk, 4), dt)
    step = np.empty(2, dt)
    for k in range(nk):
        sx, sy = _ray_step(kinv, dxs[k], dys[k], step)
        nb[k, 0] = sx
        nb[k, 1] = sy
        nb[k, 2] = fdt * sx
        nb[k, 3] = fdt * sy
    for y_ in prange(h):
        y = np.int64(y_)  # prange's index may be unsigned (see _block)
        # the row's pixels with depth, then neighbours outer and those pixels inner: the gathers of
        # one neighbour for all of them are independent loads in flight together (one pixel's 16
        # neighbours at a time waited on memory: 2x slower at 5 % with depth, measured)
        m = 0
        px = np.empty(w, np.int64)
        for x in range(w):
            if DF[y * w + x] > zero:
                px[m] = x
                m += 1
        if m == 0:
            continue
        sums = np.zeros((7, m), dt)  # s11 s12 s22 t1 t2 szz sw
        own = np.empty((3, m), dt)  # footprint scale and ray, rounded as _n_kernel's buffers
        q0 = kinv[0, 1] * y + kinv[0, 2]
        q1 = kinv[1, 1] * y + kinv[1, 2]
        for p in range(m):
            fx = np.float64(px[p])
            own[0, p] = focal / np.float64(DF[y * w + px[p]])
            own[1, p] = kinv[0, 0] * fx + q0
            own[2, p] = kinv[1, 0] * fx + q1
        for k in range(nk):
            yj = y + dys[k]
            if yj < 0 or yj >= h:
                continue
            dx = dxs[k]
            c = ach[k]
            sx, sy, gx, gy = nb[k, 0], nb[k, 1], nb[k, 2], nb[k, 3]
            for p in range(m):
                x = px[p]
                xj = x + dx
                if xj < 0 or xj >= w:
                    continue
                i = y * w + x
                j = yj * w + xj
                a = _weight(AF[c, j if aat[k] else i])
                wk, dp, dq, dz = _fit_terms(a, DF[j], CDF[j], DF[i], own[0, p], own[1, p], own[2, p], sx, sy, gx, gy)
                sums[0, p] = sums[0, p] + wk * dp * dp
                sums[1, p] = sums[1, p] + wk * dp * dq
                sums[2, p] = sums[2, p] + wk * dq * dq
                sums[3, p] = sums[3, p] + wk * dp * dz
                sums[4, p] = sums[4, p] + wk * dq * dz
                sums[5, p] = sums[5, p] + wk * dz * dz
                sums[6, p] = sums[6, p] + wk
        # the 2x2 solve and the support as _n_kernel's epilogue, in the maps' dtype (its ray from
        # the column as a float of that dtype, the row's terms rounded to it, as its constants)
        row = np.empty(7, dt)
        row[0] = kinv[0, 0]
        row[1] = kinv[1, 0]
        row[2] = kinv[2, 0]
        row[3] = q0
        row[4] = q1
        row[5] = kinv[2, 1] * y + kinv[2, 2]
        k00, k10, k20, c0, c1, c2 = row[0], row[1], row[2], row[3], row[4], row[5]
        for p in range(m):
            x = px[p]
            row[6] = np.float64(x)
            ux = k00 * row[6] + c0
            uy = k10 * row[6] + c1
            uz = k20 * row[6] + c2
            s11, s12, s22, t1, t2 = sums[0, p], sums[1, p], sums[2, p], sums[3, p], sums[4, p]
            szz, sw = sums[5, p], sums[6, p]
            n0 = normal[0, y, x]
            n1 = normal[1, y, x]
            n2 = normal[2, y, x]
            v0, v1, v2, good = _fit_solve(
                s11, s12, s22, t1, t2, n0, n1, n2, zero,  # the prior's weight: alpha 0 times sup's 0
                one, True, ux, uy, uz, n0, n1, n2, zero, one, lim, tiny, rel, inf,
            )  # fmt: skip
            q, mean_j = _fit_quality(
                v0, v1, v2, s11, s12, s22, t1, t2, szz, sw, TF[y * w + x], zero, one, two, lim, tiny, fsp
            )
            normal[0, y, x] = v0
            normal[1, y, x] = v1
            normal[2, y, x] = v2
            sup[y, x] = min(max(mean_j * q, zero), one) if good else zero


def _upsample_kernel(
    dc,
    nc,
    cdc,
    cnc,
    imgc,
    imgf,
    kinv_c,
    kinv_f,
    sigma_color,
    cap,
    plane_eps,
    ratio_max,
    ixs,
    wxs,
    out_d,
    out_n,
    out_cd,
    out_cn,
    merge,
    prior_weight,
):
    """``pyramid.upsample_prior`` per fine pixel: its four nearest coarse pixels' planes, weighted by
    bilinear position, colour and confidence.

    ``merge=True`` is ``solve.take_prior`` too, in place: ``out_*`` hold the fine level's state and
    a pixel takes the prior (confidence x ``prior_weight``) by its rule, so no full-size prior
    maps exist (4 maps less at the finest level). The prior is rounded to the maps' dtype before
    the rule, as the torch path stores it.

    The coarse row of a tap depends on the fine row only, its column on the fine column only:
    ``ixs[ox]`` (unsigned, clamped) and ``wxs[ox]`` (bilinear weight, 0 outside) are tabulated
    once; each tap's coarse values are gathered into rows first, so that the arithmetic over fine
    columns is branch-free and vectorises (in the maps' dtype).
    """
    hc, wc = dc.shape
    nch, hf, wf = imgf.shape
    dt = out_d.dtype
    for y_ in prange(hf):
        y = np.int64(y_)
        vc = (y - 0.5) / 2  # fine v = 2 v_c + 0.5
        v0 = np.int64(math.floor(vc))
        # in the maps' dtype (8 lanes in float32, not 4): the prior is rounded to it anyway;
        # constants in it too (a Python float would promote the loops to float64)
        cst = np.empty(14, dt)
        cst[0] = 0.0
        cst[1] = 1.0
        cst[2] = -1.0
        cst[3] = 1.0 / ratio_max
        cst[4] = ratio_max
        cst[5] = 1.0 / sigma_color
        cst[6] = cap
        zero, one, minus_one, ratio_min, ratio_mx, inv_sc, cp = cst[0], cst[1], cst[2], cst[3], cst[4], cst[5], cst[6]
        num_d = np.zeros(wf, dt)
        den_d = np.zeros(wf, dt)
        s0 = np.zeros(wf, dt)
        s1 = np.zeros(wf, dt)
        s2 = np.zeros(wf, dt)
        den_n = np.zeros(wf, dt)
        wsum = np.zeros(wf, dt)
        colour = np.empty(wf, dt)
        g_d = np.empty(wf, dt)
        g_cd = np.empty(wf, dt)
        g_cn = np.empty(wf, dt)
        g_0 = np.empty(wf, dt)
        g_1 = np.empty(wf, dt)
        g_2 = np.empty(wf, dt)
        g_j = np.empty(wf, dt)
        g_c = np.empty(wf, dt)
        fy0 = kinv_f[0, 1] * y + kinv_f[0, 2]
        fy1 = kinv_f[1, 1] * y + kinv_f[1, 2]
        fy2 = kinv_f[2, 1] * y + kinv_f[2, 2]
        # the fine rays once per row (not per tap; an int-to-float per lane does not vectorise)
        f_x = np.empty(wf, dt)
        f_y = np.empty(wf, dt)
        f_z = np.empty(wf, dt)
        f_lim = np.empty(wf, dt)
        for x in range(wf):
            fx = kinv_f[0, 0] * x + fy0
            fyy = kinv_f[1, 0] * x + fy1
            fz = kinv_f[2, 0] * x + fy2
            f_x[x] = fx
            f_y[x] = fyy
            f_z[x] = fz
            f_lim[x] = -plane_eps * math.sqrt(fx * fx + fyy * fyy + fz * fz)
        for oy in range(2):
            iy = v0 + oy
            wy64 = 1.0 - abs(vc - iy)
            if iy < 0 or iy >= hc or wy64 <= 0.0:
                continue
            cst[7] = wy64
            cst[8] = kinv_c[0, 0]
            cst[9] = kinv_c[1, 0]
            cst[10] = kinv_c[2, 0]
            cst[11] = kinv_c[0, 1] * iy + kinv_c[0, 2]
            cst[12] = kinv_c[1, 1] * iy + kinv_c[1, 2]
            cst[13] = kinv_c[2, 1] * iy + kinv_c[2, 2]
            wy, k00, k10, k20, cy0, cy1, cy2 = cst[7], cst[8], cst[9], cst[10], cst[11], cst[12], cst[13]
            DC = dc[iy]
            CD = cdc[iy]
            CN = cnc[iy]
            N0 = nc[0, iy]
            N1 = nc[1, iy]
            N2 = nc[2, iy]
            for ox in range(2):
                IX = ixs[ox]
                WX = wxs[ox]
                # the tap's coarse values gathered into contiguous rows first, so that the loop
                # below has no gathers and vectorises (with _exp) instead of running scalar
                for x in range(wf):
                    j = IX[x]
                    g_d[x] = DC[j]
                    g_cd[x] = CD[j]
                    g_cn[x] = CN[j]
                    g_0[x] = N0[j]
                    g_1[x] = N1[j]
                    g_2[x] = N2[j]
                    g_j[x] = j
                    colour[x] = zero
                for c in range(nch):
                    IF = imgf[c, y]
                    IC = imgc[c, iy]
                    for x in range(wf):
                        g_c[x] = IC[IX[x]]
                    for x in range(wf):
                        t = IF[x] - g_c[x]
                        colour[x] += t * t
                for x in range(wf):
                    d_g = g_d[x]
                    wpos = wy * WX[x] * _exp(-min(colour[x] * inv_sc, cp))
                    wpos = wpos if d_g > zero else zero
                    gx = g_0[x]
                    gy = g_1[x]
                    gz = g_2[x]
                    fj = g_j[x]
                    pnum = gx * (k00 * fj + cy0) + gy * (k10 * fj + cy1) + gz * (k20 * fj + cy2)
                    pden = gx * f_x[x] + gy * f_y[x] + gz * f_z[x]
                    front = pden < f_lim[x]
                    ratio = pnum / (pden if front else minus_one)
                    ok = front & (ratio > ratio_min) & (ratio < ratio_mx)
                    d_p = d_g * ratio if ok else d_g
                    c_d = g_cd[x]
                    c_n = g_cn[x]
                    num_d[x] += wpos * c_d * d_p
                    den_d[x] += wpos * c_d
                    s0[x] += wpos * c_n * gx
                    s1[x] += wpos * c_n * gy
                    s2[x] += wpos * c_n * gz
                    den_n[x] += wpos * c_n
                    wsum[x] += wpos
        # the prior in the maps' dtype (rounded as the torch path stores it), and prior_weight too
        pd = np.empty(wf, out_d.dtype)
        pn = np.empty((3, wf), out_d.dtype)
        pcd = np.empty(wf, out_d.dtype)
        pcn = np.empty(wf, out_d.dtype)
        pw = np.empty(1, out_d.dtype)
        pw[0] = prior_weight
        cst[7] = 1e-6
        tiny = cst[7]
        for x in range(wf):
            dd = den_d[x]
            dn = den_n[x]
            ws = wsum[x]
            pd[x] = num_d[x] / (dd if dd > zero else one) if dd > zero else zero
            r = one / (dn if dn > zero else one)
            n0 = s0[x] * r if dn > zero else zero
            n1 = s1[x] * r if dn > zero else zero
            n2 = s2[x] * r if dn > zero else zero
            nn = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
            good = nn > tiny
            inv = one / (nn if good else one)
            pn[0, x] = n0 * inv if good else zero
            pn[1, x] = n1 * inv if good else zero
            pn[2, x] = n2 * inv if good else minus_one
            rw = one / (ws if ws > zero else one)
            pcd[x] = dd * rw if ws > zero else zero
            pcn[x] = dn * rw if (good and ws > zero) else zero
        if not merge:
            for x in range(wf):
                out_d[y, x] = pd[x]
                out_n[0, y, x] = pn[0, x]
                out_n[1, y, x] = pn[1, x]
                out_n[2, y, x] = pn[2, x]
                out_cd[y, x] = pcd[x]
                out_cn[y, x] = pcn[x]
        else:
            for x in range(wf):  # solve.take_prior's rule, pixel by pixel
                ud = pd[x]
                ucd = pw[0] * pcd[x]
                ucn = pw[0] * pcn[x]
                take = (ud > 0) & ((ucd > out_cd[y, x]) | (out_d[y, x] <= 0))
                if take:
                    out_d[y, x] = ud
                    out_cd[y, x] = ucd
                if (ud > 0) & ((ucn > out_cn[y, x]) | (out_d[y, x] <= 0)):
                    out_n[0, y, x] = pn[0, x]
                    out_n[1, y, x] = pn[1, x]
                    out_n[2, y, x] = pn[2, x]
                    out_cn[y, x] = ucn


def _downsample_kernel(d, n, cd, cn, img, sharpness, od, on, ocd, ocn, oimg, normals):
    """``pyramid.downsample`` of one view: 2x2 blocks (odd sizes: the missing pixels weigh 0).

    ``normals=False`` pools depth, its confidence and the image only (``n``, ``cn``, ``on``,
    ``ocn`` are not read or written: where normals are estimated per level they are not needed).
    """
    h, w = d.shape
    nch = img.shape[0]
    h2, w2 = od.shape
    four = sharpness == 4.0
    for y2_ in prange(h2):
        y2 = np.int64(y2_)
        x_from = 0
        if four and not normals and 2 * y2 + 1 < h:
            # the full 2x2 blocks of a row pair, the pyramid's case, in loops without branches or
            # calls that vectorise: the same float64 sums in the same order as the pixel loop below
            x_from = w // 2
            D0, D1, C0, C1 = d[2 * y2], d[2 * y2 + 1], cd[2 * y2], cd[2 * y2 + 1]
            OD, OCD = od[y2], ocd[y2]
            for x2 in range(x_from):
                x = 2 * x2
                c00 = np.float64(C0[x])
                c01 = np.float64(C0[x + 1])
                c10 = np.float64(C1[x])
                c11 = np.float64(C1[x + 1])
                w00 = (c00 * c00) * (c00 * c00)
                w01 = (c01 * c01) * (c01 * c01)
                w10 = (c10 * c10) * (c10 * c10)
                w11 = (c11 * c11) * (c11 * c11)
                sd = (((0.0 + w00 * np.float64(D0[x])) + w01 * np.float64(D0[x + 1])) + w10 * np.float64(D1[x])) + (
                    w11 * np.float64(D1[x + 1])
                )
                scd = (((0.0 + w00 * c00) + w01 * c01) + w10 * c10) + w11 * c11
                swd = (((0.0 + w00) + w01) + w10) + w11
                OD[x2] = sd / (swd if swd > 0.0 else 1.0) if swd > 0.0 else 0.0
                OCD[x2] = scd / (swd if swd > 0.0 else 1.0) if swd > 0.0 else 0.0
            for c in range(nch):
                I0, I1, OI = img[c, 2 * y2], img[c, 2 * y2 + 1], oimg[c, y2]
                for x2 in range(x_from):  # in the image's dtype, as the pixel loop adds
                    x = 2 * x2
                    OI[x2] = 0.0
                    OI[x2] += I0[x]
                    OI[x2] += I0[x + 1]
                    OI[x2] += I1[x]
                    OI[x2] += I1[x + 1]
                    OI[x2] /= 4.0
        for x2 in range(x_from, w2):
            sd = 0.0
            scd = 0.0
            swd = 0.0
            n0 = 0.0
            n1 = 0.0
            n2 = 0.0
            scn = 0.0
            swn = 0.0
            cnt = 0.0
            for c in range(nch):
                oimg[c, y2, x2] = 0.0
            for yy in range(2 * y2, min(2 * y2 + 2, h)):
                for xx in range(2 * x2, min(2 * x2 + 2, w)):
                    c_d = np.float64(cd[yy, xx])
                    wd = (c_d * c_d) * (c_d * c_d) if four else c_d**sharpness  # pow() is a slow call
                    sd += wd * np.float64(d[yy, xx])
                    scd += wd * c_d
                    swd += wd
                    if normals:
                        c_n = np.float64(cn[yy, xx])
                        wn = (c_n * c_n) * (c_n * c_n) if four else c_n**sharpness
                        n0 += wn * np.float64(n[0, yy, xx])
                        n1 += wn * np.float64(n[1, yy, xx])
                        n2 += wn * np.float64(n[2, yy, xx])
                        scn += wn * c_n
                        swn += wn
                    cnt += 1.0
                    for c in range(nch):
                        oimg[c, y2, x2] += img[c, yy, xx]
            for c in range(nch):
                oimg[c, y2, x2] /= cnt
            od[y2, x2] = sd / swd if swd > 0.0 else 0.0
            ocd[y2, x2] = scd / swd if swd > 0.0 else 0.0
            if not normals:
                continue
            if swn > 0.0:
                n0 /= swn
                n1 /= swn
                n2 /= swn
                c_out = scn / swn
            else:
                n0 = n1 = n2 = c_out = 0.0
            nn = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
            good = nn > 1e-6
            on[0, y2, x2] = n0 / nn if good else 0.0
            on[1, y2, x2] = n1 / nn if good else 0.0
            on[2, y2, x2] = n2 / nn if good else -1.0
            ocn[y2, x2] = c_out if good else 0.0


def _clean_kernel(depth, conf, conf_eps, out_d, out_c):
    """``solve._clean`` of a depth map and its confidence in one pass (rows of ``(R, W)`` maps):
    depth that is not finite and > 0 becomes 0; the confidence is 0 there, where it is not
    finite or below ``conf_eps``, and ``min(c, 1)`` elsewhere. The torch form made 9 full-size
    passes and 6 temporaries: 47 -> 16 ms at 4 MP with freed pages returned first, as in the solve."""
    rows, w = depth.shape
    for r in prange(rows):
        cst = np.empty(4, depth.dtype)  # constants in the maps' dtype (as torch compares)
        cst[0] = 0.0
        cst[1] = 1.0
        cst[2] = conf_eps
        cst[3] = math.inf
        zero, one, ceps, inf = cst[0], cst[1], cst[2], cst[3]
        D = depth[r]
        C = conf[r]
        OD = out_d[r]
        OC = out_c[r]
        for x in range(w):
            d = D[x]
            c = C[x]
            ok = (d > zero) & (d < inf)  # NaN fails both
            keep = ok & (c >= ceps) & (c < inf)
            OD[x] = d if ok else zero
            OC[x] = min(c, one) if keep else zero


def _finish_kernel(depth, conf_d, conf_n):
    """``solve()``'s last step on its own maps, in place (rows of ``(R, W)`` maps): where depth is
    not > 0 all three become 0, elsewhere the confidences are clamped to [0, 1] (NaN and -0 kept,
    as torch's ``clamp_``). The torch form made 5 full-size passes and 2 masks (~25 ms at 4 MP)."""
    rows, w = depth.shape
    for r in prange(rows):
        cst = np.empty(2, depth.dtype)  # constants in the maps' dtype
        cst[0] = 0.0
        cst[1] = 1.0
        zero, one = cst[0], cst[1]
        D = depth[r]
        C = conf_d[r]
        N = conf_n[r]
        for x in range(w):
            d = D[x]
            filled = d > zero
            c = C[x]
            c = zero if c < zero else (one if c > one else c)
            cn = N[x]
            cn = zero if cn < zero else (one if cn > one else cn)
            D[x] = d if filled else zero
            C[x] = c if filled else zero
            N[x] = cn if filled else zero


if HAVE_NUMBA:
    _affinity_row3 = njit(cache=True, error_model="numpy")(_affinity_row3)
    _slopes_t = njit(cache=True, inline="always", error_model="numpy")(_slopes_t)
    _fit_terms = njit(cache=True, inline="always", error_model="numpy")(_fit_terms)
    _fit_one = njit(cache=True, inline="always", error_model="numpy")(_fit_one)
    _fit_pair = njit(cache=True, inline="always", error_model="numpy")(_fit_pair)
    _block_span = njit(cache=True, inline="always", error_model="numpy")(_block_span)
    _block_count = njit(cache=True, inline="always", error_model="numpy")(_block_count)
    _block = njit(cache=True, inline="always", error_model="numpy")(_block)
    _chunk = njit(cache=True, inline="always", error_model="numpy")(_chunk)
    _held = njit(cache=True, inline="always", error_model="numpy")(_held)
    _write_back = njit(cache=True, inline="always", error_model="numpy")(_write_back)
    _ray_step = njit(cache=True, inline="always", error_model="numpy")(_ray_step)
    _plane_test = njit(cache=True, inline="always", error_model="numpy")(_plane_test)
    _n_constants = njit(cache=True, inline="always", error_model="numpy")(_n_constants)
    _fit_solve = njit(cache=True, inline="always", error_model="numpy")(_fit_solve)
    _fit_quality = njit(cache=True, inline="always", error_model="numpy")(_fit_quality)
    _d_sums = njit(cache=True, inline="always", error_model="numpy")(_d_sums)
    _affinity_nb = jit_kernel(_affinity_kernel)
    _d_nb = jit_kernel(_d_kernel)
    _n_nb = jit_kernel(_n_kernel)
    _fit_at_nb = jit_kernel(_fit_at_kernel)
    _upsample_nb = jit_kernel(_upsample_kernel)
    _downsample_nb = jit_kernel(_downsample_kernel)
    _clean_nb = jit_kernel(_clean_kernel)
    _finish_nb = jit_kernel(_finish_kernel)
    _totals_nb = jit_kernel(_totals_kernel)


# ------------------------------------------------------------------------------- host side


#: pixels per block of the D- and N-steps (whose rows are one span per neighbour, ``_block_span``):
#: against one row a span, 0.78-0.82x at 640x480 (12 rows), 0.92-0.96x at 2048x2048 (4 rows);
#: 16384 (8 rows) no better there (0.96-0.97x)
BLOCK_PIXELS = 8192

#: the plane fit visits only the pixels with depth (:func:`_fit_at_kernel`, gathers per pixel)
#: where at most this fraction of a level has depth, else every pixel over spans (:func:`_n_kernel`):
#: the same values; the gathers cost as much as the spans near 10 % (256²-2048²), 0.6-0.7x at 5 %,
#: 0.37x at 0.5 % (2048², ``python benchmarks/solver.py --fit``)
FIT_AT_FRACTION = 0.05


def unit_rz(kinv: np.ndarray) -> bool:
    """Whether ``K^-1``'s last row is exactly ``(0, 0, 1)`` (that of any camera matrix ``K`` whose last
    row is), so that every pixel's ray has z = 1: the D- and N-steps' neighbour loops take it as a
    constant instead of a stream of loads (one of ~15: the D-step 0.89-0.93x at 2048x2048), which
    is bit for bit what they computed with it (1.0 * n_z and 1.0 + s_z are exact)."""
    return bool(kinv[2, 0] == 0.0 and kinv[2, 1] == 0.0 and kinv[2, 2] == 1.0)


def pinhole(K: Tensor) -> bool:
    """Whether every ``K`` of a batch ``(B, 3, 3)`` gives rays with z = 1 (:func:`unit_rz`), as the
    numba kernels need; a singular ``K`` is not (the torch path reports it)."""
    try:
        kinv = torch.linalg.inv(K.detach().to("cpu", torch.float64)).numpy()
    except Exception:  # singular or malformed: not ours to word
        return False
    return all(unit_rz(k) for k in kinv.reshape(-1, 3, 3))


def _require_unit_rz(kinv: np.ndarray) -> None:
    if not unit_rz(kinv):
        raise ValueError(
            f"the numba kernels take a camera matrix whose last row is (0, 0, 1); K^-1's is {kinv[2].tolist()} "
            "(backend='torch' solves any K)"
        )


def d_chunks() -> int:
    """Chunks of consecutive row blocks the D-kernel runs in parallel, each in order (its rows held
    back in a ring): 4 per numba thread, so that a work-stealing threading layer (TBB) can hand a
    busy thread's chunks to another; each chunk holds its first and last ``reach`` rows to the end."""
    return 4 * (numba.get_num_threads() if HAVE_NUMBA else 1)


def block_rows(w: int) -> int:
    """Rows per block for maps ``w`` pixels wide (at least 1)."""
    return max(1, BLOCK_PIXELS // max(1, w))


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


def compact_affinity(
    image: np.ndarray,
    offsets: Sequence[int],
    sigma_spatial: float,
    sigma_color: float,
    dtype=np.float32,
    max_color_exponent: float = MAX_COLOR_EXPONENT,
    bf16: bool | None = None,
) -> np.ndarray:
    """Half of :func:`affinity.bilateral_affinity` (the down and right neighbours), by symmetry.

    Args:
        image: ``(C, H, W)`` guide.
        dtype: the weights' dtype (the kernels' maps' dtype).
        bf16: store float32 weights as bfloat16 (``uint16``, the kernels widen them);
            ``None``: :data:`BF16_AFFINITY` for float32, never for float64.
    Returns:
        ``(2 * len(offsets), H, W)``: channel ``2m`` weighs ``(o_m, 0)``, ``2m + 1`` weighs ``(0, o_m)``.
    """
    _require_numba()
    image = np.ascontiguousarray(image)
    offs = np.array([int(o) for o in offsets], np.int64)
    if bf16 is None:
        bf16 = BF16_AFFINITY and np.dtype(dtype) == np.float32
    out = _new_map((2 * len(offs),) + image.shape[1:], np.uint16 if bf16 else dtype)
    with _LAUNCH:
        _affinity_nb(image, offs, float(sigma_spatial), float(sigma_color), float(max_color_exponent), out)
    return out


def widen_affinity(aff: np.ndarray) -> np.ndarray:
    """:func:`compact_affinity`'s maps as floats (bfloat16 ones widened to float32; others as they are)."""
    if aff.dtype != np.uint16:
        return aff
    return (aff.astype(np.uint32) << 16).view(np.float32)


#: the workqueue threading layer must not be entered by two threads at once (it aborts the
#: process): kernel launches from threaded callers (e.g. dask threads) take turns
_LAUNCH = threading.Lock()


def _require_numba() -> None:
    if not HAVE_NUMBA:
        raise RuntimeError("the numba backend needs numba (pip install numba)")


def set_threads(n: int) -> None:
    """Threads of the numba kernels (a worker process of ``idnrefine.parallel`` sets 1)."""
    if HAVE_NUMBA:
        numba.set_num_threads(max(1, min(int(n), cast(Any, numba.config).NUMBA_NUM_THREADS)))


class CompactAffinity(NamedTuple):
    """The compact affinity of one pyramid level (:func:`compact_affinity`), one array per batch item."""

    maps: list
    offsets: tuple
    #: per batch item the ``(H, W)`` sums of each pixel's weights (:func:`affinity_totals`), or None
    totals: list | None = None


def affinity_totals(
    aff: np.ndarray,
    ch: np.ndarray,
    at_j: np.ndarray,
    dys: np.ndarray,
    dxs: np.ndarray,
    rows: int,
    shape: tuple[int, int],
    dtype,
) -> np.ndarray:
    """Each pixel's sum of neighbour weights for the D- and N-kernels (:func:`_totals_kernel`):
    ``aff`` as they take it, ``rows`` their rows per block; ``(H, W)`` in ``dtype``."""
    out = _new_map(shape, dtype)
    with _LAUNCH:
        _totals_nb(aff, ch, at_j, dys, dxs, rows, out)
    return out


def _np_dtype(t: Tensor):
    """The kernels' dtype for maps like ``t``: float64 stays, anything else runs in float32."""
    return np.float64 if t.dtype == torch.float64 else np.float32


def _item(t: Tensor, i: int, np_dtype) -> np.ndarray:
    """Batch item ``i`` of ``t`` as a C-contiguous numpy array (a view where no copy is needed)."""
    return np.ascontiguousarray(t[i].detach().cpu().numpy().astype(np_dtype, copy=False))


def _stack(items: list, device) -> tuple[Tensor, ...]:
    """Per batch item a sequence of kernel outputs -> one ``(B, C, H, W)`` tensor per output
    (``(H, W)`` outputs get ``C = 1``)."""
    out = []
    for j in range(len(items[0])):
        if len(items) == 1:  # a batch of one shares the kernel's buffer: no copy
            t = torch.from_numpy(items[0][j])[None]
        else:
            t = torch.stack([torch.from_numpy(it[j]) for it in items])
        out.append((t[:, None] if t.dim() == 3 else t).to(device))
    return tuple(out)


def normals_from_depth_numba(
    depth: Tensor,
    weight: Tensor,
    image: Tensor,
    K: Tensor,
    offsets: Sequence[int],
    sigma_spatial: float,
    sigma_color: float,
    per_pixel: bool | None = None,
) -> tuple[Tensor, Tensor, CompactAffinity]:
    """``geometry.normals_from_depth(depth, K, weight, offsets, bilateral_affinity(image, ...))`` (CPU, no grad).

    Args:
        depth, weight: ``(B, 1, H, W)`` (depth 0 where missing); image ``(B, 3, H, W)``; K ``(B, 3, 3)``.
        per_pixel: fit pixel by pixel (:func:`_fit_at_kernel`) or over spans (:func:`_n_kernel`),
            the same values; ``None``: pixel by pixel where at most :data:`FIT_AT_FRACTION` of an
            item's pixels have depth.
    Returns:
        normal ``(B, 3, H, W)``, support ``(B, 1, H, W)`` and the level's :class:`CompactAffinity`,
        which :func:`solve_level_numba` reuses.
    """
    _require_numba()
    np_dtype = _np_dtype(depth)
    kinv_t = torch.linalg.inv(K.double())
    focal = torch.sqrt(K[:, 0, 0] * K[:, 1, 1])
    dys, dxs, ch, at_j = neighbour_table(offsets, compact=True)
    maps, totals, outs = [], [], []
    for i in range(depth.shape[0]):
        d = _item(depth[:, 0], i, np_dtype)
        aff = compact_affinity(_item(image, i, np_dtype), offsets, sigma_spatial, sigma_color, dtype=np_dtype)
        rows = block_rows(d.shape[1])
        tot = affinity_totals(aff, ch, at_j, dys, dxs, rows, d.shape, np_dtype)
        wt = _item(weight[:, 0], i, np_dtype)
        if np.any(wt[d <= 0]):  # a weight where there is no depth (solve's inputs never have one)
            wt = np.where(d > 0, wt, 0).astype(np_dtype)
        n = _new_map((3,) + d.shape, np_dtype, zero=True)
        n[2] = -1.0  # the fallback where the fit is singular
        sup = _new_map(d.shape, d.dtype, zero=True)
        kinv = kinv_t[i].detach().cpu().numpy()
        _require_unit_rz(kinv)
        at = per_pixel if per_pixel is not None else np.count_nonzero(d > 0) <= FIT_AT_FRACTION * d.size
        if at:
            with _LAUNCH:
                _fit_at_nb(
                    d, wt, n, sup, aff, ch, at_j, tot, dys, dxs, kinv, float(focal[i]), SLOPE_LIMIT, REL_EPS, FIT_SPREAD
                )
        else:
            with _LAUNCH:
                _n_nb(
                    d,
                    wt,
                    n,
                    sup,
                    n,
                    sup,
                    aff,
                    ch,
                    at_j,
                    tot,
                    dys,
                    dxs,
                    kinv,
                    float(focal[i]),
                    0.0,
                    1.0,
                    SLOPE_LIMIT,
                    REL_EPS,
                    FIT_SPREAD,
                    CONF_EPS,
                    True,
                    rows,
                )
        maps.append(aff)
        totals.append(tot)
        outs.append((n, sup))
    normal, support = _stack(outs, depth.device)
    return normal, support, CompactAffinity(maps, tuple(int(o) for o in offsets), totals)


def solve_level_numba(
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
    own: bool = False,
    propagation: str = "plane",
    full_slope: float = 1.0,
    mean: str = "depth",
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``solve._solve_level`` with the numba kernels (CPU, no gradient). Same arguments, same results.

    ``own=True`` (``anchor="current"`` only): the caller hands over ``depth``, ``normal`` and the
    confidences, which become the level's state and are overwritten (4 maps fewer); else they
    are copied.

    Args:
        depth, conf_d, conf_n: ``(B, 1, H, W)``; normal, image ``(B, 3, H, W)``; K ``(B, 3, 3)``;
        affinity: optional ``(B, 4 len(offsets), H, W)`` full affinity or a :class:`CompactAffinity`
            (reused when the caller has it); else the compact half is computed here.
    Returns:
        depth, normal, conf_d, conf_n like the inputs (new tensors; inputs are not modified).
    """
    _require_numba()
    np_dtype = _np_dtype(depth)
    kinv_t = torch.linalg.inv(K.double())  # float64: tiles (shifted K) get the same rays to the last bit
    focal = torch.sqrt(K[:, 0, 0] * K[:, 1, 1])
    outs = []
    for i in range(depth.shape[0]):

        def arr(t: Tensor, i: int = i) -> np.ndarray:
            return _item(t, i, np_dtype)

        views = _writable_views((depth, normal, conf_d, conf_n), np_dtype) if own and anchor == "current" else None
        if views is not None:
            d, n, cd, cn = views[i]
        else:
            d = arr(depth[:, 0]).copy()
            cd = arr(conf_d[:, 0]).copy()
            n = arr(normal).copy()
            cn = arr(conf_n[:, 0]).copy()
        if isinstance(affinity, CompactAffinity):
            if tuple(int(o) for o in offsets) != affinity.offsets:
                raise ValueError(f"affinity made for offsets {affinity.offsets}, not {tuple(offsets)}")
            aff = affinity.maps[i]
            if aff.dtype != np.uint16 or np_dtype != np.float32:  # bfloat16 weights stay packed
                aff = widen_affinity(aff).astype(np_dtype, copy=False)
            dys, dxs, ch, at_j = neighbour_table(offsets, compact=True)
        elif affinity is not None:
            aff = arr(affinity)
            dys, dxs, ch, at_j = neighbour_table(offsets, compact=False)
        else:
            aff = compact_affinity(arr(image), offsets, sigma_spatial, sigma_color, dtype=np_dtype)
            dys, dxs, ch, at_j = neighbour_table(offsets, compact=True)
        kinv = kinv_t[i].detach().cpu().numpy()
        _require_unit_rz(kinv)
        f = float(focal[i])
        # rows per span: a full affinity given by a caller may weigh neighbours outside the image
        rows = block_rows(d.shape[1]) if isinstance(affinity, CompactAffinity) or affinity is None else 1
        if isinstance(affinity, CompactAffinity) and affinity.totals is not None and affinity.maps[i] is aff:
            tot = affinity.totals[i]  # the fit's, from these very weights
        else:
            tot = affinity_totals(aff, ch, at_j, dys, dxs, rows, d.shape, np_dtype)
        if anchor == "initial":
            d0, cd0, n0, cn0 = arr(depth[:, 0]), arr(conf_d[:, 0]), arr(normal), arr(conf_n[:, 0])
        for _ in range(iterations):
            ad, ac = (d, cd) if anchor == "current" else (d0, cd0)
            with _LAUNCH:
                _d_nb(
                    d,
                    n,
                    cd,
                    cn,
                    ad,
                    ac,
                    aff,
                    ch,
                    at_j,
                    tot,
                    dys,
                    dxs,
                    kinv,
                    float(alpha),
                    float(decay),
                    PLANE_EPS,
                    MAX_DEPTH_RATIO,
                    CONF_EPS,
                    full_slope if propagation == "blend" else 0.0,
                    mean == "inverse",
                    d,  # in place: the kernel holds each row back while a block reads it
                    cd,
                    rows,
                    d_chunks(),
                )
            an, anc = (n, cn) if anchor == "current" else (n0, cn0)
            with _LAUNCH:
                _n_nb(
                    d,
                    cd,
                    n,
                    cn,
                    an,
                    anc,
                    aff,
                    ch,
                    at_j,
                    tot,
                    dys,
                    dxs,
                    kinv,
                    f,
                    float(alpha),
                    float(decay),
                    SLOPE_LIMIT,
                    REL_EPS,
                    FIT_SPREAD,
                    CONF_EPS,
                    False,
                    rows,
                )
        del tot
        outs.append((d, n, cd, cn))
    d_t, n_t, cd_t, cn_t = _stack(outs, depth.device)
    return d_t, n_t, cd_t, cn_t


def _upsample_columns(wf: int, wc: int) -> tuple[np.ndarray, np.ndarray]:
    """Per fine column x and tap ox: the coarse column (clamped, unsigned so numba's indexing has
    no negative-index branch) and its bilinear weight (0 outside the coarse image); ``(2, wf)`` each."""
    x = np.arange(wf)
    uc = (x - 0.5) / 2
    ixs = np.empty((2, wf), np.uint64)
    wxs = np.empty((2, wf))
    for ox in range(2):
        ix = np.floor(uc).astype(np.int64) + ox
        wxs[ox] = np.where((ix >= 0) & (ix < wc), 1.0 - np.abs(uc - ix), 0.0)
        ixs[ox] = np.clip(ix, 0, wc - 1)
    return ixs, wxs


def _upsample_launch(
    prior: tuple,
    image_f: Tensor,
    K_f: Tensor,
    sigma_color: float,
    max_color_exponent: float,
    outs: list,
    merge: bool,
    prior_weight: float,
) -> None:
    """``_upsample_nb`` per batch item; ``outs[i]`` = its four ``(H, W)`` / ``(3, H, W)`` arrays."""
    depth_c, normal_c, conf_d_c, conf_n_c, image_c, K_c = prior
    np_dtype = _np_dtype(depth_c)
    kc, kf = torch.linalg.inv(K_c.double()), torch.linalg.inv(K_f.double())
    ixs, wxs = _upsample_columns(image_f.shape[-1], depth_c.shape[-1])
    wxs = wxs.astype(np_dtype)  # the kernel computes in the maps' dtype
    for i in range(depth_c.shape[0]):

        def arr(t: Tensor, i: int = i) -> np.ndarray:
            return _item(t, i, np_dtype)

        with _LAUNCH:
            _upsample_nb(
                arr(depth_c[:, 0]),
                arr(normal_c),
                arr(conf_d_c[:, 0]),
                arr(conf_n_c[:, 0]),
                arr(image_c),
                arr(image_f),
                kc[i].detach().cpu().numpy(),
                kf[i].detach().cpu().numpy(),
                float(sigma_color),
                float(max_color_exponent),
                PLANE_EPS,
                MAX_DEPTH_RATIO,
                ixs,
                wxs,
                *outs[i],
                merge,
                float(prior_weight),
            )


def upsample_prior_numba(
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
    """:func:`idnrefine.solver.pyramid.upsample_prior` in one pass (CPU, no gradient); same arguments."""
    _require_numba()
    np_dtype = _np_dtype(depth_c)
    hf, wf = image_f.shape[-2:]
    outs = [
        (
            _new_map((hf, wf), np_dtype),
            _new_map((3, hf, wf), np_dtype),
            _new_map((hf, wf), np_dtype),
            _new_map((hf, wf), np_dtype),
        )
        for _ in range(depth_c.shape[0])
    ]
    prior = (depth_c, normal_c, conf_d_c, conf_n_c, image_c, K_c)
    _upsample_launch(prior, image_f, K_f, sigma_color, max_color_exponent, outs, False, 1.0)
    d_t, n_t, cd_t, cn_t = _stack(outs, depth_c.device)
    return d_t, n_t, cd_t, cn_t


def _writable_views(ts: Sequence[Tensor], np_dtype) -> list[list[np.ndarray]] | None:
    """Per batch item, numpy views of ``ts`` (written through to the tensors), or None where a
    tensor is not a C-contiguous CPU tensor of ``np_dtype`` (a view would be a copy)."""
    want = torch.float64 if np_dtype == np.float64 else torch.float32
    if any(t.device.type != "cpu" or t.dtype != want or not t.is_contiguous() or t.requires_grad for t in ts):
        return None
    return [[t[i, 0].numpy() if t.shape[1] == 1 else t[i].numpy() for t in ts] for i in range(ts[0].shape[0])]


def take_prior_numba_(
    depth: Tensor,
    normal: Tensor,
    conf_d: Tensor,
    conf_n: Tensor,
    image: Tensor,
    K: Tensor,
    prior: tuple,
    sigma_color: float,
    prior_weight: float,
    max_color_exponent: float = MAX_COLOR_EXPONENT,
) -> tuple[Tensor, Tensor, Tensor, Tensor] | None:
    """``solve.take_prior`` in place (CPU, no gradient): upsampling and the take rule in one pass,
    without full-size prior maps. Returns the (modified) inputs, or None where they are not
    contiguous float CPU tensors of the prior's dtype (the caller then takes the copying path).
    """
    _require_numba()
    views = _writable_views((depth, normal, conf_d, conf_n), _np_dtype(prior[0]))
    if views is None or depth.dtype != prior[0].dtype:
        return None
    _upsample_launch(prior, image, K, sigma_color, max_color_exponent, views, True, prior_weight)
    return depth, normal, conf_d, conf_n


def downsample_numba(
    depth: Tensor, normal: Tensor | None, conf_d: Tensor, conf_n: Tensor | None, image: Tensor, K: Tensor
) -> tuple[Tensor, Tensor | None, Tensor, Tensor | None, Tensor, Tensor]:
    """:func:`idnrefine.solver.pyramid.downsample` in one pass (CPU, no gradient); same arguments.

    ``normal`` and ``conf_n`` None: only depth, its confidence and the image are pooled (None
    for the normals out), for a pyramid whose normals are estimated per level.
    """
    from idnrefine.geometry import scale_intrinsics
    from idnrefine.solver.pyramid import SHARPNESS, next_size

    _require_numba()
    np_dtype = _np_dtype(depth)
    h2, w2 = next_size(*depth.shape[-2:])
    normals = normal is not None and conf_n is not None
    outs = []
    for i in range(depth.shape[0]):

        def arr(t: Tensor, i: int = i) -> np.ndarray:
            return _item(t, i, np_dtype)

        img = arr(image)
        nshape, cshape = ((3, h2, w2), (h2, w2)) if normals else ((3, 1, 1), (1, 1))
        o = (
            _new_map((h2, w2), np_dtype),
            _new_map(nshape, np_dtype),
            _new_map((h2, w2), np_dtype),
            _new_map(cshape, np_dtype),
            _new_map((img.shape[0], h2, w2), np_dtype),
        )
        if normals:
            assert normal is not None and conf_n is not None
            n_in, cn_in = arr(normal), arr(conf_n[:, 0])
        else:  # same array types (one compiled signature), never read
            n_in, cn_in = np.zeros((3, 1, 1), np_dtype), np.zeros((1, 1), np_dtype)
        with _LAUNCH:
            _downsample_nb(arr(depth[:, 0]), n_in, arr(conf_d[:, 0]), cn_in, img, float(SHARPNESS), *o, normals)
        outs.append(o)
    d_t, n_t, cd_t, cn_t, img_t = _stack(outs, depth.device)
    if not normals:
        return d_t, None, cd_t, None, img_t, scale_intrinsics(K, 0.5)
    return d_t, n_t, cd_t, cn_t, img_t, scale_intrinsics(K, 0.5)


def _cpu_float(t: Tensor) -> bool:
    """Whether ``t`` is a CPU float32 / float64 tensor (what the kernels take without conversion)."""
    return t.device.type == "cpu" and t.dtype in (torch.float32, torch.float64)


def _row_view(t: Tensor) -> np.ndarray | None:
    """A CPU float32 / float64 tensor's memory as ``(rows, W)`` numpy (no copy), or None where it
    is not contiguous or of another dtype (the caller then takes its torch path)."""
    if not _cpu_float(t) or not t.is_contiguous() or t.dim() < 2:
        return None
    return t.detach().view(-1, t.shape[-1]).numpy()


def clean_numba(depth: Tensor, conf: Tensor) -> tuple[Tensor, Tensor] | None:
    """``solve._clean``'s depth and depth confidence in one pass, as new tensors (CPU, no grad).

    Args:
        depth, conf: ``(B, 1, H, W)`` of one float dtype.
    Returns:
        depth (0 where not finite and > 0) and confidence (0 there, where not finite or below
        ``CONF_EPS``, else at most 1), bit for bit the torch form's; None where not applicable.
    """
    _require_numba()
    if conf.shape != depth.shape or conf.dtype != depth.dtype or not _cpu_float(depth):
        return None  # before any copy below
    d, c = depth.contiguous(), conf.contiguous()
    src_d, src_c = _row_view(d), _row_view(c)
    if src_d is None or src_c is None:
        return None
    out_d, out_c = torch.empty_like(d), torch.empty_like(c)
    huge_pages(out_d.numpy())
    huge_pages(out_c.numpy())
    with _LAUNCH:
        _clean_nb(src_d, src_c, CONF_EPS, _row_view(out_d), _row_view(out_c))
    return out_d, out_c


def finish_numba(depth: Tensor, conf_d: Tensor, conf_n: Tensor) -> bool:
    """``solve()``'s output step on its own maps, in place (:func:`_finish_kernel`): depth and both
    confidences 0 where depth is not > 0, the confidences clamped to [0, 1], bit for bit the torch
    form's. Returns False (nothing done) where the maps are not contiguous CPU float maps of one
    shape and dtype."""
    _require_numba()
    if not (depth.shape == conf_d.shape == conf_n.shape and depth.dtype == conf_d.dtype == conf_n.dtype):
        return False
    views = [_row_view(t) for t in (depth, conf_d, conf_n)]
    if any(v is None for v in views):
        return False
    with _LAUNCH:
        _finish_nb(*views)
    return True


def _libc(name: str) -> Any:
    """The C library's function ``name`` through ctypes, or None (no such library or function)."""
    import ctypes
    import ctypes.util

    try:
        return getattr(ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6"), name)
    except (OSError, AttributeError):  # not glibc / not this platform: nothing to do
        return None


_MALLOC_TRIM = _libc("malloc_trim")


def release_free_memory() -> None:
    """Hands freed heap pages back to the OS (glibc ``malloc_trim``; a no-op elsewhere).

    glibc keeps freed maps of a few MB in its heap (its mmap threshold grows to 32 MB after the
    first large free), so a stage's freed temporaries stayed resident under the next stage's new
    maps: 0-44 MB over the live maps at 4 MP, varying run to run (measured: 260-300 MB against
    256 MB live, dense 2048x2048). Called between the solve's stages; costs well under a ms.
    """
    if _MALLOC_TRIM is not None:
        _MALLOC_TRIM(0)


#: Linux's ``MADV_HUGEPAGE``, and the transparent huge page size with 4 KB base pages (x86-64, most arm64)
_MADV_HUGEPAGE = 14
HUGE_PAGE = 2 << 20


def _load_madvise() -> Any:
    """Linux's ``madvise(addr, length, advice)`` with its argument types, or None elsewhere."""
    import ctypes

    fn = _libc("madvise") if sys.platform.startswith("linux") else None
    if fn is not None:
        fn.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
        fn.restype = ctypes.c_int
    return fn


_MADVISE = _load_madvise()


def huge_pages(a: np.ndarray) -> np.ndarray:
    """``a`` itself, with the whole 2 MB pages inside its buffer advised to transparent huge pages
    (``madvise(MADV_HUGEPAGE)``; a no-op off Linux, for buffers under two such pages, or where the
    kernel refuses). Call it on a new map before it is first written.

    Linux's default THP mode ("madvise") backs only ranges that ask with 2 MB pages. For the maps the
    kernels stream through, 4 KB pages cost a page fault each on first touch (a 4 MP solve's
    ~200 MB: ~50 000 faults) and leave the L2 cache's page colouring to chance, so the same D-step
    ran 34 or 42 ms from process to process (measured, captured 2048x2048 arguments; 34-36 ms in 2 MB
    pages). Only pages wholly inside ``a`` are advised: no memory outside it is committed.
    """
    if _MADVISE is None or a.nbytes < 2 * HUGE_PAGE:
        return a
    addr = a.ctypes.data
    start = -(-addr // HUGE_PAGE) * HUGE_PAGE
    end = (addr + a.nbytes) // HUGE_PAGE * HUGE_PAGE
    if end > start:
        _MADVISE(start, end - start, _MADV_HUGEPAGE)  # a hint: its result does not matter
    return a


def _new_map(shape: tuple, dtype: Any, zero: bool = False) -> np.ndarray:
    """``np.empty`` (``np.zeros`` with ``zero``: calloc's fresh pages, untouched) in huge pages where
    they apply (:func:`huge_pages`)."""
    return huge_pages(np.zeros(shape, dtype) if zero else np.empty(shape, dtype))


def numba_available() -> bool:
    return HAVE_NUMBA and os.environ.get("IDNREFINE_NO_NUMBA", "") == ""


def kernels_cached(kernels: tuple | None = None) -> bool:
    """True when numba's on-disk cache holds every solver kernel (or every one of ``kernels``, numba
    dispatchers of another module: PatchMatch's) for this source and numba version.

    Compiling them takes ~30 s on the first run after an install (or an edit of this file): the
    CLI says so first. numba writes ``__pycache__/fast.KERNEL-LINE.pyXY.nbi`` (an index: numba's
    version, this file's mtime and size, the compiled signatures) next to this file, else under
    ``NUMBA_CACHE_DIR`` / the user cache; its own locator finds the index, which we read as numba
    does (an index of another numba version or of an older source counts as absent). Without
    numba nothing is compiled (True); where caching is off every process compiles (False).
    """
    if not numba_available():
        return True
    for kernel in kernels or (
        _affinity_nb,
        _d_nb,
        _n_nb,
        _fit_at_nb,
        _upsample_nb,
        _downsample_nb,
        _clean_nb,
        _totals_nb,
        _finish_nb,
    ):
        index = getattr(getattr(kernel, "_cache", None), "_cache_file", None)
        if index is None:  # a NullCache: compiled in every process
            return False
        try:
            if not index._load_index():
                return False
        except Exception:  # an unreadable index is recompiled by numba, so it is not a cache
            return False
    return True
