"""``solve()``: the confidence-based iterative depth-normal solver, coarse to fine.

Choices this implementation makes where docs/solver.md leaves them open (also in docs/solver.md):

* **Negligible weights.** The colour term of the affinity is capped (``affinity.MAX_COLOR_EXPONENT``)
  and confidences below ``CONF_EPS`` count as 0, so no weight product is ever a float32 denormal.
* **Evolving confidence.** After each D-step a pixel's depth confidence is raised to
  ``γ · support`` when that is higher, ``support = Σ_j c_d,j w_ij / Σ_j w_ij`` over the neighbours
  whose planes reached it (the normalised weight that supported it); after each N-step the normal
  confidence likewise with ``min(c_d,i, Σ_j c_d,j w_ij / Σ_j w_ij)``. ``γ = decay < 1`` makes filled confidence fall
  off with the number of hops from a measurement, so the output confidence means something.
* **Anchor.** ``anchor="current"`` (default, as the reference code): the data term pulls towards
  the current estimate with the current (evolved) confidence. ``anchor="initial"`` (the paper's
  energy): it pulls towards the level's initial estimate with its initial confidence.
* **Densification.** A pyramid (``solver.pyramid``): each level is solved with ``iterations``
  iterations; its result is the prior of the next finer level for every pixel whose own
  confidence is below ``prior_weight`` × the prior's confidence.
* **Output confidence** is the final evolved depth confidence: the input confidence where the
  input was trusted, else the decayed support of the measurements that filled the pixel.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np
import torch

from idnrefine.geometry import default_normal, norm3, normals_from_depth, rays, valid_depth
from idnrefine.options import SolverOptions, with_overrides
from idnrefine.solver.affinity import MAX_COLOR_EXPONENT, bilateral_affinity
from idnrefine.solver.pyramid import downsample, upsample_prior, want_coarser
from idnrefine.solver.steps import d_step, n_step
from idnrefine.tensors import map_tensor, matrix_tensor

Tensor = torch.Tensor

#: confidences below this count as "no data" (keeps weight products out of float32 denormals)
CONF_EPS = 1e-6

#: from this many pixels on, freed heap pages go back to the OS between the stages of a numba
#: solve (``fast.release_free_memory``): the peak memory of a 4 MP solve depends on it; below, the
#: maps are small and the trim cost more than it saved (~1 ms a call in a CLI process, 5 a view)
TRIM_PIXELS = 1 << 20


@dataclass
class SolveResult:
    """What :func:`solve` returns (torch tensors, or numpy arrays for numpy input).

    Attributes:
        depth: ``(B, 1, H, W)``; 0 only where nothing could be filled.
        normal: ``(B, 3, H, W)`` unit, camera frame, facing the camera.
        confidence: ``(B, 1, H, W)`` depth confidence of the result in [0, 1].
        confidence_normal: ``(B, 1, H, W)`` normal confidence in [0, 1].
        levels: number of pyramid levels used.
    """

    depth: Any
    normal: Any
    confidence: Any
    confidence_normal: Any
    levels: int = 1


def _clean(
    depth: Tensor, normal: Tensor | None, conf_d: Tensor, conf_n: Tensor | None, fused: bool = False
) -> tuple[Tensor, Tensor | None, Tensor, Tensor | None]:
    """Missing depth (0, negative, non-finite) and non-finite maps become "no data", conf 0.

    Returns new tensors (never the inputs: the kernels may take them over as their state), made
    with masks rather than ``where`` against zero maps, in place on the new tensor where no
    gradient is wanted (one full-size map per output, not three: at 4 MP the temporaries stayed
    resident in the heap and raised the solve's peak). ``fused``: depth and its confidence in one
    numba pass where it applies (``fast.clean_numba``, the same values).
    """
    grad = torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in (depth, normal, conf_d, conf_n))

    def conf(c: Tensor, extra_invalid: Tensor) -> Tensor:
        c = torch.nan_to_num(c, nan=0.0, posinf=0.0, neginf=0.0)
        if grad:
            c = c.clamp(0, 1)
            return c.masked_fill(extra_invalid | (c < CONF_EPS), 0.0)
        c.clamp_(0, 1)
        return c.masked_fill_(extra_invalid | (c < CONF_EPS), 0.0)

    cleaned = None
    if fused and not grad:
        from idnrefine.solver import fast

        cleaned = fast.clean_numba(depth, conf_d)
    if cleaned is not None:
        depth, conf_d = cleaned
    else:
        invalid = ~valid_depth(depth)
        depth = depth.masked_fill(invalid, 0.0)
        conf_d = conf(conf_d, invalid)
    if normal is not None:
        if cleaned is not None:
            invalid = depth <= 0  # exactly the pixels the pass zeroed
        finite = torch.nan_to_num(normal)
        nbad = ~(torch.isfinite(normal).all(1, keepdim=True) & (norm3(finite) > 0.5))
        normal = torch.where(nbad, default_normal(depth), finite)
        normal = normal / norm3(normal)
        if conf_n is not None:
            conf_n = conf(conf_n, invalid | nbad)
        else:
            conf_n = conf_d.masked_fill(nbad, 0.0)
    return depth, normal, conf_d, conf_n


def _evolve(conf: Tensor, support: Tensor, has_depth: Tensor) -> Tensor:
    """``max(conf, support)`` where a pixel was supported, at least ``CONF_EPS``.

    The floor keeps a pixel filled only from across an edge (support ~e^-20) alive as a weak
    source instead of flushing it to "no data", while no product of weights falls into denormals.
    """
    raised = torch.maximum(conf, support.clamp(min=CONF_EPS))
    return torch.where(has_depth & (support > 0), raised, torch.where(has_depth, conf, torch.zeros_like(conf)))


BACKENDS = ("auto", "torch", "numba", "triton")


def resolve_backend(backend: str, *tensors: Tensor | None, K: Tensor | None = None) -> str:
    """``auto``: the differentiable torch path when a gradient is wanted (grad mode on and an input
    requires grad), else the fused kernels: numba on CPU, Triton on CUDA (``solver.fast``). The
    numba kernels take rays with z = 1 (``K``'s last row (0, 0, 1), every camera model's): another
    ``K`` is solved by torch."""
    from idnrefine.solver import fast

    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    ts = [t for t in tensors if t is not None]
    if backend != "auto":
        return backend
    if torch.is_grad_enabled() and any(t.requires_grad for t in ts):
        return "torch"
    dev = ts[0].device if ts else torch.device("cpu")
    if dev.type == "cpu" and fast.numba_available() and (K is None or fast.pinhole(K)):
        return "numba"
    if dev.type == "cuda":
        from idnrefine.solver import fast_triton  # imports triton: only where it can run

        if fast_triton.available():
            return "triton"
    return "torch"


def take_prior(
    d: Tensor,
    n: Tensor,
    cd: Tensor,
    cn: Tensor,
    img: Tensor,
    k: Tensor,
    prior: tuple,
    sigma_color: float,
    prior_weight: float,
    backend: str = "torch",
    inplace: bool = False,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Hand a coarser level's solution ``prior = (d, n, c_d, c_n, image, K)`` to this level.

    A pixel takes the prior's depth (confidence × ``prior_weight``) where its own depth confidence
    is lower or it has no depth. Depth and normal priors are taken separately: an isolated sparse
    point keeps its measured depth but takes the coarse plane's normal, which it could not fit.
    ``inplace=True`` (numba backend): ``d, n, cd, cn`` may be overwritten and returned.
    """
    pd, pn, pcd, pcn, pimg, pk = prior
    if backend == "numba":
        from idnrefine.solver import fast

        if inplace:  # one pass, no full-size prior maps
            done = fast.take_prior_numba_(d, n, cd, cn, img, k, prior, sigma_color, prior_weight, MAX_COLOR_EXPONENT)
            if done is not None:
                return done
        up = fast.upsample_prior_numba
    else:
        up = upsample_prior
    ud, un, ucd, ucn = up(pd, pn, pcd, pcn, pimg, pk, img, k, sigma_color, MAX_COLOR_EXPONENT)
    ucd, ucn = prior_weight * ucd, prior_weight * ucn
    take = (ud > 0) & ((ucd > cd) | (d <= 0))
    d = torch.where(take, ud, d)
    cd = torch.where(take, ucd, cd)
    take_n = (ud > 0) & ((ucn > cn) | (d <= 0))
    n = torch.where(take_n, un, n)
    cn = torch.where(take_n, ucn, cn)
    return d, n, cd, cn


def _solve_level(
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
    backend: str = "torch",
    own: bool = False,
    propagation: str = "plane",
    full_slope: float = 1.0,
    mean: str = "depth",
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``iterations`` D-step/N-step pairs at one resolution. All maps ``(B, C, H, W)``.

    ``backend`` ``numba`` / ``triton`` run the fused kernels of ``solver.fast`` (same results, no
    gradient); ``torch`` is the differentiable reference below. ``own=True``: the numba kernels
    may take the maps over as their state (the caller no longer uses them).
    """
    if backend in ("numba", "triton"):
        if backend == "numba":
            from idnrefine.solver import fast

            # only the numba kernels can take the caller's maps over
            fused: Callable[..., tuple[Tensor, Tensor, Tensor, Tensor]] = partial(fast.solve_level_numba, own=own)
        else:
            from idnrefine.solver import fast_triton  # imports triton: only when asked for

            fused = fast_triton.solve_level_triton
        return fused(
            depth,
            normal,
            conf_d,
            conf_n,
            image,
            K,
            iterations=iterations,
            offsets=offsets,
            alpha=alpha,
            sigma_spatial=sigma_spatial,
            sigma_color=sigma_color,
            anchor=anchor,
            decay=decay,
            affinity=affinity,
            propagation=propagation,
            full_slope=full_slope,
            mean=mean,
        )
    if affinity is None:
        affinity = bilateral_affinity(image, offsets, sigma_spatial, sigma_color)
    r = rays(K, *depth.shape[-2:])
    d0, n0, cd0, cn0 = depth, normal, conf_d, conf_n
    for _ in range(iterations):
        ad, ac = (depth, conf_d) if anchor == "current" else (d0, cd0)
        depth, sup_d = d_step(
            depth, normal, conf_d, conf_n, ad, ac, r, K, affinity, offsets, alpha, propagation, full_slope, mean
        )
        conf_d = _evolve(conf_d, decay * sup_d, depth > 0)
        an, anc = (normal, conf_n) if anchor == "current" else (n0, cn0)
        normal, sup_n = n_step(depth, normal, conf_d, an, anc, r, K, affinity, offsets, alpha)
        conf_n = _evolve(conf_n, decay * sup_n, depth > 0)
    return depth, normal, conf_d, conf_n


def level_options(opt: SolverOptions, backend: str) -> dict[str, Any]:
    """The keywords of :func:`_solve_level` that come from ``opt`` (all but ``iterations``, the
    level's own affinity and ``own``), for ``solve`` and ``tiling.solve_tiled`` alike."""
    return dict(
        offsets=tuple(opt.offsets),
        alpha=opt.alpha,
        sigma_spatial=opt.sigma_spatial,
        sigma_color=opt.sigma_color,
        anchor=opt.anchor,
        decay=opt.decay,
        backend=backend,
        propagation=opt.propagation,
        full_slope=opt.full_slope_confidence,
        mean=opt.mean,
    )


def level_iterations(opt: SolverOptions, level: int, levels: int) -> int:
    """Iterations of pyramid level ``level`` (0 = finest) of ``levels``: ``opt.fine_iterations``
    at the finest level of a pyramid (it starts from the coarser solution), else ``opt.iterations``."""
    if level == 0 and levels > 1 and opt.fine_iterations is not None:
        return opt.fine_iterations
    return opt.iterations


def _initial_normals(
    depth: Tensor,
    conf_d: Tensor,
    image: Tensor,
    K: Tensor,
    offsets: Sequence[int],
    sigma_spatial: float,
    sigma_color: float,
    backend: str = "torch",
) -> tuple[Tensor, Tensor, Any]:
    if backend == "numba":  # same fit in the fused kernel; its compact affinity is reused by the level
        from idnrefine.solver import fast

        n, support, compact = fast.normals_from_depth_numba(
            depth, conf_d, image, K, offsets, sigma_spatial, sigma_color
        )
        return n, support.mul_(conf_d), compact  # the kernel's own buffer: no copy
    aff = bilateral_affinity(image, offsets, sigma_spatial, sigma_color)
    n, support = normals_from_depth(depth, K, weight=conf_d, offsets=offsets, affinity=aff)
    return n, conf_d * support, aff


def solve_torch(
    depth: Tensor,
    normal: Tensor | None,
    image: Tensor,
    K: Tensor,
    conf_depth: Tensor,
    conf_normal: Tensor | None = None,
    options: SolverOptions | None = None,
    **overrides: Any,
) -> SolveResult:
    """The solver on batched torch tensors; see :func:`idnrefine.solver.solve`."""
    opt = with_overrides(options, SolverOptions, overrides)
    if opt.anchor not in ("current", "initial"):
        raise ValueError(f"anchor must be 'current' or 'initial', got {opt.anchor!r}")
    offsets, levels, reach = tuple(opt.offsets), opt.levels, opt.reach
    sigma_spatial, sigma_color, prior_weight = opt.sigma_spatial, opt.sigma_color, opt.prior_weight
    backend = resolve_backend(opt.backend, depth, normal, image, K, conf_depth, conf_normal, K=K)
    if depth.dim() != 4 or depth.shape[1] != 1:
        raise ValueError(f"depth must be (B,1,H,W), got {tuple(depth.shape)}")
    b, _, h, w = depth.shape
    dtype = depth.dtype if depth.is_floating_point() else torch.float32
    depth = depth.to(dtype)
    # contiguous once here: a channels-last image (a view of an HWC array) was copied by every
    # kernel launch that read it (3 copies per 640x480 view, ~8 ms)
    image = image.to(device=depth.device, dtype=dtype).contiguous()
    K = K.to(device=depth.device, dtype=dtype)
    if image.shape[0] != b or image.shape[-2:] != (h, w):
        raise ValueError(f"image {tuple(image.shape)} does not match depth {tuple(depth.shape)}")
    if K.shape != (b, 3, 3):
        raise ValueError(f"K must be ({b},3,3), got {tuple(K.shape)}")
    estimate = normal is None
    depth, normal, conf_d, conf_n = _clean(
        depth,
        None if normal is None else normal.to(dtype),
        conf_depth.to(dtype),
        None if conf_normal is None else conf_normal.to(dtype),
        fused=backend == "numba",
    )
    kw = level_options(opt, backend)

    # level 0 is the input resolution. Estimated normals are fitted on every level, where pooled
    # sparse points are dense enough to fit planes; they (and the level's affinity) depend on the
    # level's depth and confidence only, so they are made when the level is solved: the pyramid
    # then holds depth, confidence and image per level, and one level's affinity exists at a time.
    fused = backend == "numba"
    down: Any
    release: Any = lambda: None  # noqa: E731
    if fused:
        from idnrefine.solver import fast

        down = fast.downsample_numba
        if h * w >= TRIM_PIXELS:
            release = fast.release_free_memory
    else:
        down = downsample
    release()  # _clean's temporaries: freed, not yet returned
    pyramid: list[tuple | None] = []
    d, n, cd, cn, img, k = depth, normal, conf_d, conf_n, image, K
    del depth, normal, conf_d, conf_n
    while True:
        pyramid.append((d, n, cd, cn, img, k))
        hh, ww = d.shape[-2:]
        if levels is not None:
            more = len(pyramid) < max(1, int(levels)) and max(hh, ww) > 1
        else:
            # "measured" is relative to the best confidence, so that poorly trusted input
            # (e.g. 95 % noise at confidence 0.05) is pooled until the trusted part is dense
            strong = (cd > 0) & (cd >= 0.5 * cd.amax(dim=(1, 2, 3), keepdim=True))
            more = want_coarser(strong, reach * max(int(o) for o in offsets))
            del strong
        if not more:
            break
        if estimate and fused:
            d, n, cd, cn, img, k = down(d, None, cd, None, img, k)
        elif estimate:  # the torch pooling wants normals: any, the level fits its own
            d, _, cd, _, img, k = down(d, default_normal(d), cd, cd, img, k)
        else:
            d, n, cd, cn, img, k = down(d, n, cd, cn, img, k)
    n_levels = len(pyramid)

    prior: tuple | None = None
    for lvl in reversed(range(n_levels)):
        level = pyramid[lvl]
        assert level is not None
        d, n, cd, cn, img, k = level
        pyramid[lvl] = level = None  # the level's maps are the state below: no second reference
        release()  # before this level's affinity and normals: the previous level's freed maps
        aff = None
        if estimate:
            n, cn, aff = _initial_normals(d, cd, img, k, offsets, sigma_spatial, sigma_color, backend)
        assert n is not None and cn is not None  # estimated above, or given (then _clean set conf_n)
        if prior is not None:
            d, n, cd, cn = take_prior(d, n, cd, cn, img, k, prior, sigma_color, prior_weight, backend, inplace=fused)
            prior = None
        its = level_iterations(opt, lvl, n_levels)
        d, n, cd, cn = _solve_level(d, n, cd, cn, img, k, iterations=its, affinity=aff, own=fused, **kw)
        del aff
        prior = (d, n, cd, cn, img, k)

    assert prior is not None  # the pyramid has at least one level
    d, n, cd, cn, _, _ = prior
    del prior
    if fused and fast.finish_numba(d, cd, cn):  # the kernels' own buffers, no gradient: in place
        return SolveResult(depth=d, normal=n, confidence=cd, confidence_normal=cn, levels=n_levels)
    filled = d > 0
    return SolveResult(
        depth=torch.where(filled, d, torch.zeros_like(d)),
        normal=n,
        confidence=torch.where(filled, cd, torch.zeros_like(cd)).clamp(0, 1),
        confidence_normal=torch.where(filled, cn, torch.zeros_like(cn)).clamp(0, 1),
        levels=n_levels,
    )


def solve(
    depth: Any,
    normal: Any,
    image: Any,
    K: Any,
    conf_depth: Any,
    conf_normal: Any = None,
    options: SolverOptions | None = None,
    *,
    device: str | torch.device | None = None,
    **overrides: Any,
) -> SolveResult:
    """Refine depth and normals with the confidence-based iterative solver.

    Args:
        depth: ``(B, 1, H, W)`` tensor (or ``(H, W)`` numpy); 0 / non-finite / negative = missing.
        normal: ``(B, 3, H, W)`` (or ``(H, W, 3)``) unit camera-frame normals facing the camera, or
            None to estimate them from the depth by local plane fitting.
        image: ``(B, 3, H, W)`` (or ``(H, W, 3)``) RGB in [0, 255]: the guide of the affinity.
        K: ``(B, 3, 3)`` (or ``(3, 3)``) pinhole intrinsics.
        conf_depth: ``(B, 1, H, W)`` (or ``(H, W)``) depth confidence in [0, 1].
        conf_normal: normal confidence like ``conf_depth``; None: the depth confidence where a
            normal is given, or the plane-fit support where normals are estimated.
        options: :class:`~idnrefine.options.SolverOptions` (iterations, offsets, alpha, sigmas,
            levels, anchor, decay, prior_weight, reach, backend; their meaning and defaults are
            documented there once).
        **overrides: any of those options by name, applied on top of ``options``
            (``solve(..., iterations=3, levels=1)``).
        device: for numpy input, the torch device to compute on (default CPU).
    Returns:
        :class:`SolveResult`; numpy arrays ``(H, W)``, ``(H, W, 3)`` for numpy input.
    """
    opt = with_overrides(options, SolverOptions, overrides)
    if isinstance(depth, torch.Tensor):
        return solve_torch(depth, normal, image, K, conf_depth, conf_normal, opt)
    res = solve_torch(*batch_of_one(depth, normal, image, K, conf_depth, conf_normal, device or "cpu"), opt)
    return numpy_result(res)


def batch_of_one(
    depth, normal, image, K, conf_depth, conf_normal, device
) -> tuple[Tensor, Tensor | None, Tensor, Tensor, Tensor, Tensor | None]:
    """numpy inputs of :func:`solve` as torch batches of one, float64 if ``depth`` is, else float32."""
    dev = torch.device(device)
    dtype = torch.float64 if np.asarray(depth).dtype == np.float64 else torch.float32
    return (
        map_tensor(depth, dev, dtype),
        None if normal is None else map_tensor(normal, dev, dtype),
        map_tensor(image, dev, dtype),
        matrix_tensor(K, dev, dtype),
        map_tensor(conf_depth, dev, dtype),
        None if conf_normal is None else map_tensor(conf_normal, dev, dtype),
    )


def numpy_result(res: SolveResult) -> SolveResult:
    """Batch item 0 of a torch :class:`SolveResult` as numpy ``(H, W)`` / ``(H, W, 3)`` arrays."""
    return SolveResult(
        depth=res.depth[0, 0].cpu().numpy(),
        normal=res.normal[0].permute(1, 2, 0).cpu().numpy(),
        confidence=res.confidence[0, 0].cpu().numpy(),
        confidence_normal=res.confidence_normal[0, 0].cpu().numpy(),
        levels=res.levels,
    )
