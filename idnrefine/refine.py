"""One view's refinement, pure computation: hybrid confidence, then the depth-normal solver.

The per-view runner (``idnrefine.pipeline``) reads views, calls :func:`refine_view` and writes the
result; the Python API calls it directly on :class:`~idnrefine.records.View` records.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from functools import partial
from typing import Any

import cv2
import numpy as np
import torch

from idnrefine import geometry
from idnrefine.confidence.hybrid import view_confidence
from idnrefine.confidence.normal_filter import filter_normals
from idnrefine.confidence.points import REFERENCE_SHRINK, join_points, points_agreement
from idnrefine.confidence.spread import spread_confidence
from idnrefine.confidence.texture import texture_confidence
from idnrefine.errors import IdnError
from idnrefine.options import COLMAP_CONSISTENCY, RUN_SOLVER, ConsistencyOptions, SolverOptions
from idnrefine.records import RefineResult, View
from idnrefine.resample import downscale_view
from idnrefine.tensors import map_tensor, matrix_tensor, resolve_device


def fill_nearest(depth: np.ndarray, normal: np.ndarray, conf: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Last resort for pixels the solver left empty: the nearest filled pixel's values, confidence 0."""
    hole = ~(np.isfinite(depth) & (depth > 0))
    if not hole.any() or hole.all():
        return depth, normal, conf
    _, labels = cv2.distanceTransformWithLabels(hole.astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    src = np.nonzero(~hole.ravel())[0]
    # labels index the zero pixels of the input in raster order
    lab_of = np.zeros(labels.max() + 1, dtype=np.int64)
    lab_of[labels.ravel()[src]] = src
    nearest = lab_of[labels.ravel()]
    d = depth.ravel().copy()
    n = normal.reshape(-1, 3).copy()
    c = conf.ravel().copy()
    h = hole.ravel()
    d[h], n[h], c[h] = d[nearest[h]], n[nearest[h]], 0.0
    return d.reshape(depth.shape), n.reshape(normal.shape), c.reshape(conf.shape)


def _confidence(
    view: View, sources: Sequence[View], opt: ConsistencyOptions, dev: torch.device, geometric: bool | None
) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor, float | None]:
    """Hybrid depth / normal confidence, the depth it applies to (cut pixels dropped), the tolerance."""
    judged = view if opt.judge_normals else dataclasses.replace(view, normal=None)
    srcs = sources if opt.judge_normals else [dataclasses.replace(s, normal=None) for s in sources]
    conf = view_confidence(
        judged,
        srcs,
        device=dev,
        tau=opt.tau,
        rule=opt.rule,
        k=opt.k,
        unobserved=opt.unobserved,
        geometric=geometric,
        adaptive_tau=opt.adaptive_tau,
    )
    d = map_tensor(view.depth, dev)
    d = torch.where(geometry.valid_depth(d), d, torch.zeros_like(d))
    c_d, c_n = conf.depth, conf.normal
    if opt.min_confidence > 0:
        # a low confidence still lets consistent outliers spread: drop them (MVS_CONSISTENCY's note)
        c_d = torch.where(c_d >= opt.min_confidence, c_d, torch.zeros_like(c_d))
        d = torch.where(c_d > 0, d, torch.zeros_like(d))
    if opt.texture_sigma > 0 and view.image is not None and view.meta.get("input") != "sparse":
        # after the cut, which judges the input's own evidence: depth from a texture-less patch
        # then weighs less in the solve than depth matched on texture (confidence.texture); SfM
        # points are triangulated features, not a dense matcher's output, and keep theirs
        tex = map_tensor(texture_confidence(view.image, opt.texture_window, opt.texture_sigma), dev).to(c_d)
        c_d = c_d * tex
        c_n = None if c_n is None else c_n * tex
    if not opt.judge_normals:
        c_n = None if view.normal is None else c_d.clone()
    return c_d, c_n, d, conf.tau


