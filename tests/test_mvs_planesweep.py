"""Plane-sweep stereo, depth range and source selection of ``idnrefine.mvs``."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from idnrefine.demo.scene import make_demo_scene
from idnrefine.mvs.depth_range import auto_depth_range, range_candidates, triangulate_depths
from idnrefine.mvs.planesweep import (
    best_k_mean,
    box_filter,
    guided_filter,
    inverse_depth_planes,
    plane_sweep,
    winner_take_all,
    zncc_cost,
)
from idnrefine.mvs.predictor import PlaneSweepPredictor
from idnrefine.mvs.stage import predict_view, view_tensors
from idnrefine.mvs.views import pair_scores, select_sources


@pytest.fixture(scope="module")
def room():
    """Three views of the demo's textured planar room (exact ground truth), 160x120."""
    return make_demo_scene(3, num_views=3, width=160, height=120, num_points=10).scene


def test_inverse_depth_planes_span_the_range():
    p = inverse_depth_planes(0.5, 10.0, 5)
    assert torch.allclose(1 / p[[0, -1]], torch.tensor([0.5, 10.0]))
    assert torch.allclose(p[:-1] - p[1:], (p[0] - p[1]).expand(4))  # uniform in inverse depth
    with pytest.raises(ValueError):
        inverse_depth_planes(2.0, 1.0, 4)


def test_zncc_is_invariant_to_exposure_and_rejects_mismatch():
    torch.manual_seed(0)
    ref = torch.rand(1, 1, 20, 20)
    m = box_filter(ref, 2)
    var = (box_filter(ref * ref, 2) - m * m).clamp_min(0)
    same = zncc_cost(ref, m, var, 0.5 * ref + 0.2, 2)  # gain and offset: a changed exposure
    other = zncc_cost(ref, m, var, torch.rand(1, 1, 20, 20), 2)
    assert same.max() < 1e-3
    assert other.mean() > 0.3


def test_best_k_ignores_an_occluded_source():
    costs = torch.tensor([0.1, 0.9, 0.2]).view(1, 3, 1, 1, 1)
    valid = torch.ones_like(costs, dtype=torch.bool)
    agg, n = best_k_mean(costs, valid, 2)
    assert agg.item() == pytest.approx(0.15) and n.item() == 3
    valid[:, 0] = False
    agg, _ = best_k_mean(costs, valid, 2)
    assert agg.item() == pytest.approx(0.55)


def test_guided_filter_keeps_constants_and_edges():
    guide = torch.zeros(1, 1, 16, 16)
    guide[..., 8:] = 1.0
    src = guide * 0.8 + 0.1  # a cost slice that follows the image edge
    out = guided_filter(guide, torch.cat([src, torch.full_like(src, 0.3)], 1), 3, 1e-4)
    assert torch.allclose(out[:, 1], torch.tensor(0.3), atol=1e-5)
    assert torch.allclose(out[:, 0], src[:, 0], atol=1e-2)


def test_parabolic_refinement_finds_the_sub_plane_minimum():
    inv = torch.linspace(2.0, 1.0, 11).view(1, -1, 1, 1)
    true = 1.537
    cost = (inv - true) ** 2
    est, idx, _ = winner_take_all(cost, inv)
    assert est.item() == pytest.approx(true, abs=1e-4)


def test_plane_sweep_recovers_the_textured_room(room):
    """Median relative depth error < 2 % on textured, confident pixels.

    Why 2 %: the fine stage's hypotheses are ~1.5 % apart at these depths (12 planes over +-3 coarse
    steps of a 64-plane sweep at half resolution); parabolic refinement gets well below one step on
    texture (measured 0.3-0.4 % on three seeds), so 2 % fails only if matching or warping breaks.
    """
    t, s = room.views[1], [room.views[0], room.views[2]]
    g = t.gt_depth[t.gt_depth > 0]
    img, src, K, Ks, T = view_tensors(t, s)
    r = plane_sweep(img, src, K, Ks, T, float(g.min() / 1.5), float(g.max() * 1.5))
    d, c = r.depth[0, 0].numpy(), r.confidence[0, 0].numpy()
    m = (t.gt_depth > 0) & (d > 0) & (c > 0.5)
    assert m.mean() > 0.5, "too few confident pixels"
    rel = np.abs(d - t.gt_depth)[m] / t.gt_depth[m]
    assert np.median(rel) < 0.02
    # confidence means something: confident pixels are better than the rest
    rest = (t.gt_depth > 0) & (d > 0) & (c <= 0.5)
    assert np.median(rel) < np.median(np.abs(d - t.gt_depth)[rest] / t.gt_depth[rest])


def test_predictor_gives_normals_and_confidences(room):
    t, s = room.views[1], [room.views[0], room.views[2]]
    g = t.gt_depth[t.gt_depth > 0]
    out = predict_view(t, s, PlaneSweepPredictor(), (float(g.min() / 1.5), float(g.max() * 1.5)))
    h, w = t.gt_depth.shape
    assert out["depth"].shape == (h, w) and out["normal"].shape == (h, w, 3)
    assert np.allclose(np.linalg.norm(out["normal"], axis=-1), 1, atol=1e-4)
    for k in ("confidence", "confidence_normal"):
        assert out[k].min() >= 0 and out[k].max() <= 1


