"""Semi-global aggregation of the plane sweep and the MVS hybrid confidence (``idnrefine.mvs``)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from idnrefine.demo.scene import make_demo_scene
from idnrefine.mvs.planesweep import PlaneSweepConfig, plane_sweep, semi_global
from idnrefine.mvs.stage import prediction_view, view_tensors
from idnrefine.options import MVS_CONSISTENCY, RUN_SOLVER
from idnrefine.refine import refine_view

MIN_CONFIDENCE = MVS_CONSISTENCY.min_confidence


def _hybrid(target, initial, neighbours, **consistency) -> np.ndarray:
    """The hybrid depth confidence the MVS refinement feeds the solver (2 solver iterations),
    without the texture factor (tests/test_confidence_texture.py): these tests judge the geometric rule."""
    consistency = {"texture_sigma": 0.0, **consistency}
    r = refine_view(prediction_view(target, initial), neighbours,
                    consistency=dataclasses.replace(MVS_CONSISTENCY, **consistency),
                    solver=dataclasses.replace(RUN_SOLVER, iterations=2))
    return r.input_confidence


def _curve(d: int, best: int, depth: float = 0.5) -> torch.Tensor:
    """A V-shaped cost curve over ``d`` planes with its minimum at ``best``."""
    ar = torch.arange(d, dtype=torch.float32)
    return (0.1 + depth * (ar - best).abs() / d).view(1, d, 1, 1)


def test_semi_global_gives_a_flat_region_the_depth_of_its_borders():
    """A texture-less patch (flat, noisy cost) inside a textured frame (clear minimum at plane 5)
    takes plane 5; the local cost alone picks the noise's minimum."""
    torch.manual_seed(0)
    d, h, w = 16, 24, 24
    cost = _curve(d, 5).expand(1, d, h, w).clone()
    flat = 0.5 + 0.01 * torch.rand(1, d, 14, 14)
    cost[..., 5:19, 5:19] = flat
    guide = torch.full((1, 1, h, w), 0.5)
    before = cost.argmin(1)[0, 5:19, 5:19]
    after = semi_global(cost, guide, 0.03, 0.15, 8.0).argmin(1)[0, 5:19, 5:19]
    assert (before == 5).float().mean() < 0.2
    assert (after == 5).float().mean() > 0.95


def test_semi_global_keeps_depth_jumps_at_image_edges_and_unique_minima():
    d, h = 16, 8
    cost = torch.cat([_curve(d, 3).expand(1, d, h, 10), _curve(d, 12).expand(1, d, h, 10)], -1).clone()
    guide = torch.cat([torch.zeros(1, 1, h, 10), torch.ones(1, 1, h, 10)], -1)
    out = semi_global(cost, guide, 0.03, 0.15, 8.0)
    idx = out.argmin(1)[0]
    assert (idx[:, :10] == 3).all() and (idx[:, 10:] == 12).all()
    # path costs stay within [C, C + P2]: the aggregate is on the cost's own scale
    assert (out >= cost - 1e-6).all() and (out <= cost + 0.15 + 1e-6).all()


def test_semi_global_does_not_change_a_uniform_volume_winner():
    cost = _curve(12, 7).expand(1, 12, 6, 9).contiguous()
    out = semi_global(cost, torch.rand(1, 1, 6, 9), 0.05, 0.3, 8.0)
    assert (out.argmin(1) == 7).all()
    # on the winner the path terms add nothing: the minimum cost is kept exactly
    assert torch.allclose(out[:, 7], cost[:, 7], atol=1e-6)


@pytest.fixture(scope="module")
def room():
    return make_demo_scene(3, num_views=3, width=160, height=120, num_points=10).scene


def test_plane_sweep_with_and_without_semi_global_on_the_textured_room(room):
    """SGM is on by default and must not cost accuracy on a well-textured scene."""
    t, s = room.views[1], [room.views[0], room.views[2]]
    g = t.gt_depth[t.gt_depth > 0]
    img, src, K, Ks, T = view_tensors(t, s)
    med = {}
    for p2 in (0.0, PlaneSweepConfig().sgm_p2):
        r = plane_sweep(img, src, K, Ks, T, float(g.min() / 1.5), float(g.max() * 1.5),
                        PlaneSweepConfig(sgm_p2=p2))
        dd = r.depth[0, 0].numpy()
        m = (t.gt_depth > 0) & (dd > 0)
        med[p2] = float(np.median(np.abs(dd - t.gt_depth)[m] / t.gt_depth[m]))
    assert PlaneSweepConfig().sgm_p2 > 0
    assert med[PlaneSweepConfig().sgm_p2] < 0.02
    assert med[PlaneSweepConfig().sgm_p2] <= med[0.0] * 1.5 + 1e-3


