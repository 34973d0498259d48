"""PatchMatch's torch back end (``idnrefine.mvs.patchmatch_torch``, what CUDA runs) against the numba
kernels: the same random draws, the same costs, the same planes, the same accuracy (run on the CPU)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from idnrefine.demo.scene import make_demo_scene
from idnrefine.mvs import patchmatch as pm
from idnrefine.mvs import patchmatch_torch as pt
from idnrefine.mvs.patchmatch import PatchMatchConfig, PatchMatchPredictor, PatchMatchStage, patch_match
from idnrefine.mvs.stage import geometric_view, predict_view

QUICK = PatchMatchConfig(stages=(PatchMatchStage(0.5, 3), PatchMatchStage(1.0, 2)))


def _gray(img: np.ndarray) -> np.ndarray:
    return img.astype(np.float64) @ np.array([0.299, 0.587, 0.114])


@pytest.fixture(scope="module")
def room():
    """The demo's textured planar room, 160x120: target view 1 and three sources (as test_mvs_patchmatch)."""
    scene = make_demo_scene(3, num_views=4, width=160, height=120, num_points=10).scene
    t, srcv = scene.views[1], [scene.views[0], scene.views[2], scene.views[3]]
    g = t.gt_depth[t.gt_depth > 0]
    args = (
        _gray(t.image),
        np.stack([_gray(s.image) for s in srcv]),
        t.K,
        np.stack([s.K for s in srcv]),
        np.stack([s.cam_from_world @ np.linalg.inv(t.cam_from_world) for s in srcv]),
        float(g.min() / 1.5),
        float(g.max() * 1.5),
    )
    return t, srcv, args


def _accuracy(r, t):
    m = (r.confidence > 0.5) & (t.gt_depth > 0)
    rel = np.abs(r.depth - t.gt_depth)[m] / t.gt_depth[m]
    ang = np.degrees(np.arccos(np.clip((r.normal * t.normal).sum(-1)[m], -1, 1)))
    return float(m.mean()), float(np.median(rel)), float(np.median(ang))


def test_the_hash_draws_the_numba_kernels_numbers():
    """int64 with wrap-around and logical shifts gives splitmix64's uint64 bits exactly: both back
    ends draw the same hypotheses (keys as the kernels build them, up to the geometric stages')."""
    rng = np.random.default_rng(0)
    keys = np.concatenate([rng.integers(0, 1 << 62, 200), [0, 1, (31 * (1 << 20) + 7) * (1 << 24) + 307199]])
    for salt in (1, 2, 11, 17):
        numba = np.array([pm._hash(int(k), salt) for k in keys])
        assert np.array_equal(pt.hash_uniform(torch.from_numpy(keys.astype(np.int64)), salt).numpy(), numba)
    assert 0.4 < pt.hash_uniform(torch.arange(10000), 3).mean() < 0.6


def test_random_planes_and_costs_agree_with_numba(room):
    """The random start is the same on both back ends and so is every source's cost of it: within
    1e-3 where judged (float32 against float64; measured max 4.5e-4), and the same pixels judged
    (measured: all). Before the numba kernels took NCC's moments about the mean, their one-pass
    variance with float32 weights was off by up to 1e-3 of a 0-255 variance and the costs by 0.011."""
    t, _, args = room
    image, sources, K, K_src, T, dmin, dmax = args
    kinv = np.linalg.inv(K)
    d_n, n_n = pm._random_planes(120, 160, kinv, 1 / dmin, 1 / dmax, 3, torch.device("cpu"), False)
    d_t, n_t = pm._random_planes(120, 160, kinv, 1 / dmin, 1 / dmax, 3, torch.device("cpu"), True)
    assert np.allclose(d_n, d_t, rtol=1e-12) and np.allclose(n_n, n_t, atol=1e-12)
    # a start near the truth, so most windows are judged: the true depth, random normals
    d0 = np.where(t.gt_depth > 0, t.gt_depth, d_n).astype(np.float64)
    cfg = PatchMatchConfig()
    ref, srcs, kinv, A, b = pm._stage_maps(image, sources, K, K_src, T[:, :3, :3], T[:, :3, 3], 120, 160, 120, 160, 1.0)
    wdy, wdx = pm.window_offsets(cfg.window, cfg.step)
    geo = (np.zeros((3, 1, 1), np.float32), np.zeros((3, 3, 3)), np.zeros(3), 1.0)
    wts = np.empty((120, 160, wdy.size), np.float32)
    stats = np.empty((120, 160, 2), np.float32)
    pm._weights_kernel(ref, wdy, wdx, cfg.sigma_spatial, cfg.sigma_color, pm.MIN_NCC_VAR, wts, stats)
    vc_n, c_n, nv = np.empty((3, 120, 160)), np.empty((120, 160)), np.zeros((120, 160), np.int64)
    pm._score_kernel(ref, srcs, A, b, kinv, wts, stats, geo, wdy, wdx, d0, n_n, cfg.fallback_k, vc_n, c_n, nv)
    m = pt.stage_maps(ref, srcs, kinv, A, b, geo, wdy, wdx, cfg.sigma_spatial, cfg.sigma_color, pm.MIN_NCC_VAR,
                      torch.device("cpu"))  # fmt: skip
    assert np.allclose(m.wts.numpy(), wts, atol=1e-6) and np.allclose(m.stats.numpy()[..., 0], stats[..., 0], atol=1e-3)
    assert np.abs(m.stats.numpy()[..., 1] - stats[..., 1]).max() < 1e-4  # measured 1.5e-5
    vc_t, c_t = pt.score(m, torch.from_numpy(d0).float(), torch.from_numpy(n_n).float(), cfg.fallback_k)
    vc_t = vc_t.numpy()
    judged_n, judged_t = vc_n < 2, vc_t < 2
    assert (judged_n != judged_t).mean() < 1e-3 and judged_n.mean() > 0.5
    both = judged_n & judged_t
    diff = np.abs(vc_n - vc_t)
    assert diff[both].max() < 1e-3
    assert np.abs(c_n - c_t.numpy()).max() < 1e-3


