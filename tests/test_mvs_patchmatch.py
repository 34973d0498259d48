"""PatchMatch stereo of ``idnrefine.mvs.patchmatch``: slanted planes, view selection, selection by option."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from click.testing import CliRunner

from idnrefine.cli import main
from idnrefine.demo.scene import make_demo_scene
from idnrefine.errors import IdnError
from idnrefine.mvs.patchmatch import (
    PatchMatchConfig,
    PatchMatchPredictor,
    PatchMatchStage,
    checkerboard_regions,
    patch_match,
)
from idnrefine.mvs.predictor import load_predictor, predictor_name
from idnrefine.mvs.stage import predict_view
from idnrefine.options import MvsOptions

#: a short schedule: the tests check correctness, not the shipped iteration counts
QUICK = PatchMatchConfig(stages=(PatchMatchStage(0.5, 3), PatchMatchStage(1.0, 2)))


def _gray(img: np.ndarray) -> np.ndarray:
    return img.astype(np.float64) @ np.array([0.299, 0.587, 0.114])


def _run(view, sources, cfg=QUICK, noise_source: bool = False, near_divisor: float = 1.5):
    """PatchMatch of ``view`` against ``sources`` over [nearest depth / near_divisor, farthest x 1.5]."""
    g = view.gt_depth[view.gt_depth > 0]
    srcs = np.stack([_gray(s.image) for s in sources])
    if noise_source:  # a source that sees something else entirely (an occluder in front of it)
        srcs[0] = np.random.default_rng(1).uniform(0, 255, srcs[0].shape)
    T = np.stack([s.cam_from_world @ np.linalg.inv(view.cam_from_world) for s in sources])
    Ks = np.stack([s.K for s in sources])
    return patch_match(_gray(view.image), srcs, view.K, Ks, T, float(g.min() / near_divisor), float(g.max() * 1.5), cfg)


def test_checkerboard_regions_read_only_the_other_colour():
    dy, dx, count = checkerboard_regions()
    assert count.tolist() == [7] * 4 + [11] * 4
    for r in range(8):
        off = np.stack([dy[r, : count[r]], dx[r, : count[r]]], 1)
        assert np.all((off.sum(1) % 2) == 1), r  # a pixel of the same colour would be a data race
        assert len({tuple(o) for o in off}) == count[r]


@pytest.fixture(scope="module")
def room():
    """Four views of the demo's textured planar room (walls, floor, slanted planes; exact depth and
    normals), 160x120."""
    return make_demo_scene(3, num_views=4, width=160, height=120, num_points=10).scene


def test_recovers_textured_slanted_planes_depth_and_normal(room):
    """Depth within 1 % (median over confident pixels; measured 0.16 %) and normals within 10 degrees
    (measured 5.6): the room's planes are slanted, a fronto-parallel answer is 37 degrees off; a wrong
    homography (the sign of the plane term) gave 60 % depth error when it was introduced as a bug."""
    t = room.views[1]
    r = _run(t, [room.views[0], room.views[2], room.views[3]])
    m = (r.confidence > 0.5) & (t.gt_depth > 0)
    assert m.mean() > 0.6, m.mean()
    rel = np.abs(r.depth - t.gt_depth)[m] / t.gt_depth[m]
    assert np.median(rel) < 0.01, np.median(rel)
    ang = np.degrees(np.arccos(np.clip((r.normal * t.normal).sum(-1)[m], -1, 1)))
    fronto = np.degrees(np.arccos(np.clip(-t.normal[..., 2][m], -1, 1)))
    assert np.median(ang) < 10.0 < np.median(fronto), (np.median(ang), np.median(fronto))
    assert np.allclose(np.linalg.norm(r.normal, axis=-1), 1, atol=1e-4)
    # every source sees most of the room: most confident pixels use all three
    assert np.median(r.views[m]) == 3
    # confidence means something: the confident pixels are better than the rest
    rest = (r.confidence <= 0.5) & (t.gt_depth > 0) & (r.depth > 0)
    assert np.median(rel) < np.median(np.abs(r.depth - t.gt_depth)[rest] / t.gt_depth[rest])


def test_a_source_that_sees_something_else_does_not_vote(room):
    """One of three sources is noise (as if an occluder covered it): view selection keeps the depth
    right and the confident pixels count the two real sources (measured: 13 138 pixels with 2 sources,
    2 040 with 3; with equal votes the noise source would drag every cost towards 1 - 2/3)."""
    t = room.views[1]
    r = _run(t, [room.views[0], room.views[2], room.views[3]], noise_source=True)
    m = (r.confidence > 0.5) & (t.gt_depth > 0)
    assert m.mean() > 0.6, m.mean()
    rel = np.abs(r.depth - t.gt_depth)[m] / t.gt_depth[m]
    assert np.median(rel) < 0.01
    assert np.median(r.views[m]) == 2


def test_predictor_and_options_select_patchmatch(synthetic_plane_scene):
    # auto without a shipped network: PatchMatch, on CUDA too (its torch back end)
    assert predictor_name(MvsOptions()) == "patchmatch" and load_predictor(MvsOptions()).name == "patchmatch"
    assert load_predictor(MvsOptions(), device="cuda").name == "patchmatch"  # built on the CPU: no GPU needed
    assert predictor_name(MvsOptions(predictor="planesweep")) == "planesweep"
    assert load_predictor(MvsOptions(predictor="planesweep")).name == "planesweep"
    assert MvsOptions(predictor="patchmatch").check().predictor == "patchmatch"
    assert predictor_name(MvsOptions(predictor="patchmatch")) == "patchmatch"
    assert load_predictor(MvsOptions(predictor="patchmatch")).name == "patchmatch"
    assert load_predictor("patchmatch").name == "patchmatch"
    # the geometric pass (default) takes over the full-size photometric iteration
    pm = load_predictor(MvsOptions())
    assert pm.geometric and tuple(pm._photometric.stages) == tuple(pm.config.stages_before_geom)
    assert not load_predictor(MvsOptions(geometric=False)).geometric
    with pytest.raises(IdnError, match="geometric"):
        MvsOptions(geometric="yes").check()  # type: ignore[arg-type]
    with pytest.raises(IdnError, match="--weights"):
        MvsOptions(predictor="patchmatch", weights="x.pt").check()
    with pytest.raises(IdnError, match="window"):
        PatchMatchConfig(window=0).check()
    with pytest.raises(IdnError, match="range_widen"):
        PatchMatchConfig(range_widen=0.5).check()
    # the Predictor interface: shapes, unit normals, confidences in [0, 1]
    scene = synthetic_plane_scene(n_views=3, w=64, h=48, f=60.0)
    t = scene.views[0]
    out = predict_view(t, scene.views[1:], PatchMatchPredictor(QUICK), (2.0, 8.0))
    assert out["depth"].shape == (48, 64) and out["normal"].shape == (48, 64, 3)
    for k in ("confidence", "confidence_normal"):
        assert 0 <= out[k].min() and out[k].max() <= 1
    fitted = predict_view(t, scene.views[1:], PatchMatchPredictor(dataclasses.replace(QUICK, fitted_normals=True)),
                          (2.0, 8.0))
    assert np.allclose(np.linalg.norm(fitted["normal"], axis=-1), 1, atol=1e-4)


@pytest.mark.slow
def test_cli_mvs_predictor_patchmatch_end_to_end(tmp_path):
    """``idnrefine mvs --predictor patchmatch`` on the demo room: the run records the predictor and
    the refined maps evaluate well (measured Abs Rel ~0.03; the plane sweep's test bound is 0.08)."""
    from idnrefine.io.posed import write_idn_folder

    views = make_demo_scene(5, num_views=4, width=160, height=120, num_points=10).scene.views
    for v in views:
        v.depth, v.normal = None, None
    folder = write_idn_folder(tmp_path / "posed", views)
    out = tmp_path / "out"
    r = CliRunner().invoke(main, ["mvs", str(folder), "-o", str(out), "--predictor", "patchmatch",
                                  "--matching-views", "2", "--device", "cpu", "--iterations", "3", "--no-geometric"])
    assert r.exit_code == 0, (r.output, r.exception)
    s = json.loads((out / "summary.json").read_text())
    assert s["predictor"] == "patchmatch" and s["views"] == 4
    # without the geometric pass (the default runs it: tests/test_mvs_cli.py) none is computed
    assert s["geometric"] is False and s["seconds_geometric_per_view"] is None
    assert not (out / "mvs" / "geometric").exists() and len(list((out / "mvs" / "initial").iterdir())) == 4
    r = CliRunner().invoke(main, ["eval", str(out), str(folder)])
    assert r.exit_code == 0, (r.output, r.exception)
    ev = json.loads((out / "eval.json").read_text())
    assert ev["mean"]["abs_rel"] < 0.08 and ev["mean"]["delta1"] > 0.85, ev["mean"]


def test_a_near_end_close_to_the_camera_does_not_cut_the_far_depths(room):
    """The range's end margin is relative to each end. As a fraction of the whole inverse-depth
    range (the old rule), a near end 20x closer than the scene made the margin most of the far
    end's inverse depth: here no pixel was left confident (measured 0 %), as a hololens check view
    with a triangulated near end of 0.09 m came out untrusted everywhere."""
    t = room.views[1]
    g = t.gt_depth[t.gt_depth > 0]
    r = _run(t, [room.views[0], room.views[2], room.views[3]], near_divisor=20)
    m = (r.confidence > 0.5) & (t.gt_depth > 0)
    far = t.gt_depth > np.percentile(g, 75)
    assert m.mean() > 0.5, m.mean()
    assert (m & far).sum() > 0.5 * far.sum(), ((m & far).sum(), far.sum())
    rel = np.abs(r.depth - t.gt_depth)[m] / t.gt_depth[m]
    assert np.median(rel) < 0.01, np.median(rel)


def _geometric(view, sources, source_depths, cfg):
    """The geometric pass of ``view`` from a one-iteration photometric start, as :func:`_run`'s range."""
    start = _run(view, sources, dataclasses.replace(cfg, stages=(PatchMatchStage(0.5, 1),)))
    g = view.gt_depth[view.gt_depth > 0]
    srcs = np.stack([_gray(s.image) for s in sources])
    T = np.stack([s.cam_from_world @ np.linalg.inv(view.cam_from_world) for s in sources])
    Ks = np.stack([s.K for s in sources])
    r = patch_match(_gray(view.image), srcs, view.K, Ks, T, float(g.min() / 1.5), float(g.max() * 1.5), cfg,
                    source_depths=source_depths, init=(start.depth, start.normal))
    return start, r


def _median_rel(r, view):
    m = (view.gt_depth > 0) & (r.depth > 0)
    return float(np.median(np.abs(r.depth - view.gt_depth)[m] / view.gt_depth[m]))


def test_the_geometric_pass_pulls_depth_to_the_sources_depth_maps(room):
    """COLMAP's geometric consistency: with the sources' true depths the reprojection term halves
    the error of a photometric-only refinement of the same start (measured median 0.28 % against
    0.49 %, from 3.1 %); a source without a depth map votes photometrically only (the pass then
    equals one with the term off, bit for bit), rather than costing every hypothesis the maximum;
    sources whose depths are all 10 % too far pull the depth after them (measured 5.8 %)."""
    t = room.views[1]
    srcv = [room.views[0], room.views[2], room.views[3]]
    truth = np.stack([s.gt_depth for s in srcv]).astype(np.float32)
    cfg = dataclasses.replace(QUICK, geom_stages=(PatchMatchStage(1.0, 1),))
    start, exact = _geometric(t, srcv, truth, cfg)
    _, none = _geometric(t, srcv, np.zeros_like(truth), cfg)
    _, off = _geometric(t, srcv, truth, dataclasses.replace(cfg, geom_weight=0.0))
    _, far = _geometric(t, srcv, truth * 1.1, cfg)
    assert np.array_equal(none.depth, off.depth) and np.array_equal(none.confidence, off.confidence)
    assert _median_rel(exact, t) < 0.7 * _median_rel(off, t) < 0.7 * _median_rel(start, t), (
        _median_rel(exact, t), _median_rel(off, t), _median_rel(start, t))
    assert _median_rel(far, t) > 0.04
    assert (exact.confidence > 0.5).mean() > 0.6
    with pytest.raises(ValueError, match="both"):
        patch_match(_gray(t.image), np.stack([_gray(s.image) for s in srcv]), t.K, np.stack([s.K for s in srcv]),
                    np.stack([s.cam_from_world @ np.linalg.inv(t.cam_from_world) for s in srcv]), 1.0, 9.0, cfg,
                    source_depths=truth)
    with pytest.raises(IdnError, match="geom_stages"):
        PatchMatchConfig(geom_stages=()).check()
