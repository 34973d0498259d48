"""The predictor stage of ``idnrefine mvs``: initial depth, normal and confidence from posed images.

The per-view runner (``idnrefine.pipeline``) calls, for a set of targets:

1. :func:`plan_views`: per view a depth range (:mod:`idnrefine.mvs.depth_range`), its matching
   views (shared sparse points with a triangulation angle where a COLMAP model has them, else
   frustum overlap times an angle term from the poses) and the views its depth is checked against
   (the first of its matching views, which get a prediction too);
2. :func:`predict_view` for every planned view (cached in the output workspace);
3. :func:`prediction_view` to turn a prediction into the :class:`~idnrefine.records.View` that the
   hybrid confidence and the solver refine, with
   :data:`~idnrefine.options.MVS_CONSISTENCY` against the neighbours' predictions.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np
import torch

from idnrefine.errors import IdnError
from idnrefine.mvs.depth_range import auto_depth_range, range_candidates
from idnrefine.mvs.prediction import Prediction, Predictor
from idnrefine.mvs.views import select_sources
from idnrefine.options import MVS_CONSISTENCY, PLAN_SOURCES
from idnrefine.records import Scene, View
from idnrefine.resample import match_size
from idnrefine.tensors import map_tensor, matrix_tensor

Progress = Callable[[str, int, int], None]


def _noop(stage: str, done: int, total: int) -> None:
    pass


def view_tensors(target: View, sources: Sequence[View], device: str | torch.device = "cpu") -> tuple[torch.Tensor, ...]:
    """Batched tensors of a target and its sources (sources resized to the target's size).

    Returns:
        ``image (1,3,H,W)``, ``sources (1,S,3,H,W)``, ``K (1,3,3)``, ``K_src (1,S,3,3)``,
        ``src_from_tgt (1,S,4,4)``.
    """
    h, w = target.height, target.width
    imgs, Ks, Ts = [], [], []
    for s in sources:
        img, K = match_size(s.image, s.K, h, w)
        imgs.append(map_tensor(img, device)[0])
        Ks.append(matrix_tensor(K, device)[0])
        Ts.append(matrix_tensor(s.cam_from_world @ np.linalg.inv(target.cam_from_world), device)[0])
    return (
        map_tensor(target.image, device),
        torch.stack(imgs)[None],
        matrix_tensor(target.K, device),
        torch.stack(Ks)[None],
        torch.stack(Ts)[None],
    )


def predict_view(
    target: View,
    sources: Sequence[View],
    predictor: Predictor,
    depth_range: tuple[float, float],
    *,
    device: str | torch.device = "cpu",
) -> dict[str, np.ndarray]:
    """Initial geometry of one target from its source views.

    Returns:
        numpy ``depth (H,W)``, ``normal (H,W,3)``, ``confidence (H,W)``, ``confidence_normal (H,W)``.
    """
    if not sources:
        raise IdnError(f"view {target.name} has no source view that overlaps it with a baseline")
    img, src, K, Ks, T = view_tensors(target, sources, device)
    with torch.no_grad():
        p: Prediction = predictor(img, src, K, Ks, T, float(depth_range[0]), float(depth_range[1]))
    return prediction_maps(p)


#: predictors (by name) with a geometric pass (PatchMatch: ``source_depths=``, ``init=``)
GEOMETRIC_PREDICTORS = ("patchmatch",)


def prediction_maps(p: Prediction) -> dict[str, np.ndarray]:
    """A batch-of-one :class:`Prediction` as numpy ``depth (H,W)``, ``normal (H,W,3)``,
    ``confidence (H,W)``, ``confidence_normal (H,W)``."""
    return {
        "depth": p.depth[0, 0].cpu().numpy(),
        "normal": p.normal[0].permute(1, 2, 0).cpu().numpy(),
        "confidence": p.confidence[0, 0].cpu().numpy(),
        "confidence_normal": p.confidence_normal[0, 0].cpu().numpy(),
    }


def supports_geometric(predictor: Predictor | str) -> bool:
    """Whether ``predictor`` (or a predictor's name) has a geometric pass."""
    name = predictor if isinstance(predictor, str) else getattr(predictor, "name", "")
    return name in GEOMETRIC_PREDICTORS


def geometric_view(
    target: View,
    sources: Sequence[View],
    predictor: Predictor,
    depth_range: tuple[float, float],
    initial: dict[str, np.ndarray],
    source_initial: Sequence[dict[str, np.ndarray] | None],
    *,
    device: str | torch.device = "cpu",
) -> dict[str, np.ndarray]:
    """The geometric pass of one target (COLMAP's ``geom_consistency``): its photometric prediction
    ``initial`` refined with each source's cost plus the reprojection error through that source's
    own prediction (``source_initial``, None: the source has none and votes photometrically).

    Returns:
        the same maps as :func:`predict_view`.
    """
    if not supports_geometric(predictor):
        raise IdnError(f"the {getattr(predictor, 'name', '?')} predictor has no geometric pass")
    img, src, K, Ks, T = view_tensors(target, sources, device)
    h, w = target.height, target.width
    depths = []
    for got in source_initial:
        d = np.zeros((h, w), np.float32) if got is None else np.asarray(got["depth"], np.float32)
        if d.shape != (h, w):  # the sources' images were resized to the target's size
            d = np.asarray(cv2.resize(d, (w, h), interpolation=cv2.INTER_NEAREST), np.float32)
        depths.append(torch.from_numpy(np.nan_to_num(d)))
    init = Prediction(
        torch.from_numpy(np.asarray(initial["depth"], np.float32))[None, None].to(img.device),
        torch.from_numpy(np.asarray(initial["normal"], np.float32)).permute(2, 0, 1)[None].to(img.device),
        torch.from_numpy(np.asarray(initial["confidence"], np.float32))[None, None].to(img.device),
        torch.from_numpy(np.asarray(initial["confidence_normal"], np.float32))[None, None].to(img.device),
    )
    with torch.no_grad():
        out: Prediction = predictor(  # type: ignore[call-arg]
            img, src, K, Ks, T, float(depth_range[0]), float(depth_range[1]),
            source_depths=torch.stack(depths)[None, :, None].to(img.device), init=init,
        )  # fmt: skip
    return prediction_maps(out)


def prediction_view(target: View, initial: dict[str, np.ndarray]) -> View:
    """The target carrying its prediction as input maps (``meta["input"] = "mvs"``), for
    :func:`idnrefine.refine.refine_view` with :data:`~idnrefine.options.MVS_CONSISTENCY`."""
    return dataclasses.replace(
        target,
        depth=initial["depth"],
        normal=initial["normal"],
        confidence=initial["confidence"],
        meta={**target.meta, "input": "mvs"},
    )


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


def plan_views(
    scene: Scene,
    targets: Sequence[View],
    *,
    matching_views: int,
    consistency_views: int,
    depth_range: tuple[float, float] | None = None,
    plan_from: str = "poses",
    progress: Progress | None = None,
) -> ViewPlan:
    """Depth ranges, matching views and consistency views for ``targets``.

    ``matching_views`` and ``consistency_views`` are ``MvsOptions.matching_views`` and
    ``RunOptions.num_source_views``; ``plan_from`` is ``MvsOptions.plan_from`` (``poses`` or
    ``points``; documented there, with the measurement).

    The selector judges overlap from a view's depth range, so ranges come first: the user's, or one
    triangulated from the nearest similar-looking views (:func:`range_candidates`, no selection
    needed). A target's first ``consistency_views`` sources also get a prediction, so that the target's
    depth can be checked against theirs.
    """
    from idnrefine.confidence import select_source_views

    if plan_from not in PLAN_SOURCES:
        raise ValueError(f"plan_from must be one of {PLAN_SOURCES}, got {plan_from!r}")
    progress = progress or _noop
    by_name = {v.name: v for v in scene.views}
    # the sparse points decide the range and the selection only when asked to (MvsOptions.plan_from)
    use_points = (
        plan_from == "points" and scene.points is not None and all(v.point_ids is not None for v in scene.views)
    )
    ranged = scene if use_points else dataclasses.replace(scene, points=None)
    ranges: dict[str, dict] = {}

    def add_ranges(views: Sequence[View]) -> None:
        for i, v in enumerate(views):
            progress("depth range", i, len(views))
            if v.name in ranges:
                continue
            (near, far, typical), rule = auto_depth_range(v, range_candidates(v, scene.views), ranged)
            if depth_range is not None:
                # the user's range; the typical depth still comes from the scene where measured
                assumed = rule == "assumed"
                near, far, rule = float(depth_range[0]), float(depth_range[1]), "user"
                typical = float(np.sqrt(near * far)) if assumed else float(np.clip(typical, near, far))
            ranges[v.name] = {"range": [float(near), float(far)], "typical": float(typical), "rule": rule}

    def select(names: list[str]) -> dict[str, list[str]]:
        if use_points:
            # shared sparse points with a triangulation angle: the confidence layer's selector
            hinted = dataclasses.replace(scene, views=[_with_range_hint(v, ranges.get(v.name)) for v in scene.views])
            got = select_source_views(
                hinted, num=matching_views, min_angle_deg=MVS_CONSISTENCY.min_angle_deg, names=names
            )
        else:
            got = {
                n: select_sources(
                    by_name[n],
                    scene.views,
                    (ranges[n]["range"][0], ranges[n]["typical"], ranges[n]["range"][1]),
                    num=matching_views,
                )
                for n in names
            }
        for n in names:
            if not got.get(n):
                raise IdnError(f"view {n} has no source view that overlaps it with a baseline", scene.root)
        return got

    add_ranges(targets)
    sources = select([v.name for v in targets])
    consistency = {v.name: sources[v.name][: max(0, consistency_views)] for v in targets}
    extra = sorted({n for names in consistency.values() for n in names} - set(sources))
    if extra:
        add_ranges([by_name[n] for n in extra])
        sources.update(select(extra))
    progress("depth range", len(ranges), len(ranges))
    return ViewPlan(ranges, sources, consistency)
