"""Tiled solving (``solver.tiling``) equals the untiled solve; the memory plan bounds tiles."""

from __future__ import annotations

import numpy as np
import pytest

from idnrefine.demo.planes import four_planes
from idnrefine.errors import IdnError
from idnrefine.solver import solve
from idnrefine.solver.tiling import halo, plan, solve_tiled


def _scene(h=300, w=400, seed=0):
    image, K, depth, normal, _ = four_planes(400, f=300.0, seed=seed)
    image, depth, normal = image[50:50 + h, :w], depth[50:50 + h, :w], normal[50:50 + h, :w]
    K = K.copy()
    K[1, 2] -= 50
    rng = np.random.default_rng(seed)
    mask = rng.random(depth.shape) < 0.3
    d = depth * (1 + np.where(mask, 0.2 * rng.normal(size=depth.shape), 0.0))
    d[rng.random(depth.shape) < 0.1] = 0  # holes
    conf = np.where(mask, 0.1, 1.0)
    return image, K, d.astype(np.float32), normal.astype(np.float32), conf.astype(np.float32), depth


@pytest.mark.parametrize("estimate", [False, True])
def test_tiled_equals_untiled_with_small_tiles(estimate):
    """400x300, 128-px tiles forced (every level above 128 px tiled), 3 iterations so that the
    halo (2·3·10 + 4 px) is smaller than the image: tiles really cut it."""
    image, K, d, n, conf, _ = _scene()
    kw = dict(iterations=3, anchor="initial")
    ref = solve(d, None if estimate else n, image, K, conf, **kw)
    out = solve_tiled(d, None if estimate else n, image, K, conf, tile=128, **kw)
    assert out.levels == ref.levels
    np.testing.assert_allclose(out.depth, ref.depth, rtol=1e-5)
    np.testing.assert_allclose(out.normal, ref.normal, atol=1e-4)
    np.testing.assert_allclose(out.confidence, ref.confidence, atol=1e-5)


def test_too_small_halo_would_differ():
    """The test above can fail: with a halo far below 2·iterations·o, tile seams show."""
    import idnrefine.solver.tiling as tiling

    image, K, d, n, conf, _ = _scene()
    ref = solve(d, n, image, K, conf, iterations=3, levels=1)
    orig = tiling.halo
    try:
        tiling.halo = lambda iterations, offsets, estimate: 4
        out = solve_tiled(d, n, image, K, conf, iterations=3, levels=1, tile=128)
    finally:
        tiling.halo = orig
    assert np.abs(out.depth - ref.depth).max() / ref.depth[ref.depth > 0].min() > 1e-4


def test_sparse_input_pyramid_tiled_matches():
    image, K, depth, _, _ = four_planes(256, f=256.0, seed=1)
    keep = np.random.default_rng(1).random(depth.shape) < 0.01
    sparse = np.where(keep, depth, 0).astype(np.float32)
    ref = solve(sparse, None, image, K, keep.astype(np.float32), iterations=3)
    out = solve_tiled(sparse, None, image, K, keep.astype(np.float32), iterations=3, tile=96)
    assert (out.depth > 0).all()
    np.testing.assert_allclose(out.depth, ref.depth, rtol=1e-5)


def test_plan_fits_the_budget():
    p = plan(4000, 6000, max_memory_bytes=4e9)
    assert p["halo"] == halo(10, (1, 3, 5, 10), False) + 2
    assert p["core"] is not None and p["core"] >= 256
    assert (p["core"] + 2 * p["halo"]) ** 2 <= p["tile_pixels"]
    assert plan(300, 400, max_memory_bytes=4e9)["core"] is None  # small views are not tiled


def test_fine_iterations_are_the_finest_levels_alone():
    """``fine_iterations`` sets the finest level's iterations of a pyramid and no other level's:
    a one-level solve ignores it, a pyramid's result changes with it, tiled as untiled."""
    from idnrefine.options import SolverOptions
    from idnrefine.solver.solve import level_iterations

    opt = SolverOptions(iterations=4, fine_iterations=1)
    assert [level_iterations(opt, lvl, 3) for lvl in (2, 1, 0)] == [4, 4, 1]
    assert level_iterations(opt, 0, 1) == 4 and level_iterations(SolverOptions(), 0, 3) == 10
    with pytest.raises(IdnError, match="fine-iterations"):
        SolverOptions(fine_iterations=0).check()
    image, K, d, n, conf, _ = _scene()
    one = solve(d, n, image, K, conf, iterations=3, levels=1)
    np.testing.assert_array_equal(solve(d, n, image, K, conf, iterations=3, levels=1, fine_iterations=1).depth, one.depth)
    image, K, depth, _, _ = four_planes(256, f=256.0, seed=1)
    keep = np.random.default_rng(1).random(depth.shape) < 0.01
    sparse = np.where(keep, depth, 0).astype(np.float32)
    c = keep.astype(np.float32)
    ref = solve(sparse, None, image, K, c, iterations=3)
    fine = solve(sparse, None, image, K, c, iterations=3, fine_iterations=1)
    assert ref.levels > 1 and not np.array_equal(fine.depth, ref.depth)
    tiled = solve_tiled(sparse, None, image, K, c, iterations=3, fine_iterations=1, tile=96)
    np.testing.assert_allclose(tiled.depth, fine.depth, rtol=1e-5)
    # a tile's halo covers the level that runs the most iterations, the finest one included
    more = SolverOptions(iterations=2, fine_iterations=8)
    assert plan(2048, 2048, max_memory_bytes=1e8, options=more)["halo"] == halo(8, more.offsets, False) + 2
    assert plan(2048, 2048, max_memory_bytes=1e8, options=opt)["halo"] == halo(4, opt.offsets, False) + 2
