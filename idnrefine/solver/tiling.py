"""Memory-bounded solving of large views: the fine pyramid levels in overlapping tiles.

``solve_tiled`` runs the same coarse-to-fine solver as :func:`idnrefine.solver.solve` but never
holds more than one tile's working set of a large level:

* the pyramid (levels, pooling) is decided and built on the whole image, level by level, in
  row strips (pooling is 2x2-local, so strips of even height are exact);
* levels whose untiled solve fits the budget (the coarse ones: each is 1/4 of the one above) are
  solved whole, exactly as ``solve`` does;
* larger levels are solved tile by tile. A tile's core is exact when its halo covers everything
  that can reach it: the Jacobi D- and N-steps each read neighbours up to ``o = max(offsets)`` px
  away, so ``iterations`` iterations reach ``2 · iterations · o`` px; the normal estimate (when
  ``normal is None``) adds ``o`` and the coarse-to-fine prior (four nearest coarse pixels) 2 px.
  Inside the image the only difference to the untiled solve is then rounding (each tile's rays
  come from its own shifted ``K``): measured < 1e-6 relative in float32 (``tests/test_tiling_solve.py``).

Memory model (float32): the level's state is kept whole (cleaned depth, normal, confidences and
the result: ~12 maps, 48 B/px, plus the caller's inputs, 32 B/px; x 4/3 for the coarser levels)
and a tile costs ~``TILE_BYTES_PER_PX`` per pixel of tile + halo (``benchmarks/solver.py --large``
measures a 6000x4000 view under a 3.5 GB cap).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch

from idnrefine.options import SolverOptions, with_overrides
from idnrefine.solver.pyramid import downsample, want_coarser
from idnrefine.solver.solve import (
    SolveResult,
    _clean,
    _initial_normals,
    _solve_level,
    batch_of_one,
    level_iterations,
    level_options,
    numpy_result,
    resolve_backend,
    take_prior,
)

Tensor = torch.Tensor

#: working set of one tile per pixel (crop copies, estimated-normal fit with its full affinity
#: and ~25 temporaries, the kernel's buffers), float32; measured peak ~180 B/px, rounded up
TILE_BYTES_PER_PX = 256
#: what a level keeps whole while it is solved: cleaned inputs and result (~12 float32 maps)
LEVEL_BYTES_PER_PX = 48
#: the caller's own inputs (depth, normal, image, confidence: 8 float32 maps)
INPUT_BYTES_PER_PX = 32
#: rows per strip when a large level is pooled or cleaned (bounds those temporaries)
STRIP_ROWS = 512


def halo(iterations: int, offsets: Sequence[int], estimate: bool) -> int:
    """Pixels of context a tile needs so that its core equals the untiled solve (module doc)."""
    o = max(int(x) for x in offsets)
    return 2 * iterations * o + (o if estimate else 0) + 2


def default_memory() -> int:
    """Half of the memory available now (psutil), at least 512 MB."""
    import psutil

    return max(int(0.5 * psutil.virtual_memory().available), 512 * 2**20)


def tile_size(budget_px: int, halo_px: int, h: int, w: int) -> int | None:
    """Largest even core size ``s`` with ``(s + 2 halo)^2 <= budget_px``; None if the level fits whole."""
    if h * w <= budget_px:
        return None
    side = int(math.isqrt(max(budget_px, 1))) - 2 * halo_px
    return max(64, side - side % 2)


def _shift_K(K: Tensor, x0: int, y0: int) -> Tensor:
    """Intrinsics of a crop starting at pixel ``(x0, y0)``: ``(B, 3, 3)``."""
    K = K.clone()
    K[:, 0, 2] -= x0
    K[:, 1, 2] -= y0
    return K


def _strips(h: int, rows: int = STRIP_ROWS) -> list[tuple[int, int]]:
    rows = max(2, rows - rows % 2)
    return [(y, min(h, y + rows)) for y in range(0, h, rows)]


def _downsample_strips(d, n, cd, cn, img, K):
    """``pyramid.downsample`` in even-height row strips (exact: pooling is 2x2-local)."""
    parts = [
        downsample(d[..., a:b, :], n[..., a:b, :], cd[..., a:b, :], cn[..., a:b, :], img[..., a:b, :], K)
        for a, b in _strips(d.shape[-2])
    ]
    cat = [torch.cat([p[i] for p in parts], -2) for i in range(5)]
    return (*cat, parts[0][5])


def _tiles(h: int, w: int, core: int) -> list[tuple[int, int, int, int]]:
    """Cores ``(y0, y1, x0, x1)`` with even origins covering ``h x w``."""
    return [(y, min(h, y + core), x, min(w, x + core)) for y in range(0, h, core) for x in range(0, w, core)]


def _crop(t: Tensor, y0: int, y1: int, x0: int, x1: int) -> Tensor:
    return t[..., y0:y1, x0:x1].contiguous()


def _estimate_normals_tiled(d, cd, img, K, offsets, sigma_spatial, sigma_color, core, o, backend="torch"):
    """``solve._initial_normals`` tile by tile (radius ``o``): normals, their confidence."""
    h, w = d.shape[-2:]
    n = torch.empty(d.shape[0], 3, h, w, dtype=d.dtype)
    cn = torch.empty_like(d)
    for y0, y1, x0, x1 in _tiles(h, w, core):
        a0, a1, b0, b1 = max(0, y0 - o), min(h, y1 + o), max(0, x0 - o), min(w, x1 + o)
        nn, cc, _ = _initial_normals(
            _crop(d, a0, a1, b0, b1),
            _crop(cd, a0, a1, b0, b1),
            _crop(img, a0, a1, b0, b1),
            _shift_K(K, b0, a0),
            offsets,
            sigma_spatial,
            sigma_color,
            backend,
        )
        n[..., y0:y1, x0:x1] = nn[..., y0 - a0 : y1 - a0, x0 - b0 : x1 - b0]
        cn[..., y0:y1, x0:x1] = cc[..., y0 - a0 : y1 - a0, x0 - b0 : x1 - b0]
    return n, cn


def solve_tiled(
    depth: Any,
    normal: Any,
    image: Any,
    K: Any,
    conf_depth: Any,
    conf_normal: Any = None,
    options: SolverOptions | None = None,
    *,
    max_memory_bytes: int | float | None = None,
    tile: int | None = None,
    **overrides: Any,
) -> SolveResult:
    """:func:`idnrefine.solver.solve` within ``max_memory_bytes`` (default: half the available RAM).

    Same arguments and results as ``solve`` (numpy ``(H, W)`` / ``(H, W, 3)`` or torch ``B = 1``
    maps; CPU). Levels too large for the budget are solved in tiles with a halo of
    :func:`halo` px, so that the result equals the untiled one up to rounding. ``tile`` forces
    the core size (even) of every level larger than it (tests, tuning).
    """
    opt = with_overrides(options, SolverOptions, overrides)
    offsets, levels, reach = tuple(opt.offsets), opt.levels, opt.reach
    sigma_spatial, sigma_color, anchor, prior_weight = opt.sigma_spatial, opt.sigma_color, opt.anchor, opt.prior_weight
    if tile is not None and (tile < 2 or tile % 2):
        raise ValueError(f"tile must be an even size >= 2, got {tile}")
    numpy_in = not isinstance(depth, torch.Tensor)
    if numpy_in:
        depth, normal, image, K, conf_depth, conf_normal = batch_of_one(
            depth, normal, image, K, conf_depth, conf_normal, "cpu"
        )
    if depth.dim() != 4 or depth.shape[0] != 1 or depth.shape[1] != 1:
        raise ValueError(f"solve_tiled takes one view: depth (1,1,H,W), got {tuple(depth.shape)}")
    if anchor not in ("current", "initial"):
        raise ValueError(f"anchor must be 'current' or 'initial', got {anchor!r}")
    backend = resolve_backend(opt.backend, depth, normal, image, K, conf_depth, conf_normal, K=K)
    dtype = depth.dtype if depth.is_floating_point() else torch.float32
    item = torch.finfo(dtype).bits // 8
    budget = int(max_memory_bytes if max_memory_bytes is not None else default_memory())
    h, w = depth.shape[-2:]
    tile_px = _tile_pixels(h, w, budget, item)

    image = image.to(dtype)
    K = K.to(dtype)
    estimate = normal is None
    depth, normal, conf_d, conf_n = _clean(
        depth.to(dtype),
        None if estimate else normal.to(dtype),
        conf_depth.to(dtype),
        None if conf_normal is None else conf_normal.to(dtype),
        fused=backend == "numba",
    )
    o = max(int(x) for x in offsets)
    kw = level_options(opt, backend)

    pyramid: list[tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor] | None] = []
    d, n, cd, cn, img, k = depth, normal, conf_d, conf_n, image, K
    del depth, normal, conf_d, conf_n
    while True:
        hh, ww = d.shape[-2:]
        if estimate:
            core = tile_size(tile_px, o + 2, hh, ww) if tile is None else (tile if max(hh, ww) > tile else None)
            if core is None:
                n, cn, _ = _initial_normals(d, cd, img, k, offsets, sigma_spatial, sigma_color, backend)
            else:
                n, cn = _estimate_normals_tiled(
                    d, cd, img, k, offsets, sigma_spatial, sigma_color, core, o + 2, backend
                )
        assert n is not None and cn is not None  # estimated above, or given (then _clean set conf_n)
        pyramid.append((d, n, cd, cn, img, k))
        if levels is not None:
            more = len(pyramid) < max(1, int(levels)) and max(hh, ww) > 1
        else:
            strong = (cd > 0) & (cd >= 0.5 * cd.amax(dim=(1, 2, 3), keepdim=True))
            more = want_coarser(strong, reach * o)
            del strong
        if not more:
            break
        if backend == "numba":  # one pass, no temporaries: no strips needed
            from idnrefine.solver import fast

            d, n, cd, cn, img, k = fast.downsample_numba(d, n, cd, cn, img, k)
        else:
            d, n, cd, cn, img, k = _downsample_strips(d, n, cd, cn, img, k)

    hal = halo(most_iterations(opt), offsets, False) + 2
    prior: tuple | None = None
    n_levels = len(pyramid)
    for lvl in reversed(range(n_levels)):
        level = pyramid[lvl]
        assert level is not None
        d, n, cd, cn, img, k = level
        pyramid[lvl] = None  # the level's inputs go once its result exists
        del level
        hh, ww = d.shape[-2:]
        its = level_iterations(opt, lvl, n_levels)
        core = tile_size(tile_px, hal, hh, ww) if tile is None else (tile if max(hh, ww) > tile else None)
        if core is None:
            if prior is not None:
                d, n, cd, cn = take_prior(d, n, cd, cn, img, k, prior, sigma_color, prior_weight, backend)
            # the affinity is recomputed inside the level: the same values solve_torch passes
            d, n, cd, cn = _solve_level(d, n, cd, cn, img, k, iterations=its, **kw)
        else:
            out_d, out_n = torch.empty_like(d), torch.empty_like(n)
            out_cd, out_cn = torch.empty_like(cd), torch.empty_like(cn)
            for y0, y1, x0, x1 in _tiles(hh, ww, core):
                a0, a1, b0, b1 = max(0, y0 - hal), min(hh, y1 + hal), max(0, x0 - hal), min(ww, x1 + hal)
                a0, b0 = a0 - a0 % 2, b0 - b0 % 2  # even origins: the coarse crop then aligns
                kc = _shift_K(k, b0, a0)
                td, tn, tcd, tcn, timg = (_crop(t, a0, a1, b0, b1) for t in (d, n, cd, cn, img))
                if prior is not None:
                    pd, pn, pcd, pcn, pimg, pk = prior
                    c0, c1, e0, e1 = a0 // 2, (a1 + 1) // 2, b0 // 2, (b1 + 1) // 2
                    cp = tuple(_crop(t, c0, c1, e0, e1) for t in (pd, pn, pcd, pcn, pimg)) + (_shift_K(pk, e0, c0),)
                    td, tn, tcd, tcn = take_prior(td, tn, tcd, tcn, timg, kc, cp, sigma_color, prior_weight, backend)
                rd, rn, rcd, rcn = _solve_level(td, tn, tcd, tcn, timg, kc, iterations=its, **kw)
                sl = (..., slice(y0 - a0, y1 - a0), slice(x0 - b0, x1 - b0))
                out_d[..., y0:y1, x0:x1] = rd[sl]
                out_n[..., y0:y1, x0:x1] = rn[sl]
                out_cd[..., y0:y1, x0:x1] = rcd[sl]
                out_cn[..., y0:y1, x0:x1] = rcn[sl]
                del rd, rn, rcd, rcn, td, tn, tcd, tcn, timg
            d, n, cd, cn = out_d, out_n, out_cd, out_cn
        prior = (d, n, cd, cn, img, k)

    assert prior is not None  # the pyramid has at least one level
    d, n, cd, cn, _, _ = prior
    filled = d > 0
    res = SolveResult(
        depth=torch.where(filled, d, torch.zeros_like(d)),
        normal=n,
        confidence=torch.where(filled, cd, torch.zeros_like(cd)).clamp(0, 1),
        confidence_normal=torch.where(filled, cn, torch.zeros_like(cn)).clamp(0, 1),
        levels=len(pyramid),
    )
    if not numpy_in:
        return res
    return numpy_result(res)


def most_iterations(opt: SolverOptions) -> int:
    """The most iterations any pyramid level runs (:func:`~idnrefine.solver.solve.level_iterations`):
    what a tile's halo must cover."""
    return max(opt.iterations, opt.fine_iterations or 0)


def _tile_pixels(h: int, w: int, budget: int, itemsize: int) -> int:
    """Pixels (core + halo) of one tile within ``budget`` bytes for an ``h x w`` view.

    Kept whole: every level's state and result (the pyramid is 4/3 of the finest level) and the
    caller's inputs (~10 maps); the rest is one tile's working set.
    """
    s = itemsize / 4
    fixed = (LEVEL_BYTES_PER_PX + INPUT_BYTES_PER_PX) * s * h * w * 4 / 3
    return max(int((budget - fixed) / (TILE_BYTES_PER_PX * s)), 128 * 128)


def plan(
    h: int, w: int, *, max_memory_bytes: int | float, options: SolverOptions | None = None, itemsize: int = 4
) -> dict[str, Any]:
    """The tile size ``solve_tiled`` would use for the finest level (for logs and tests)."""
    opt = options or SolverOptions()
    tile_px = _tile_pixels(h, w, int(max_memory_bytes), itemsize)
    hal = halo(most_iterations(opt), opt.offsets, False) + 2
    return {"halo": hal, "tile_pixels": tile_px, "core": tile_size(tile_px, hal, h, w)}
