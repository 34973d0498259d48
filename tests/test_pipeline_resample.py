"""Processing at a smaller size: valid-aware downscaling and plane-aware upscaling."""

from __future__ import annotations

import numpy as np

from idnrefine.records import RefineResult, View
from idnrefine.resample import downscale_view, upscale_result


def _plane_view(h=120, w=160):
    K = np.array([[150.0, 0, (w - 1) / 2], [0, 150.0, (h - 1) / 2], [0, 0, 1]])
    n = np.array([0.4, -0.2, -1.0])
    n /= np.linalg.norm(n)
    v, u = np.mgrid[0:h, 0:w]
    r = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    depth = (-3.0 / (r @ n)).astype(np.float32)
    return View(name="p.png", image=np.full((h, w, 3), 128, np.uint8), K=K, cam_from_world=np.eye(4), depth=depth,
                normal=np.broadcast_to(n, (h, w, 3)).astype(np.float32).copy()), n


def test_downscale_keeps_sparse_points():
    view, _ = _plane_view()
    sparse = np.zeros_like(view.depth)
    rng = np.random.default_rng(0)
    ys, xs = rng.integers(0, 120, 60) // 4 * 4, rng.integers(0, 160, 60) // 4 * 4  # at most one per 4x4 block
    sparse[ys, xs] = view.depth[ys, xs]
    view.depth = sparse
    view.confidence = (sparse > 0).astype(np.float32)
    small = downscale_view(view, 40)
    assert small.width == 40 and small.height == 30
    assert (small.depth > 0).sum() == len(set(zip(ys.tolist(), xs.tolist())))
    # the scaled K still maps the kept points to where they were
    assert np.isclose(small.K[0, 0], view.K[0, 0] / 4)


def test_upscale_is_exact_on_a_slanted_plane():
    full, n = _plane_view()
    small = downscale_view(full, 40)
    v, u = np.mgrid[0:small.height, 0:small.width]
    r = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(small.K).T
    small.depth = (-3.0 / (r @ n)).astype(np.float32)  # the exact plane at the small size
    res = RefineResult("p.png", small.depth, small.normal, np.ones_like(small.depth), np.ones_like(small.depth),
                       np.ones_like(small.depth))
    up = upscale_result(res, small, full)
    assert up.depth.shape == full.depth.shape
    assert np.abs(up.depth / full.depth - 1).max() < 1e-4  # nearest would be off by the slope
    assert np.allclose(np.linalg.norm(up.normal, axis=-1), 1, atol=1e-5)
