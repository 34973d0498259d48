"""``idnrefine mvs``: dense depth, normals and confidence from posed images alone, then the solver.

Per target view:

1. source views by baseline and overlap (:func:`idnrefine.confidence.select_source_views`: shared
   sparse points with a triangulation angle where a COLMAP model has them, else frustum overlap times
   an angle term from the poses);
2. the depth range (:mod:`idnrefine.mvs.depth_range`);
3. the predictor's initial depth, normal and confidence (:mod:`idnrefine.mvs.predictor`);
4. hybrid confidence: the predictor's own confidence times the geometric consistency of the depth
   with the neighbouring *targets'* predicted depths (:func:`idnrefine.confidence.view_confidence`);
5. the solver fed that confidence; the output workspace gets the solved maps, the initial depth as
   ``input_depth`` and a preview.

Step 3 of every target is done (and cached under ``OUT/mvs/initial``) before step 4 of any, because
step 4 needs the neighbours' depths. A rerun resumes: finished views are skipped and cached initial
predictions are reused.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np
import torch

from idnrefine.errors import IdnError
from idnrefine.io.view import Scene, View
from idnrefine.mvs.depth_range import auto_depth_range, range_candidates
from idnrefine.mvs.predictor import Prediction, Predictor, load_predictor
from idnrefine.mvs.views import select_sources
from idnrefine.tensors import map_tensor, matrix_tensor

Progress = Callable[[str, int, int], None]

#: hybrid depth confidence below this is set to 0: the solver then fills such pixels from confident
#: neighbours instead of anchoring to them. Plane-sweep outliers on texture-less surfaces are often
#: consistent across neighbouring views (they drift the same way), so a soft low confidence lets them
#: spread: keeping the rejected pixels at confidence 0.01 instead of 0 gives Abs Rel 0.25 after the
#: solver, against 0.08 (16 tuning frames of hololens-000's first three quarters, docs/mvs.md). The cut
#: itself is flat between 0.3 and 0.5 there (0.2: 0.083, 0.3: 0.081, 0.4: 0.080, 0.5: 0.082): 0.4 sits
#: in the middle of the plateau.
MIN_CONFIDENCE = 0.4

#: geometric factor of a pixel that no consistency view can judge (its point lands outside every
#: neighbour, behind it, or on its holes). For MVS the consistency views are the target's own source
#: views, chosen to overlap it, so "nobody sees this point" is itself evidence against it: a depth far
#: off the surface reprojects out of the neighbours. Measured on the tuning frames: such pixels
#: (3-7 %) have a mean Abs Rel of 1.3-1.8 and were trusted at the neutral 1.0; with 0 the solver's
#: Abs Rel falls 0.121 -> 0.081 (8 tuning frames, the previous predictor, cut 0.7). The confidence
#: layer's neutral default suits COLMAP, where a missing source depth means a filtered hole, not a vote.
UNOBSERVED = 0.0

#: relative depth tolerance of the multi-view consistency for MVS depth. The confidence layer's
#: default (2 %) suits COLMAP depth; plane-sweep depth on real video is good to a few percent
#: (median 3-4 % on hololens-000), so 2 % would distrust correct depth.
MVS_TAU = 0.05

#: how many of a target's source views its depth is checked against (a pixel passes if one agrees).
#: 3 rather than 2: a third view judges pixels the first two cannot see and rescues correct depth
#: that one noisy neighbour contradicts. 16 tuning frames of hololens-000 (3 sources): Abs Rel / δ1
#: after the solver 0.080 / 0.904 -> 0.077 / 0.911; 7 tuning frames whose depth leaves the triangulated
#: range: 0.081 / 0.908 -> 0.081 / 0.914. Requiring 2 of the 3 to agree: 0.084 / 0.894. On the held-back
#: frames it helps 13 of 15 views (0.092 -> 0.089) and hurts one whose depth lies outside the swept
#: range (docs/mvs.md). In a run over a whole sequence the extra views are targets anyway, so it
#: costs a check, not a prediction.
CONSISTENCY_VIEWS = 3


def _noop(stage: str, done: int, total: int) -> None:
    pass


def resize_view(view: View, max_size: int | None) -> View:
    """The view scaled so its longer side is at most ``max_size`` (image INTER_AREA, depth nearest, K scaled)."""
    if not max_size or max(view.height, view.width) <= max_size:
        return view
    s = max_size / max(view.height, view.width)
    w, h = max(1, round(view.width * s)), max(1, round(view.height * s))
    sx, sy = w / view.width, h / view.height
    S = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])
    rs = lambda a: None if a is None else cv2.resize(a, (w, h), interpolation=cv2.INTER_NEAREST)  # noqa: E731
    return dataclasses.replace(view, image=cv2.resize(view.image, (w, h), interpolation=cv2.INTER_AREA),
                               K=S @ view.K, depth=rs(view.depth), normal=rs(view.normal),
                               confidence=rs(view.confidence), gt_depth=rs(view.gt_depth))


def view_tensors(target: View, sources: Sequence[View], device="cpu") -> tuple[torch.Tensor, ...]:
    """Batched tensors of a target and its sources (sources resized to the target's size).

    Returns:
        ``image (1,3,H,W)``, ``sources (1,S,3,H,W)``, ``K (1,3,3)``, ``K_src (1,S,3,3)``,
        ``src_from_tgt (1,S,4,4)``.
    """
    h, w = target.height, target.width
    imgs, Ks, Ts = [], [], []
    for s in sources:
        img, K = s.image, s.K
        if (s.height, s.width) != (h, w):
            sx, sy = w / s.width, h / s.height
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
            K = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]]) @ K
        imgs.append(map_tensor(img, device)[0])
        Ks.append(matrix_tensor(K, device)[0])
        Ts.append(matrix_tensor(s.cam_from_world @ np.linalg.inv(target.cam_from_world), device)[0])
    return (map_tensor(target.image, device), torch.stack(imgs)[None], matrix_tensor(target.K, device),
            torch.stack(Ks)[None], torch.stack(Ts)[None])


def predict_view(target: View, sources: Sequence[View], predictor: Predictor, depth_range: tuple[float, float],
                 *, device="cpu") -> dict[str, np.ndarray]:
    """Initial geometry of one target from its source views.

    Returns:
        numpy ``depth (H,W)``, ``normal (H,W,3)``, ``confidence (H,W)``, ``confidence_normal (H,W)``.
    """
    if not sources:
        raise IdnError(f"view {target.name} has no source view that overlaps it with a baseline")
    img, src, K, Ks, T = view_tensors(target, sources, device)
    with torch.no_grad():
        p: Prediction = predictor(img, src, K, Ks, T, float(depth_range[0]), float(depth_range[1]))
    return {"depth": p.depth[0, 0].cpu().numpy(), "normal": p.normal[0].permute(1, 2, 0).cpu().numpy(),
            "confidence": p.confidence[0, 0].cpu().numpy(),
            "confidence_normal": p.confidence_normal[0, 0].cpu().numpy()}


def refine_prediction(target: View, initial: dict[str, np.ndarray], neighbours: Sequence[View], *,
                      iterations: int = 10, tau: float = MVS_TAU, min_confidence: float = MIN_CONFIDENCE,
                      unobserved: float = UNOBSERVED, device="cpu") -> dict[str, np.ndarray]:
    """Hybrid confidence against the neighbours' predicted depths, then the solver.

    Args:
        target: the view (image, K, pose).
        initial: :func:`predict_view`'s output for it.
        neighbours: other targets carrying their predicted ``depth`` (may be empty: then the
            predictor's confidence alone is used).
        tau: relative depth tolerance of the consistency check (:data:`MVS_TAU`).
        min_confidence: hybrid confidence below this becomes 0 (:data:`MIN_CONFIDENCE`).
        unobserved: geometric factor of pixels no neighbour can judge (:data:`UNOBSERVED`).
    Returns:
        solved ``depth``, ``normal``, ``confidence`` (the solver's), the hybrid ``conf_depth`` it was
        fed and the pipeline's ``stats``.
    """
    from idnrefine.confidence import view_confidence
    from idnrefine.pipeline import refine_view

    v = dataclasses.replace(target, depth=initial["depth"], normal=None, confidence=initial["confidence"],
                            meta={**target.meta, "input": "mvs"})
    # the neighbours' normals are fitted and noisy: judge by depth only
    nb = [dataclasses.replace(n, normal=None) for n in neighbours if n.depth is not None]
    h = view_confidence(v, nb, device=device, tau=tau, rule="kth", k=1, unobserved=unobserved)
    c_d = h.depth[0, 0].cpu().numpy()
    c_d = np.where(c_d >= min_confidence, c_d, 0.0).astype(np.float32)
    # the pipeline's solver step, fed this hybrid confidence as the input's own (no second check)
    fed = dataclasses.replace(v, depth=np.where(c_d > 0, initial["depth"], 0.0).astype(np.float32),
                              normal=initial["normal"], confidence=c_d)
    r = refine_view(fed, [], device=device, iterations=iterations, geometric=False)
    return {"depth": r.depth, "normal": r.normal, "confidence": r.confidence, "conf_depth": c_d,
            "stats": r.stats}


def read_mvs_input(path: str | Path, frames: Sequence[str | int] | None = None, layout: str = "auto") -> Scene:
    """A COLMAP workspace / sparse model or a posed-image folder, as a Scene (all views; ``frames``
    only matter for posed folders, whose readers accept them). ``layout``: ``auto``, ``colmap``,
    or a posed layout of :func:`idnrefine.io.posed.read_posed` to force it."""
    from idnrefine.io.colmap import find_model

    path = Path(path)
    if not path.exists():
        raise IdnError("input not found", path)
    if layout == "auto":
        try:
            find_model(path)
            is_colmap = True
        except IdnError:
            is_colmap = False
    else:
        is_colmap = layout == "colmap"
    if is_colmap:
        from idnrefine.io.colmap import read_colmap
        return read_colmap(path, input="sparse")
    from idnrefine.io.posed import read_posed
    return read_posed(path, layout=layout, frames=frames)


def _with_range_hint(view: View, rng: dict | None) -> View:
    """The view as the source selector should see it: no ground truth, and (for targets) a depth map
    spanning the sweep range, from which the selector takes the frustum depths it samples."""
    if rng is None:
        return dataclasses.replace(view, gt_depth=None, depth=None)
    lo, hi = rng["range"]
    hint = np.geomspace(lo, hi, view.height * view.width).astype(np.float32).reshape(view.height, view.width)
    return dataclasses.replace(view, gt_depth=None, depth=hint)


def _cache_path(out: Path, name: str) -> Path:
    return out / "mvs" / "initial" / f"{Path(name).stem}.npz"


def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    from idnrefine.io.atomic import atomic_path
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)


def _select_targets(scene: Scene, targets: Sequence[str | int] | None, every: int) -> list[View]:
    views = scene.views
    if targets:
        by_name = {v.name: v for v in views}
        by_stem = {Path(v.name).stem: v for v in views}
        out = []
        for t in targets:
            key = str(t)
            v = by_name.get(key) or by_stem.get(key)
            if v is None and key.isdigit() and int(key) < len(views):
                v = views[int(key)]
            if v is None:
                raise IdnError(f"target view {t!r} is not in the input", scene.root)
            out.append(v)
        return out
    return views[::max(1, int(every))]


@dataclasses.dataclass
class ViewPlan:
    """What to compute for a set of targets.

    Attributes:
        ranges: ``{name: {"range": [near, far], "rule": how}}`` for every view to predict.
        sources: ``{name: [source names]}`` for every view to predict (targets and their
            consistency views), in prediction order.
        consistency: ``{target name: [views whose predicted depth it is checked against]}``.
    """

    ranges: dict[str, dict]
    sources: dict[str, list[str]]
    consistency: dict[str, list[str]]


def plan_views(scene: Scene, targets: Sequence[View], *, depth_range: tuple[float, float] | None = None,
               num_source_views: int = 3, consistency_views: int = CONSISTENCY_VIEWS, progress: Progress | None = None) -> ViewPlan:
    """Depth ranges, source views and consistency views for ``targets``.

    The selector judges overlap from a view's depth range, so ranges come first: the user's, or one
    triangulated from the nearest similar-looking views (:func:`range_candidates`, no selection
    needed). A target's first ``consistency_views`` sources also get a prediction, so that the target's
    depth can be checked against theirs.
    """
    from idnrefine.confidence import select_source_views

    progress = progress or _noop
    by_name = {v.name: v for v in scene.views}
    ranges: dict[str, dict] = {}

    def add_ranges(views: Sequence[View]) -> None:
        for i, v in enumerate(views):
            progress("depth range", i, len(views))
            if v.name in ranges:
                continue
            (near, far, typical), rule = auto_depth_range(v, range_candidates(v, scene.views), scene)
            if depth_range is not None:
                # the user's range; the typical depth still comes from the scene where measured
                assumed = rule == "assumed"
                near, far, rule = float(depth_range[0]), float(depth_range[1]), "user"
                typical = float(np.sqrt(near * far)) if assumed else float(np.clip(typical, near, far))
            ranges[v.name] = {"range": [float(near), float(far)], "typical": float(typical), "rule": rule}

    use_points = scene.points is not None and all(v.point_ids is not None for v in scene.views)

    def select(names: list[str]) -> dict[str, list[str]]:
        if use_points:
            # shared sparse points with a triangulation angle: the confidence layer's selector
            hinted = dataclasses.replace(scene, views=[_with_range_hint(v, ranges.get(v.name)) for v in scene.views])
            got = select_source_views(hinted, num=num_source_views, names=names)
        else:
            got = {n: select_sources(by_name[n], scene.views, (ranges[n]["range"][0], ranges[n]["typical"],
                                                                 ranges[n]["range"][1]), num=num_source_views)
                   for n in names}
        for n in names:
            if not got.get(n):
                raise IdnError(f"view {n} has no source view that overlaps it with a baseline", scene.root)
        return got

    add_ranges(targets)
    sources = select([v.name for v in targets])
    consistency = {v.name: sources[v.name][:max(0, consistency_views)] for v in targets}
    extra = sorted({n for names in consistency.values() for n in names} - set(sources))
    if extra:
        add_ranges([by_name[n] for n in extra])
        sources.update(select(extra))
    progress("depth range", len(ranges), len(ranges))
    return ViewPlan(ranges, sources, consistency)


def run_mvs(input: str | Path, out: str | Path, *, predictor: Predictor | None = None,
            weights: str | Path | None = None, num_source_views: int = 3,
            depth_range: tuple[float, float] | None = None, max_image_size: int | None = None,
            device: str = "cpu", iterations: int = 10, consistency_views: int = CONSISTENCY_VIEWS, targets: Sequence[str | int] | None = None,
            every: int = 1, frames: Sequence[str | int] | None = None, layout: str = "auto", overwrite: bool = False,
            formats: Sequence[str] = ("png",), progress: Progress | None = None) -> dict:
    """Dense depth + normals + confidence for posed images, refined by the solver.

    Args:
        input: posed-image folder (any layout of :func:`idnrefine.io.posed.read_posed`) or a COLMAP
            workspace / sparse model.
        out: output workspace (COLMAP-compatible; see :class:`idnrefine.io.workspace.OutputWorkspace`).
        predictor: a ready predictor; else ``weights`` picks one (:func:`load_predictor`).
        num_source_views: source views per target.
        depth_range: ``(near, far)``; None: automatic per view (:mod:`idnrefine.mvs.depth_range`).
        max_image_size: longer image side to work at (None: as given).
        iterations: solver iterations.
        consistency_views: how many of a target's source views also get a depth prediction that the
            target's depth is checked against (multi-view consistency, :data:`CONSISTENCY_VIEWS`; 0
            disables it; at most ``num_source_views``).
        targets: target view names / stems / indices (default: every ``every``-th view).
        frames: restrict which frames of a posed folder are read at all (sources come only from these).
        layout: ``auto`` (detect), ``colmap`` or a posed layout of :func:`idnrefine.io.posed.read_posed`.
        overwrite: start the workspace afresh instead of resuming.
        progress: ``(stage, done, total)`` callback.
    Returns:
        the summary (also written to ``OUT/summary.json``).
    """
    from idnrefine.io.workspace import OutputWorkspace

    progress = progress or _noop
    if depth_range is not None and not (0 < depth_range[0] < depth_range[1]):
        raise IdnError(f"depth range must satisfy 0 < MIN < MAX, got {depth_range[0]} {depth_range[1]}")
    if num_source_views < 1:
        raise IdnError(f"--num-source-views must be at least 1, got {num_source_views}")
    scene = read_mvs_input(input, frames, layout)
    if len(scene.views) < 2:
        raise IdnError("multi-view stereo needs at least two posed images", input)
    scene = dataclasses.replace(scene, views=[resize_view(v, max_image_size) for v in scene.views])
    tgts = _select_targets(scene, targets, every)
    predictor = predictor or load_predictor(weights, device=device)
    out = Path(out)
    ws = OutputWorkspace(out, overwrite=overwrite)
    ws.init_from_scene(dataclasses.replace(scene, views=tgts))

    t_start = time.time()
    todo = [v for v in tgts if not ws.is_done(v.name)]
    plan = plan_views(scene, todo, depth_range=depth_range, num_source_views=num_source_views,
                      consistency_views=consistency_views, progress=progress)
    by_name = {v.name: v for v in scene.views}
    initial: dict[str, dict[str, np.ndarray]] = {}
    seconds_predict: list[float] = []
    need = list(plan.sources)
    for i, name in enumerate(need):
        progress("predict", i, len(need))
        cache = _cache_path(out, name)
        if cache.is_file() and not overwrite:
            with np.load(cache) as z:
                initial[name] = {k: z[k] for k in z.files}
            continue
        t0 = time.time()
        initial[name] = predict_view(by_name[name], [by_name[n] for n in plan.sources[name]], predictor,
                                     plan.ranges[name]["range"], device=device)
        seconds_predict.append(time.time() - t0)
        _save_npz(cache, initial[name])
    progress("predict", len(need), len(need))

    per_view: dict[str, dict] = {}
    seconds_refine: list[float] = []
    for i, v in enumerate(todo):
        progress("refine", i, len(todo))
        t0 = time.time()
        nbs = [dataclasses.replace(by_name[n], depth=initial[n]["depth"]) for n in plan.consistency[v.name]]
        r = refine_prediction(v, initial[v.name], nbs, iterations=iterations, device=device)
        ws.write_view(v.name, r["depth"], r["normal"], r["confidence"], formats=tuple(formats),
                      input_depth=initial[v.name]["depth"], image=v.image)
        seconds_refine.append(time.time() - t0)
        init_d = initial[v.name]["depth"]
        per_view[v.name] = {
            "sources": plan.sources[v.name], "consistency_views": plan.consistency[v.name],
            **plan.ranges[v.name],
            "initial_valid": float((init_d > 0).mean()),
            "mean_confidence": float(r["conf_depth"].mean()),
        }
    progress("refine", len(todo), len(todo))

    summary = {
        "command": "mvs", "input": str(input), "predictor": getattr(predictor, "name", type(predictor).__name__),
        "num_source_views": num_source_views, "depth_range": list(depth_range) if depth_range else "auto",
        "max_image_size": max_image_size, "iterations": iterations, "device": str(device),
        "targets": [v.name for v in tgts], "written": sorted(per_view), "skipped_done": len(tgts) - len(todo),
        "seconds_predict_per_view": float(np.mean(seconds_predict)) if seconds_predict else None,
        "seconds_refine_per_view": float(np.mean(seconds_refine)) if seconds_refine else None,
        "seconds_total": time.time() - t_start, "views": per_view,
    }
    ws.write_summary(json.loads(json.dumps(summary)))
    return summary