def test_the_torch_back_end_finds_the_same_planes(room):
    """The whole schedule on the torch back end: as accurate as the numba kernels (depth median
    0.178 % on both, normals 6.0 degrees; the bounds of test_mvs_patchmatch), and the same planes
    nearly everywhere (measured 99.5 % of depths within 1e-4 after 5 iterations, mean confidence
    difference 1e-5: float32 against float64 tips a few near-ties, and propagation spreads them)."""
    t, _, args = room
    a = patch_match(*args, QUICK, backend="numba")
    b = patch_match(*args, QUICK, backend="torch")
    fa, ra, na = _accuracy(a, t)
    fb, rb, nb = _accuracy(b, t)
    assert fb > 0.6 and rb < 0.01 and nb < 10.0, (fb, rb, nb)
    assert abs(fa - fb) < 0.02 and abs(ra - rb) < 0.001, ((fa, ra, na), (fb, rb, nb))
    same = np.abs(a.depth - b.depth) <= 1e-4 * np.maximum(a.depth, 1e-6)
    assert same.mean() > 0.97, same.mean()
    assert np.abs(a.confidence - b.confidence).mean() < 1e-3
    assert np.array_equal(b.views >= 0, np.ones_like(b.views, bool)) and b.views.max() <= 3


def test_the_torch_back_end_runs_the_geometric_pass(room):
    """The geometric pass on torch: with the sources' true depths the reprojection term pulls the
    depth further than the photometric refinement of the same start (as the numba pass does)."""
    t, srcv, args = room
    start = patch_match(*args, dataclasses.replace(QUICK, stages=(PatchMatchStage(0.5, 1),)), backend="torch")
    truth = np.stack([s.gt_depth for s in srcv]).astype(np.float32)
    cfg = dataclasses.replace(QUICK, geom_stages=(PatchMatchStage(1.0, 1),))

    def rel(r):
        m = (t.gt_depth > 0) & (r.depth > 0)
        return float(np.median(np.abs(r.depth - t.gt_depth)[m] / t.gt_depth[m]))

    init = (start.depth, start.normal)
    exact = patch_match(*args, cfg, source_depths=truth, init=init, backend="torch")
    off = patch_match(*args, dataclasses.replace(cfg, geom_weight=0.0), source_depths=truth, init=init, backend="torch")
    numba = patch_match(*args, cfg, source_depths=truth, init=init, backend="numba")
    assert rel(exact) < 0.7 * rel(off) < 0.7 * rel(start), (rel(exact), rel(off), rel(start))
    assert abs(rel(exact) - rel(numba)) < 0.3 * rel(numba), (rel(exact), rel(numba))


def test_backend_selection(room, monkeypatch):
    """numba on the CPU, torch on another device or without numba (``IDNREFINE_NO_NUMBA``, as the
    solver); the numba kernels refuse a GPU; the predictor runs either back end end to end."""
    cpu = torch.device("cpu")
    monkeypatch.delenv("IDNREFINE_NO_NUMBA", raising=False)
    assert pm._backend(None, "auto") == (cpu, not pm.HAVE_NUMBA)
    assert pm._backend("cuda", "auto") == (torch.device("cuda"), True)
    assert pm._backend(None, "torch") == (cpu, True)
    monkeypatch.setenv("IDNREFINE_NO_NUMBA", "1")
    assert pm._backend(None, "auto") == (cpu, True)
    monkeypatch.delenv("IDNREFINE_NO_NUMBA")
    with pytest.raises(ValueError, match="CPU"):
        pm._backend("cuda", "numba")
    with pytest.raises(ValueError, match="backend"):
        PatchMatchPredictor(backend="opencl")
    # prediction and geometric pass through the Predictor interface on both back ends
    t, srcv, args = room
    quick = dataclasses.replace(QUICK, stages_before_geom=(PatchMatchStage(0.5, 2),))
    maps = {}
    for be in ("numba", "torch"):
        p = PatchMatchPredictor(quick, geometric=True, backend=be)
        first = {s.name: predict_view(s, [v for v in [t, *srcv] if v is not s][:3], p, (args[5], args[6]))
                 for s in [t, *srcv]}  # fmt: skip
        maps[be] = geometric_view(t, srcv, p, (args[5], args[6]), first[t.name], [first[s.name] for s in srcv])
        assert maps[be]["depth"].shape == (120, 160) and 0 <= maps[be]["confidence"].min()
    m = (t.gt_depth > 0) & (maps["numba"]["depth"] > 0) & (maps["torch"]["depth"] > 0)
    rel = {be: float(np.median(np.abs(maps[be]["depth"] - t.gt_depth)[m] / t.gt_depth[m])) for be in maps}
    assert rel["torch"] < 0.01 and abs(rel["torch"] - rel["numba"]) < 0.3 * rel["numba"] + 1e-4, rel


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here: the torch path is tested on the CPU")
def test_cuda_matches_the_cpu(room):
    t, _, args = room
    a = patch_match(*args, QUICK, backend="torch")
    b = patch_match(*args, QUICK, device="cuda")
    assert abs(_accuracy(a, t)[1] - _accuracy(b, t)[1]) < 0.001
