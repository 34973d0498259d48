"""Per-view work shared by the CLI, the Python API and the distributed runner.

``refine_view`` is pure computation (hybrid confidence -> solver); ``run_colmap`` reads a COLMAP
workspace, picks source views, refines each target view and writes maps, previews and
``summary.json`` through :class:`~idnrefine.io.workspace.OutputWorkspace`. Nothing here prints:
long work reports through ``progress(stage, done, total)``.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np
import torch

from idnrefine import geometry
from idnrefine.confidence.geometric import DEFAULT_TAU
from idnrefine.confidence.hybrid import view_confidence
from idnrefine.confidence.views import select_source_views
from idnrefine.errors import IdnError
from idnrefine.io.view import Scene, View
from idnrefine.tensors import map_tensor, matrix_tensor

Progress = Callable[[str, int, int], None]

#: solver settings of the pipeline, measured on the demo scene (``tests/test_cli_demo.py``):
#: ``anchor="initial"`` (the paper's energy): the "current" anchor lets noisy normals drag grazing
#: surfaces away step by step (Abs Rel on well-measured pixels 0.0032 -> 0.0083; "initial": 0.0024).
#: (``reach=1``, one more pyramid level for big holes, was measured here first and is now the
#: solver's own default: with 2 the 40 px hole on the demo's white wall filled with wrong planes.)
SOLVER_DEFAULTS: dict = {"anchor": "initial"}


@dataclass
class RefineResult:
    """The refined maps of one view (numpy, the view's resolution) and what happened.

    Attributes:
        name: the view's name.
        depth: ``(H, W)`` float32, complete (0 only where nothing could be filled).
        normal: ``(H, W, 3)`` float32 unit camera-frame normals.
        confidence: ``(H, W)`` float32 depth confidence of the result.
        confidence_normal: ``(H, W)`` float32 normal confidence of the result.
        input_confidence: ``(H, W)`` float32 hybrid confidence given to the solver.
        stats: coverage before / after, mean confidences, share of input rejected, seconds.
    """

    name: str
    depth: np.ndarray
    normal: np.ndarray
    confidence: np.ndarray
    confidence_normal: np.ndarray
    input_confidence: np.ndarray
    stats: dict = field(default_factory=dict)


def resolve_device(device: str = "auto") -> torch.device:
    """``auto`` -> CUDA when torch sees a GPU, else CPU; ``cuda`` without a GPU is a user error."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda":
        if not torch.cuda.is_available():
            raise IdnError("--device cuda: torch sees no CUDA device; use --device cpu or auto")
        return torch.device("cuda")
    if device == "cpu":
        return torch.device("cpu")
    raise IdnError(f"unknown device {device!r} (expected auto, cpu or cuda)")


def _fill_nearest(depth: np.ndarray, normal: np.ndarray, conf: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Last resort for pixels the solver left empty: the nearest filled pixel's values, confidence 0."""
    hole = ~(np.isfinite(depth) & (depth > 0))
    if not hole.any() or hole.all():
        return depth, normal, conf
    _, labels = cv2.distanceTransformWithLabels(hole.astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    src = np.nonzero(~hole.ravel())[0]
    # labels index the zero pixels of the input in raster order
    lab_of = np.zeros(labels.max() + 1, dtype=np.int64)
    zero_labels = labels.ravel()[src]
    lab_of[zero_labels] = src
    nearest = lab_of[labels.ravel()]
    d = depth.ravel().copy()
    n = normal.reshape(-1, 3).copy()
    c = conf.ravel().copy()
    h = hole.ravel()
    d[h], n[h], c[h] = d[nearest[h]], n[nearest[h]], 0.0
    return d.reshape(depth.shape), n.reshape(normal.shape), c.reshape(conf.shape)


def refine_view(view: View, sources: Sequence[View], *, device: str | torch.device = "cpu", iterations: int = 10,
                tau: float = DEFAULT_TAU, rule: str = "kth", k: int = 2, unobserved: float = 1.0,
                geometric: bool | None = None, solver_kwargs: dict | None = None,
                max_memory_bytes: int | None = None) -> RefineResult:
    """Hybrid confidence against ``sources``, then the depth-normal solver.

    Args:
        view: target with ``depth`` (``normal``, ``confidence`` optional), ``image``, ``K``, pose.
        sources: source views with depth (same or different resolution).
        device: torch device.
        iterations: solver iterations per pyramid level.
        tau, rule, k, unobserved, geometric: see :func:`idnrefine.confidence.view_confidence`.
        solver_kwargs: extra keyword arguments of :func:`idnrefine.solver.solve`.
        max_memory_bytes: on CPU, solve in tiles within this many bytes
            (:func:`idnrefine.solver.tiling.solve_tiled`; views that fit are solved whole).
    Returns:
        :class:`RefineResult` at the view's resolution.
    """
    from idnrefine.solver import solve  # the solver is heavy to import; only refine needs it

    if max_memory_bytes is not None and torch.device(device).type == "cpu":
        from functools import partial

        from idnrefine.solver.tiling import solve_tiled

        solve = partial(solve_tiled, max_memory_bytes=max_memory_bytes)  # noqa: F811

    t0 = time.perf_counter()
    dev = torch.device(device) if not isinstance(device, torch.device) else device
    if view.depth is None:
        raise IdnError(f"view {view.name} has no input depth")
    conf = view_confidence(view, sources, device=dev, tau=tau, rule=rule, k=k, unobserved=unobserved,
                           geometric=geometric)
    d = map_tensor(view.depth, dev)
    d = torch.where(geometry.valid_depth(d), d, torch.zeros_like(d))
    n = None if view.normal is None else map_tensor(view.normal, dev)
    img = map_tensor(view.image, dev)
    K = matrix_tensor(view.K, dev)
    t1 = time.perf_counter()
    kwargs = {**SOLVER_DEFAULTS, **(solver_kwargs or {})}
    res = solve(d, n, img, K, conf.depth, conf.normal, iterations=iterations, **kwargs)
    if dev.type == "cuda":
        torch.cuda.synchronize()
    t2 = time.perf_counter()
    depth = res.depth[0, 0].float().cpu().numpy()
    # the solver's slopes cannot express facing normals with n_z > 0 (module doc of face_camera)
    normal = geometry.face_camera(res.normal, K.to(res.normal.dtype))[0].permute(1, 2, 0).float().cpu().numpy()
    c_d = res.confidence[0, 0].float().cpu().numpy()
    c_n = res.confidence_normal[0, 0].float().cpu().numpy()
    filled_by_solver = float(np.mean(np.isfinite(depth) & (depth > 0)))
    depth, normal, c_d = _fill_nearest(depth, normal, c_d)
    valid_in = np.isfinite(view.depth) & (view.depth > 0)
    c_in = conf.depth[0, 0].cpu().numpy()
    stats = {
        "height": view.height, "width": view.width,
        "coverage_before": float(valid_in.mean()),
        "coverage_after": float(np.mean(np.isfinite(depth) & (depth > 0))),
        "coverage_solver": filled_by_solver,
        "input_confidence_mean": float(c_in[valid_in].mean()) if valid_in.any() else 0.0,
        "rejected": float(np.mean(c_in[valid_in] < 0.1)) if valid_in.any() else 0.0,
        "mean_confidence": float(c_d.mean()),
        "sources": [s.name for s in sources],
        "seconds_confidence": round(t1 - t0, 4),
        "seconds_solve": round(t2 - t1, 4),
        "seconds": round(time.perf_counter() - t0, 4),
    }
    return RefineResult(view.name, depth.astype(np.float32), normal.astype(np.float32), c_d.astype(np.float32),
                        c_n.astype(np.float32), c_in.astype(np.float32), stats)


# ------------------------------------------------------------------------------- resampling

def _scaled_K(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    return geometry.scale_intrinsics(torch.as_tensor(K, dtype=torch.float64), sx, sy).numpy()


def downscale_view(view: View, max_image_size: int) -> View:
    """The view with its long side at most ``max_image_size``; maps resampled valid-aware.

    The image is area-averaged. Depth, normal and confidence are *not* interpolated (that would
    blend surfaces across edges and turn holes into fake depths): every valid input pixel is sent
    to the low-resolution pixel that contains its centre, and where several meet the most
    confident one wins. Sparse maps keep all their points (unless two share a pixel).
    """
    h, w = view.height, view.width
    s = max_image_size / max(h, w)
    if s >= 1.0:
        return view
    h2, w2 = max(1, int(round(h * s))), max(1, int(round(w * s)))
    sx, sy = w2 / w, h2 / h
    out = replace(view, image=cv2.resize(view.image, (w2, h2), interpolation=cv2.INTER_AREA),
                  K=_scaled_K(view.K, sx, sy), meta=dict(view.meta, scale=(sx, sy)))
    if view.depth is None:
        return out
    valid = np.isfinite(view.depth) & (view.depth > 0)
    vv, uu = np.nonzero(valid)
    u2 = np.clip(np.round((uu + 0.5) * sx - 0.5).astype(np.int64), 0, w2 - 1)
    v2 = np.clip(np.round((vv + 0.5) * sy - 0.5).astype(np.int64), 0, h2 - 1)
    target = v2 * w2 + u2
    c = view.confidence[vv, uu] if view.confidence is not None else np.ones(len(vv), np.float32)
    # distance of the input pixel from the low-resolution pixel's centre: breaks confidence ties
    dist = np.hypot((u2 + 0.5) / sx - 0.5 - uu, (v2 + 0.5) / sy - 0.5 - vv)
    order = np.lexsort((dist, -c, target))  # by target pixel, most confident first, then nearest
    first = order[np.r_[True, target[order][1:] != target[order][:-1]]] if len(order) else order
    depth = np.zeros(h2 * w2, np.float32)
    depth[target[first]] = view.depth[vv[first], uu[first]]
    out.depth = depth.reshape(h2, w2)
    if view.confidence is not None:
        cc = np.zeros(h2 * w2, np.float32)
        cc[target[first]] = c[first]
        out.confidence = cc.reshape(h2, w2)
    if view.normal is not None:
        nn = np.zeros((h2 * w2, 3), np.float32)
        nn[target[first]] = view.normal[vv[first], uu[first]]
        out.normal = nn.reshape(h2, w2, 3)
    return out


def upscale_result(res: RefineResult, small: View, full: View) -> RefineResult:
    """Bring a result computed on ``small`` back to ``full``'s resolution.

    Each full-resolution pixel takes the plane (depth + normal) of the low-resolution pixel that
    contains it and intersects its own ray with it, so slanted surfaces stay smooth instead of
    turning into steps; where that plane is seen edge-on the pixel takes the plain depth.
    Normals and confidences are nearest (normals stay unit).
    """
    H, W = full.height, full.width
    h, w = res.depth.shape
    if (h, w) == (H, W):
        return res
    sx, sy = w / W, h / H
    U, V = np.meshgrid(np.arange(W), np.arange(H))
    uc = np.clip(np.round((U + 0.5) * sx - 0.5).astype(np.int64), 0, w - 1)
    vc = np.clip(np.round((V + 0.5) * sy - 0.5).astype(np.int64), 0, h - 1)
    d_j = res.depth[vc, uc].astype(np.float64)
    n_j = res.normal[vc, uc].astype(np.float64)
    r_j = np.einsum("ij,hwj->hwi", np.linalg.inv(small.K), np.stack([uc, vc, np.ones_like(uc)], -1).astype(np.float64))
    r_i = np.einsum("ij,hwj->hwi", np.linalg.inv(full.K), np.stack([U, V, np.ones_like(U)], -1).astype(np.float64))
    num = d_j * (n_j * r_j).sum(-1)
    den = (n_j * r_i).sum(-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        d_i = num / den
    ok = (den < -1e-3) & np.isfinite(d_i) & (d_i > 0.5 * d_j) & (d_i < 2.0 * d_j)
    depth = np.where(ok, d_i, d_j).astype(np.float32)
    depth = np.where(d_j > 0, depth, 0).astype(np.float32)
    normal = n_j.astype(np.float32)
    norm = np.linalg.norm(normal, axis=-1, keepdims=True)
    normal = np.where(norm > 1e-6, normal / np.maximum(norm, 1e-6), normal).astype(np.float32)
    return replace(res, depth=depth, normal=normal, confidence=res.confidence[vc, uc],
                   confidence_normal=res.confidence_normal[vc, uc], input_confidence=res.input_confidence[vc, uc])


# -------------------------------------------------------------------------------- run_colmap

#: 16-bit PNG depth copies must hold the deepest refined depth: we allow 10x the input's 99th
#: percentile (anything deeper is fill far beyond the scene; it is clamped with confidence 0)
PNG_HEADROOM = 10.0


def png_depth_scale(scene: Scene, out: Path, overwrite: bool) -> float:
    """Depth scale of the workspace's PNG copies: the existing one on resume, else from the data.

    COLMAP scenes have arbitrary units (sacre-coeur's sparse depths reach ~90), so a fixed 1000
    (millimetres) overflows 16 bits. We take the largest of 1000, 500, 200, 100, 50, ... for which
    ``PNG_HEADROOM`` x the 99th percentile of the input depth fits.
    """
    note = out / "maps" / "format.json"
    if note.is_file() and not overwrite:
        try:
            return float(json.loads(note.read_text())["depth_scale"])
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            pass
    vals = [v.depth[np.isfinite(v.depth) & (v.depth > 0)] for v in scene.views if v.depth is not None]
    vals = [x for x in vals if x.size]
    if not vals:
        return 1000.0
    top = PNG_HEADROOM * float(np.percentile(np.concatenate(vals), 99))
    limit = 65535.0 / max(top, 1e-9)
    for e in range(3, -9, -1):
        for m in (1.0, 0.5, 0.2):
            if m * 10.0 ** e <= limit:
                return m * 10.0 ** e
    return 1e-9


def _clamp_depth(depth: np.ndarray, conf: np.ndarray, depth_scale: float) -> tuple[np.ndarray, np.ndarray, int]:
    top = 65535.0 / depth_scale * 0.999
    far = depth > top
    n = int(far.sum())
    if n:
        depth = np.where(far, top, depth).astype(np.float32)
        conf = np.where(far, 0.0, conf).astype(np.float32)
    return depth, conf, n

def _summarise(per_view: dict[str, dict]) -> dict:
    rows = list(per_view.values())
    if not rows:
        return {}
    def mean(key: str) -> float:
        vals = [r[key] for r in rows if key in r and r[key] is not None and math.isfinite(r[key])]
        return float(np.mean(vals)) if vals else float("nan")
    return {"coverage_before": mean("coverage_before"), "coverage_after": mean("coverage_after"),
            "mean_confidence": mean("mean_confidence"), "seconds_per_view": mean("seconds"),
            "rejected": mean("rejected")}


@dataclass(frozen=True)
class ViewJob:
    """Everything one view's refinement needs, picklable and small: workers read their own inputs.

    Attributes:
        workspace: the COLMAP workspace; out: the output workspace (already initialised).
        name: the target view; sources: its source views (for the geometric confidence).
        input: ``dense`` or ``sparse`` (resolved by the caller, so that every worker reads alike).
        depth_scale: depth scale of the PNG copies.
        options: ``device, iterations, max_image_size, tau, rule, k, formats, overwrite,
            solver_kwargs, max_memory_bytes`` (see :func:`run_colmap`).
    """

    workspace: str
    out: str
    name: str
    sources: tuple[str, ...]
    input: str
    depth_scale: float
    options: dict = field(default_factory=dict)


def process_view(job: ViewJob, scene: Scene | None = None) -> dict:
    """Refine one view and write its maps (atomically, the preview last); return its stats.

    The one per-view function of the CLI, the Python API and the parallel / distributed runners
    (:mod:`idnrefine.parallel`). Without ``scene`` it reads the target and its sources from
    ``job.workspace`` itself (only those views), so nothing large travels with the job.
    """
    stats, write = compute_view(job, scene)
    write()
    return stats


def compute_view(job: ViewJob, scene: Scene | None = None) -> tuple[dict, Callable[[], None]]:
    """:func:`process_view` without the writing: its stats and a callable that writes the view.

    The serial runner writes one view in a background thread while it refines the next (the
    PNG encoders release the GIL); the callable holds the full-size maps until it has run.
    """
    from idnrefine.io.workspace import OutputWorkspace

    o = job.options
    if scene is None:
        from idnrefine.io.colmap import read_colmap

        scene = read_colmap(job.workspace, input=job.input, images=[job.name, *job.sources])
    max_size = o.get("max_image_size")

    def scaled(name: str) -> View:
        v = scene.view(name)
        return downscale_view(v, max_size) if max_size else v

    full = scene.view(job.name)
    target = scaled(job.name)
    res = refine_view(target, [scaled(s) for s in job.sources], device=resolve_device(o.get("device", "auto")),
                      iterations=o.get("iterations", 10), tau=o.get("tau", DEFAULT_TAU), rule=o.get("rule", "kth"),
                      k=o.get("k", 2), solver_kwargs=o.get("solver_kwargs"),
                      max_memory_bytes=o.get("max_memory_bytes"))
    up = upscale_result(res, target, full)
    stats = dict(res.stats)
    valid_in = np.isfinite(full.depth) & (full.depth > 0)
    stats.update(coverage_before=float(valid_in.mean()),
                 coverage_after=float(np.mean(np.isfinite(up.depth) & (up.depth > 0))),
                 mean_confidence=float(up.confidence.mean()),
                 processed_size=[target.width, target.height], height=full.height, width=full.width)
    depth, confidence, clamped = _clamp_depth(up.depth, up.confidence, job.depth_scale)
    stats["clamped"] = clamped

    def write() -> None:
        ow = OutputWorkspace(job.out, overwrite=bool(o.get("overwrite", False)), depth_scale=job.depth_scale)
        ow.write_view(job.name, depth, up.normal, confidence, formats=tuple(o.get("formats", ("png",))),
                      input_depth=full.depth, image=full.image)

    return stats, write


def run_colmap(workspace: str | Path, out: str | Path, *, input: str = "auto", device: str = "auto",
               iterations: int = 10, max_image_size: int | None = None, images: Sequence[str] | None = None,
               num_source_views: int = 4, formats: Sequence[str] = ("png",), overwrite: bool = False,
               progress: Progress | None = None, tau: float = DEFAULT_TAU, rule: str = "kth", k: int = 2,
               min_angle_deg: float = 1.0, solver_kwargs: dict | None = None, workers: int = 1,
               scheduler: str | None = None, max_memory: int | None = None) -> dict:
    """Refine every (or the selected) registered view of a COLMAP workspace.

    Args:
        workspace: COLMAP workspace (``images/`` + ``sparse/``, optionally ``stereo/``).
        out: output workspace (created; a valid COLMAP dense workspace plus previews).
        input: ``dense``, ``sparse`` or ``auto`` (see ``read_colmap``).
        device: ``auto``, ``cpu`` or ``cuda``.
        iterations: solver iterations per pyramid level.
        max_image_size: process at most this long side (results are written at full size).
        images: target image names (default all); every view still serves as a source.
        num_source_views: source views per target for the geometric confidence.
        formats: map formats to write (``png``, ``npy``, ``exr``; COLMAP ``.bin`` always).
        overwrite: redo views already done (default: resume, skip them).
        progress: ``progress(stage, done, total)``; stages ``read``, ``select``, then per view
            ``refine`` (confidence + solver), ``write`` and ``view`` (done = views finished).
        tau, rule, k, min_angle_deg, solver_kwargs: confidence and solver parameters.
        workers: views refined in parallel by this many processes (``idnrefine.parallel``).
        scheduler: address of a Dask distributed scheduler (``tcp://HOST:PORT``): views run
            there, retried on worker failure. Results are those of the serial run.
        max_memory: bytes per worker for the solver (larger views are solved in tiles, CPU).
    Returns:
        the summary also written to ``OUT/summary.json``.
    """
    from idnrefine.io.colmap import read_colmap
    from idnrefine.io.workspace import OutputWorkspace

    t0 = time.perf_counter()
    ws, out = Path(workspace), Path(out)
    if max_image_size is not None and max_image_size < 16:
        raise IdnError(f"--max-image-size must be at least 16, got {max_image_size}")
    if iterations < 1:
        raise IdnError(f"--iterations must be at least 1, got {iterations}")
    if ws.is_dir() and out.exists() and out.resolve() == ws.resolve():
        raise IdnError("output folder must differ from the input workspace", out)
    dev = resolve_device(device)
    say = progress or (lambda stage, done, total: None)

    say("read", 0, 1)
    scene = read_colmap(ws, input=input)
    say("read", 1, 1)
    names = [v.name for v in scene.views]
    if images:
        unknown = [n for n in images if n not in names]
        if unknown:
            raise IdnError(f"images not registered in the model: {', '.join(unknown)}", ws)
        targets = [n for n in names if n in set(images)]
    else:
        targets = names
    say("select", 0, 1)
    sources = select_source_views(scene, num=num_source_views, min_angle_deg=min_angle_deg, names=targets)
    say("select", 1, 1)

    depth_scale = png_depth_scale(scene, out, overwrite)
    ow = OutputWorkspace(out, overwrite=overwrite, depth_scale=depth_scale)
    ow.init_from_scene(scene)
    previous: dict[str, dict] = {}
    summary_path = out / "summary.json"
    if summary_path.is_file() and not overwrite:
        try:
            previous = json.loads(summary_path.read_text()).get("per_view", {})
        except (json.JSONDecodeError, AttributeError):
            previous = {}

    per_view = dict(previous)
    done_now, skipped = [], []
    n = len(targets)
    if workers < 1:
        raise IdnError(f"--workers must be at least 1, got {workers}")
    # per-view work behind one function (process_view) shared with idnrefine.parallel
    options = dict(device=dev.type, iterations=iterations, max_image_size=max_image_size, tau=tau, rule=rule, k=k,
                   formats=tuple(formats), overwrite=overwrite, solver_kwargs=solver_kwargs,
                   max_memory_bytes=max_memory)
    resolved = scene.meta.get("input") or ("sparse" if input == "auto" else input)
    jobs = []
    for name in targets:
        if not overwrite and ow.is_done(name):
            skipped.append(name)
        else:
            jobs.append(ViewJob(str(ws), str(out), name, tuple(sources.get(name, [])), resolved, depth_scale,
                                options))
    say("view", len(skipped), n)

    def finished(name: str, stats: dict) -> None:
        per_view[name] = stats
        done_now.append(name)
        say("view", len(skipped) + len(done_now), n)

    if scheduler is None and workers == 1:
        from concurrent.futures import ThreadPoolExecutor

        # one view is written in the background while the next is refined; at most one write is in
        # flight (memory stays bounded) and a view counts as finished once its files are written
        def settle(pending) -> None:  # wait for a submitted write, then count its view
            if pending is not None:
                future, name, stats = pending
                future.result()
                finished(name, stats)

        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="idnrefine-write") as writer:
            pending = None
            for job in jobs:
                say("refine", len(skipped) + len(done_now), n)
                stats, write = compute_view(job, scene)
                settle(pending)
                pending = (writer.submit(write), job.name, stats)
            settle(pending)
    elif jobs:
        from idnrefine import parallel

        if scheduler is not None:
            parallel.run_dask(jobs, scheduler, on_done=finished)
        else:
            parallel.run_local(jobs, workers, on_done=finished)
        done_now.sort(key=targets.index)

    summary = {
        "workspace": str(ws), "output": str(out), "input": scene.meta.get("input"),
        "map_type": scene.meta.get("map_type"), "device": str(dev), "iterations": iterations,
        "max_image_size": max_image_size, "num_source_views": num_source_views, "png_depth_scale": depth_scale,
        "confidence": {"tau": tau, "rule": rule, "k": k, "min_angle_deg": min_angle_deg},
        "views": len(targets), "processed": done_now, "skipped": skipped,
        **_summarise({k_: v for k_, v in per_view.items() if k_ in set(targets)}),
        "seconds": round(time.perf_counter() - t0, 3),
        "per_view": per_view,
    }
    ow.write_summary(summary)
    return summary
