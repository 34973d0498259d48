"""``confidence.points``: dense input checked against the view's SfM points, and the points joined."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from idnrefine.confidence.points import join_points, points_agreement
from idnrefine.errors import IdnError
from idnrefine.options import COLMAP_CONSISTENCY, ConsistencyOptions
from idnrefine.records import View


def _t(a) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a, np.float32))[None, None]


def test_agreement_cuts_only_far_pixels_and_ignores_missing_ones():
    z = _t([[1.0, 1.0, 1.0, 0.0]])
    ref = _t([[1.2, 1.4, 0.0, 1.0]])
    np.testing.assert_array_equal(points_agreement(z, ref, 0.3)[0, 0].numpy(), [[1, 0, 1, 1]])
    # relative to the input's depth: the same cut at any scale
    np.testing.assert_array_equal(points_agreement(50 * z, 50 * ref, 0.3), points_agreement(z, ref, 0.3))


def test_points_join_where_the_input_has_no_depth_or_trusts_less():
    d, c = _t([[2.0, 2.0, 0.0, 2.0]]), _t([[0.9, 0.1, 0.0, 0.5]])
    pd, pc = _t([[3.0, 3.0, 3.0, 0.0]]), _t([[0.5, 0.5, 0.5, 0.0]])
    d2, c2 = join_points(d, c, pd, pc)
    np.testing.assert_array_equal(d2[0, 0].numpy(), [[2.0, 3.0, 3.0, 2.0]])
    np.testing.assert_allclose(c2[0, 0].numpy(), [[0.9, 0.5, 0.5, 0.5]], rtol=1e-6)


def test_options_default_and_check():
    assert COLMAP_CONSISTENCY.points_tau == 0.3
    ConsistencyOptions(points_tau=0.0).check()  # 0: the points are not used
    with pytest.raises(IdnError, match="points-tau"):
        ConsistencyOptions(points_tau=-0.1).check()


def _scene():
    """A fronto-parallel wall at 2 m with a dense map that is wrong (1 m) over a block, and exact
    SfM points on a grid; the image is textured so the texture factor keeps the input."""
    rng = np.random.default_rng(0)
    h, w = 60, 80
    depth = np.full((h, w), 2.0, np.float32)
    depth[10:40, 10:40] = 1.0  # a matcher's wrong block: nothing else contradicts it
    depth[45:55, 50:70] = 0.0  # a hole
    pts = np.zeros((h, w), np.float32)
    pts[::6, ::6] = 2.0
    image = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    K = np.array([[70.0, 0, 40], [0, 70.0, 30], [0, 0, 1]])
    view = View(name="v.png", image=image, K=K, cam_from_world=np.eye(4), depth=depth, meta={"input": "dense"})
    return view, pts, (pts > 0).astype(np.float32)


def test_refine_view_drops_what_the_points_contradict():
    from idnrefine.refine import refine_view

    view, pd, pc = _scene()
    without = refine_view(view, [], geometric=False)
    with_pts = refine_view(view, [], geometric=False, points=(pd, pc))
    block = np.s_[15:35, 15:35]
    assert np.median(without.depth[block]) == pytest.approx(1.0, rel=0.02)  # kept: no source to judge it
    assert np.median(np.abs(with_pts.depth[block] - 2.0)) < 0.02  # the wall's depth from its points
    assert with_pts.stats["points"] == int((pd > 0).sum()) and with_pts.stats["points_rejected"] > 0.1
    assert without.stats["points"] == 0
    off = refine_view(view, [], geometric=False, points=(pd, pc), consistency=ConsistencyOptions(points_tau=0.0))
    np.testing.assert_array_equal(off.depth, without.depth)


def test_sparse_input_ignores_points():
    from idnrefine.refine import refine_view

    view, pd, pc = _scene()
    sparse = View(
        name="s.png",
        image=view.image,
        K=view.K,
        cam_from_world=np.eye(4),
        depth=pd,
        confidence=pc,
        meta={"input": "sparse"},
    )
    a = refine_view(sparse, [], points=(pd, pc))
    b = refine_view(sparse, [])
    np.testing.assert_array_equal(a.depth, b.depth)
    assert a.stats["points"] == 0