def _check_with_points(
    view: View,
    points: tuple[np.ndarray, np.ndarray],
    d: torch.Tensor,
    c_d: torch.Tensor,
    c_n: torch.Tensor | None,
    tau: float,
    solve: Callable[..., Any],
    sopt: SolverOptions,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, int, float]:
    """The input checked against the view's SfM points and joined by them (confidence.points).

    Returns ``d, c_d, c_n``, the number of points and the share of the input's trusted pixels
    the points contradicted; the input unchanged where the view has no points."""
    dev = d.device
    pd, pc = map_tensor(points[0], dev), map_tensor(points[1], dev)
    n_points = int((pd > 0).sum())
    if n_points == 0:
        return d, c_d, c_n, 0, 0.0
    # the points alone, densified at a quarter of the size: an independent coarse depth of the view
    small = downscale_view(
        dataclasses.replace(view, depth=points[0], confidence=points[1], normal=None),
        max(1, max(view.height, view.width) // REFERENCE_SHRINK),
    )
    ref_small = solve(
        map_tensor(small.depth, dev),
        None,
        map_tensor(small.image, dev),
        matrix_tensor(small.K, dev),
        map_tensor(small.confidence, dev),
        None,
        sopt,
    ).depth
    ref_np = ref_small[0, 0].float().cpu().numpy()
    ref = map_tensor(cv2.resize(ref_np, (view.width, view.height), interpolation=cv2.INTER_NEAREST), dev)
    keep = points_agreement(d, ref.to(d), tau)
    had = (d > 0) & (c_d > 0)
    rejected = float(((keep == 0) & had).sum()) / max(1, int(had.sum()))
    c_d = c_d * keep
    c_n = None if c_n is None else c_n * keep
    d, c_d = join_points(d, c_d, pd.to(d), pc.to(c_d))
    return d, c_d, c_n, n_points, rejected


def refine_view(
    view: View,
    sources: Sequence[View],
    *,
    consistency: ConsistencyOptions | None = None,
    solver: SolverOptions | None = None,
    device: str | torch.device = "cpu",
    geometric: bool | None = None,
    max_memory_bytes: int | None = None,
    points: tuple[np.ndarray, np.ndarray] | None = None,
) -> RefineResult:
    """Hybrid confidence against ``sources``, then the depth-normal solver; the output confidence
    is the solver's times the refined depth's spread factor (``confidence.spread``).

    Args:
        view: target with ``depth`` (``normal``, ``confidence`` optional), ``image``, ``K``, pose.
        sources: views with depth (any resolution) that the target's depth is checked against.
        consistency: :class:`~idnrefine.options.ConsistencyOptions` (default
            :data:`~idnrefine.options.COLMAP_CONSISTENCY`).
        solver: :class:`~idnrefine.options.SolverOptions` (default :data:`~idnrefine.options.RUN_SOLVER`).
        device: torch device (``auto`` resolves like the CLI).
        geometric: use the geometric term; default: yes unless ``view.meta["input"] == "sparse"``
            (:func:`idnrefine.confidence.view_confidence`).
        max_memory_bytes: on CPU, solve in tiles within this many bytes
            (:func:`idnrefine.solver.tiling.solve_tiled`; views that fit are solved whole).
        points: the view's SfM points as ``(depth, confidence)`` maps at its resolution
            (:func:`idnrefine.io.colmap.sparse_depth`), or None. With ``consistency.points_tau > 0``
            and dense input, the input is checked against the points densified by the solver and
            the points join it (:mod:`idnrefine.confidence.points`).
    Returns:
        :class:`~idnrefine.records.RefineResult` at the view's resolution.
    """
    from idnrefine.solver import solve  # the solver is heavy to import; only refining needs it

    opt = consistency or COLMAP_CONSISTENCY
    sopt = solver or RUN_SOLVER
    dev = resolve_device(device)
    if max_memory_bytes is not None and dev.type == "cpu":
        from idnrefine.solver.tiling import solve_tiled

        solve = partial(solve_tiled, max_memory_bytes=max_memory_bytes)
    t0 = time.perf_counter()
    if view.depth is None:
        raise IdnError(f"view {view.name} has no input depth")
    c_d, c_n, d, tau = _confidence(view, sources, opt, dev, geometric)
    n_points, points_rejected = 0, 0.0
    if points is not None and opt.points_tau > 0 and view.meta.get("input") != "sparse":
        checked = _check_with_points(view, points, d, c_d, c_n, opt.points_tau, solve, sopt)
        d, c_d, c_n, n_points, points_rejected = checked
    n = None if view.normal is None else map_tensor(view.normal, dev)
    img = map_tensor(view.image, dev)
    K = matrix_tensor(view.K, dev)
    t1 = time.perf_counter()
    res = solve(d, n, img, K, c_d, c_n, sopt)
    if dev.type == "cuda":
        torch.cuda.synchronize()
    t2 = time.perf_counter()
    depth = res.depth[0, 0].float().cpu().numpy()
    # the solver's slopes cannot express facing normals with n_z > 0 (module doc of face_camera)
    normal = geometry.face_camera(res.normal, K.to(res.normal.dtype))[0].permute(1, 2, 0).float().cpu().numpy()
    conf_d = res.confidence[0, 0].float().cpu().numpy()
    conf_n = res.confidence_normal[0, 0].float().cpu().numpy()
    filled_by_solver = float(np.mean(np.isfinite(depth) & (depth > 0)))
    valid_in = np.isfinite(view.depth) & (view.depth > 0)
    kept_input = filled_by_solver == 0.0 and bool(valid_in.any())
    if kept_input:
        # every pixel fell under the hybrid confidence's cut (min_confidence), so the solver had
        # no depth to start from: keep the input as it is, trusted nowhere (confidence 0), rather
        # than write an empty map (measured: a PatchMatch view of hololens-000 whose sources
        # contradicted all of it came out 0 % complete)
        depth = np.where(valid_in, view.depth, 0.0).astype(np.float32)
        if view.normal is not None:
            normal = np.where(valid_in[..., None], view.normal, normal).astype(np.float32)
        conf_d = np.zeros_like(conf_d)
        conf_n = np.zeros_like(conf_n)
    depth, normal, conf_d = fill_nearest(depth, normal, conf_d)
    if opt.spread_tau > 0:  # errors gather where the output's depth changes (confidence.spread)
        conf_d = conf_d * spread_confidence(depth, opt.spread_window, opt.spread_tau)
    if opt.normal_window > 0:  # the solver's untrusted normals are pixel noise (confidence.normal_filter)
        normal = filter_normals(normal, view.image, view.K, conf_n, conf_d, opt.normal_window, opt.normal_eps)
    c_in = c_d[0, 0].cpu().numpy()
    stats = {
        "height": view.height,
        "width": view.width,
        "coverage_before": float(valid_in.mean()),
        "coverage_after": float(np.mean(np.isfinite(depth) & (depth > 0))),
        "coverage_solver": filled_by_solver,
        "kept_input": kept_input,
        "input_confidence_mean": float(c_in[valid_in].mean()) if valid_in.any() else 0.0,
        "rejected": float(np.mean(c_in[valid_in] < 0.1)) if valid_in.any() else 0.0,
        "mean_confidence": float(conf_d.mean()),
        "sources": [s.name for s in sources],
        "points": n_points,
        "points_rejected": points_rejected,
        "seconds_confidence": round(t1 - t0, 4),
        "seconds_solve": round(t2 - t1, 4),
        "seconds": round(time.perf_counter() - t0, 4),
    }
    return RefineResult(
        view.name,
        depth.astype(np.float32),
        normal.astype(np.float32),
        conf_d.astype(np.float32),
        conf_n.astype(np.float32),
        c_in.astype(np.float32),
        stats,
    )