def test_triangulated_range_brackets_the_scene(room):
    t = room.views[1]
    z = triangulate_depths(t, room.views[2])
    g = t.gt_depth[t.gt_depth > 0]
    assert z.size >= 30
    assert g.min() * 0.9 < np.median(z) < g.max() * 1.1
    (near, far, typical), rule = auto_depth_range(t, range_candidates(t, room.views), room)
    assert rule == "triangulated"
    assert near < np.percentile(g, 5) and far > np.percentile(g, 95) and near < typical < far


def test_selector_prefers_a_useful_baseline(room):
    import dataclasses
    t = room.views[1]
    # candidates along the camera's x axis: 0.5 cm (no parallax), 15 cm (~3 degrees at 3 m), 3 m (far)
    cands = []
    for i, dx in enumerate((0.005, 0.15, 3.0)):
        T = t.cam_from_world.copy()
        T[0, 3] -= dx
        cands.append(dataclasses.replace(t, name=f"c{i}", cam_from_world=T))
    s = pair_scores(t, cands + [t], (2.0, 3.0, 5.0))
    assert s.argmax() == 1 and s[-1] == 0
    assert select_sources(t, cands, (2.0, 3.0, 5.0), num=1) == ["c1"]


def test_the_selector_adds_a_partner_that_sees_what_the_best_ones_miss():
    """A camera walking forward: every partner ahead misses the image's margins at near depth,
    one behind sees them. The best scores are all ahead; once two partners see what a third one
    ahead would, the coverage term picks the one behind instead."""
    from idnrefine.mvs.views import _scores
    from idnrefine.records import View

    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    img = np.zeros((240, 320, 3), np.uint8)

    def cam(name, z, x):
        T = np.eye(4)
        T[0, 3], T[2, 3] = -x, -z
        return View(name, img, K, T)

    t = cam("t", 0.0, 0.0)
    ahead = [cam(f"a{i}", z, x) for i, (z, x) in enumerate([(0.10, 0.10), (0.15, 0.12), (0.20, 0.14), (0.25, 0.16)])]
    behind = cam("b", -0.2, 0.30)
    views, depths = ahead + [behind], (0.6, 2.0, 6.0)
    s, seen = _scores(t, views, depths, 12)
    assert s[-1] < s[2]  # the one behind scores below the third one ahead...
    assert seen[-1, 0].mean() > 0.6 > seen[2, 0].mean()  # ...but sees the near margins it misses
    assert select_sources(t, views, depths, num=3, coverage=0.0) == ["a0", "a1", "a2"]
    assert select_sources(t, views, depths, num=3) == ["a0", "a1", "b"]
    # a candidate that scores nothing (the target itself) is never picked for what it sees
    assert select_sources(t, [t, *views], depths, num=6) == ["a0", "a1", "b", "a2", "a3"]
    # the first two picks are the best scores: nothing is seen twice before them
    assert select_sources(t, views, depths, num=2) == ["a0", "a1"]
    # sideways partners that all see the whole frustum: the best scores, as without the term
    side = [cam(f"s{i}", 0.0, x) for i, x in enumerate((0.08, 0.1, 0.12, -0.1))]
    far = (3.0, 4.0, 6.0)
    assert select_sources(t, side, far, num=3) == select_sources(t, side, far, num=3, coverage=0.0)
    assert select_sources(t, [], depths, num=3) == []


def test_a_point_that_a_third_view_does_not_confirm_leaves_the_range(room):
    """``verified_depths``: exact points seen by two sources are kept, a mis-match (the right
    target pixel, a wrong depth along its ray: one pair's epipolar error) is not, and nor is a
    point only one source saw."""
    from idnrefine.geometry import world_to_camera
    from idnrefine.mvs.depth_range import _relative, triangulate_tracks, verified_depths

    t, s1, s2 = room.views[1], room.views[0], room.views[2]
    rng = np.random.default_rng(0)
    h, w = t.gt_depth.shape
    v, u = rng.integers(10, h - 10, 40), rng.integers(10, w - 10, 40)
    z = t.gt_depth[v, u]
    X = (np.linalg.inv(t.K) @ np.stack([u + 0.5, v + 0.5, np.ones_like(u, dtype=float)])) * z  # target camera

    def seen(src, X):
        q = src.K @ world_to_camera(X.T, _relative(t, src)).T
        return q[:2] / q[2:]

    wrong = X.copy()
    wrong[:, :5] *= 0.2  # 5 mis-matches in s1, triangulated near the camera
    idx = np.arange(40)
    pairs = [(s1, idx, wrong, seen(s1, wrong)), (s2, idx[:35], X[:, :35], seen(s2, X[:, :35]))]
    got = np.sort(verified_depths(t, pairs, 2.0))
    # out: the 5 near points, and s2's 5 whose match in s1 was wrong; 35-39 only s1 saw
    want = np.sort(np.concatenate([z[5:35], z[5:35]]))
    assert np.allclose(got, want)
    assert np.allclose(np.sort(verified_depths(t, pairs, 1e6)), np.sort(np.concatenate([wrong[2, :35], z[:35]])))
    # on the room's real SIFT matches: verified points exist and lie on the scene
    z_all, z_ok = triangulate_tracks(t, [s1, s2])
    g = t.gt_depth[t.gt_depth > 0]
    assert z_ok.size >= 30 and z_ok.size <= z_all.size
    assert g.min() * 0.95 < np.percentile(z_ok, 2) and np.percentile(z_ok, 98) < g.max() * 1.05