def test_mvs_confidence_rejects_points_no_neighbour_sees(room):
    """Pixels that no consistency view can judge (their points land on the neighbour's holes or
    outside it) get confidence 0 under the MVS rule; the confidence layer's neutral
    ``unobserved = 1`` would trust them at their own confidence. Judged pixels keep theirs."""
    t, nb = room.views[1], room.views[0]
    d = t.gt_depth.astype(np.float32)
    initial = {"depth": d, "normal": np.tile(np.float32([0, 0, -1]), d.shape + (1,)),
               "confidence": np.ones_like(d)}
    nd = nb.gt_depth.astype(np.float32).copy()
    nd[:, nd.shape[1] // 2:] = 0  # the neighbour measured only its left half
    neighbour = dataclasses.replace(nb, depth=nd)
    strict = _hybrid(t, initial, [neighbour])
    neutral = _hybrid(t, initial, [neighbour], unobserved=1.0)
    assert (neutral >= MIN_CONFIDENCE).mean() > 0.95
    unjudged = strict == 0
    assert 0.2 < unjudged.mean() < 0.8, "the test needs both judged and unjudged pixels"
    # everything strict rejects, neutral trusted; what strict keeps is the same as neutral's
    assert (neutral[unjudged] >= MIN_CONFIDENCE).mean() > 0.95
    assert np.allclose(strict[~unjudged], neutral[~unjudged])


def test_a_pixel_passes_if_one_consistency_view_agrees(room):
    """The reason for a third consistency view: one neighbour that contradicts correct depth (its own
    depth is off) must not reject it while another neighbour confirms it."""
    t, a, b = room.views[1], room.views[0], room.views[2]
    d = t.gt_depth.astype(np.float32)
    initial = {"depth": d, "normal": np.tile(np.float32([0, 0, -1]), d.shape + (1,)),
               "confidence": np.ones_like(d)}
    wrong = dataclasses.replace(a, depth=(a.gt_depth * 1.3).astype(np.float32))
    right = dataclasses.replace(b, depth=b.gt_depth.astype(np.float32))
    only_wrong = _hybrid(t, initial, [wrong])
    both = _hybrid(t, initial, [wrong, right])
    seen = _hybrid(t, initial, [right]) > 0
    assert seen.mean() > 0.5
    assert (only_wrong[seen] > 0).mean() < 0.05
    assert (both[seen] > 0).mean() > 0.95


def test_plan_checks_each_target_against_its_sources():
    """With as many consistency views as matching views (4), a target is checked against all four of
    its matching views, each of which gets a prediction; with fewer consistency views (the defaults:
    5 matching, 4 consistency), against the first of them."""
    from idnrefine.mvs.stage import plan_views
    from idnrefine.options import MvsOptions, RunOptions

    scene = make_demo_scene(4, num_views=5, width=96, height=72, num_points=10).scene
    plan = plan_views(scene, scene.views[1:3], matching_views=4, consistency_views=3)
    assert MvsOptions().matching_views == 5 and RunOptions().num_source_views == 4
    for v in scene.views[1:3]:
        assert plan.consistency[v.name] == plan.sources[v.name][:3]
        assert all(n in plan.sources for n in plan.consistency[v.name])  # each gets a prediction


def test_plan_from_poses_ignores_the_sparse_points_and_points_uses_them():
    """``plan_from="poses"`` (the default) plans a scene with SfM points exactly as the same scene
    without them; ``"points"`` takes the range from the points; a bad value is refused."""
    from idnrefine.errors import IdnError
    from idnrefine.mvs.stage import plan_views
    from idnrefine.options import MvsOptions

    scene = make_demo_scene(4, num_views=5, width=96, height=72, num_points=200).scene
    assert scene.points is not None and len(scene.points) > 0
    targets = scene.views[1:3]
    poses = plan_views(scene, targets, matching_views=2, consistency_views=2)
    bare = dataclasses.replace(scene, points=None)
    assert poses == plan_views(bare, [bare.views[1], bare.views[2]], matching_views=2, consistency_views=2)
    assert all(r["rule"] != "sparse-points" for r in poses.ranges.values())
    points = plan_views(scene, targets, matching_views=2, consistency_views=2, plan_from="points")
    assert all(points.ranges[v.name]["rule"] == "sparse-points" for v in targets)
    assert MvsOptions().plan_from == "poses"
    with pytest.raises(IdnError, match="--plan-from"):
        MvsOptions(plan_from="sfm").check()
    with pytest.raises(ValueError, match="plan_from"):
        plan_views(scene, targets, matching_views=2, consistency_views=2, plan_from="sfm")


def test_a_view_whose_every_pixel_is_cut_keeps_its_input_untrusted(room):
    """The sources contradict every pixel (their surfaces lie twice as far, so the target's points
    sit in space they saw empty), so every hybrid value falls under ``min_confidence``, the solver
    gets no depth, and the output is the input (nearest-filled), confidence 0, not an empty map.
    (Sources that observe nothing leave the view unchecked instead: test_confidence_hybrid.)"""
    t, a, b = room.views[1], room.views[0], room.views[2]
    d = t.gt_depth.astype(np.float32).copy()
    d[:, :20] = 0  # a hole, to be nearest-filled
    initial = {"depth": d, "normal": np.tile(np.float32([0, 0, -1]), d.shape + (1,)),
               "confidence": np.ones_like(d)}
    wrong = [dataclasses.replace(v, depth=2 * v.gt_depth.astype(np.float32)) for v in (a, b)]
    # a few pixels near depth edges land on another surface and agree by chance (at most 0.71)
    cut = dataclasses.replace(MVS_CONSISTENCY, min_confidence=0.8)
    r = refine_view(prediction_view(t, initial), wrong, consistency=cut,
                    solver=dataclasses.replace(RUN_SOLVER, iterations=2))
    assert r.stats["coverage_solver"] == 0.0 and r.stats["kept_input"]
    assert (r.input_confidence == 0).all() and (r.confidence == 0).all()
    assert np.all(r.depth > 0), "complete: the hole is nearest-filled"
    assert np.array_equal(r.depth[d > 0], d[d > 0])
    # the usual case is untouched: agreeing sources, the solver's own output
    right = [dataclasses.replace(v, depth=v.gt_depth.astype(np.float32)) for v in (a, b)]
    ok = refine_view(prediction_view(t, initial), right, consistency=MVS_CONSISTENCY,
                     solver=dataclasses.replace(RUN_SOLVER, iterations=2))
    assert not ok.stats["kept_input"] and ok.stats["coverage_solver"] > 0.5
