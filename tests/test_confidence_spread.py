"""``confidence.spread``: the output confidence falls where the refined depth changes."""

from __future__ import annotations

import numpy as np
import pytest

from idnrefine.confidence.spread import spread_confidence, window_size
from idnrefine.errors import IdnError
from idnrefine.options import COLMAP_CONSISTENCY, ConsistencyOptions


def test_flat_and_scaled_depth_is_fully_trusted():
    d = np.full((40, 60), 2.0)
    np.testing.assert_allclose(spread_confidence(d), 1.0, atol=1e-6)
    # log depth: a slanted plane's spread does not depend on the scene's scale
    ramp = np.tile(np.linspace(1.0, 1.2, 60), (40, 1))
    np.testing.assert_allclose(spread_confidence(ramp), spread_confidence(10 * ramp), atol=1e-5)


def test_a_depth_edge_lowers_confidence_only_within_the_window():
    d = np.ones((50, 100))
    d[:, 50:] = 3.0
    f = spread_confidence(d, window=0.1, tau=0.05)  # an 11 px box
    assert window_size(50, 100, 0.1) == 11
    assert f[:, 49].max() < 0.01 and f[:, 50].max() < 0.01  # at the edge: log 3 spread
    np.testing.assert_allclose(f[:, :44], 1.0, atol=1e-6)  # beyond half a window: untouched
    np.testing.assert_allclose(f[:, 56:], 1.0, atol=1e-6)
    assert np.all(np.diff(f[25, 40:50]) <= 1e-9)  # falling towards the edge


def test_missing_depth_is_ignored_and_gets_zero():
    d = np.full((30, 30), 2.0)
    d[10:20, 10:20] = 0.0
    d[0, 0] = np.nan
    f = spread_confidence(d)
    assert f[15, 15] == 0 and f[0, 0] == 0
    np.testing.assert_allclose(f[25:, 25:], 1.0, atol=1e-6)  # holes do not count as a change
    assert f.dtype == np.float32 and np.isfinite(f).all()


def test_options_default_and_check():
    assert COLMAP_CONSISTENCY.spread_tau == 0.05 and COLMAP_CONSISTENCY.spread_window == 0.04
    ConsistencyOptions(spread_tau=0.0).check()  # 0 switches it off
    with pytest.raises(IdnError, match="spread"):
        ConsistencyOptions(spread_tau=-1.0).check()
    with pytest.raises(IdnError, match="spread"):
        ConsistencyOptions(spread_window=0.0).check()


def test_refine_view_multiplies_the_solver_confidence_and_keeps_the_depth():
    from idnrefine.records import View
    from idnrefine.refine import refine_view

    h, w = 48, 64
    depth = np.full((h, w), 2.0, np.float32)
    depth[:, 32:] = 4.0
    depth[::3, ::3] = 0  # holes to fill
    image = np.zeros((h, w, 3), np.uint8)
    image[:, 32:] = 200
    K = np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])
    v = View(name="v.png", image=image, K=K, cam_from_world=np.eye(4), depth=depth)
    # the two flat halves have no texture: the texture factor (tests/test_confidence_texture.py) is off here
    off = refine_view(v, [], consistency=ConsistencyOptions(spread_tau=0.0, texture_sigma=0.0), geometric=False)
    on = refine_view(v, [], consistency=ConsistencyOptions(texture_sigma=0.0), geometric=False)
    np.testing.assert_array_equal(on.depth, off.depth)
    np.testing.assert_allclose(on.confidence, off.confidence * spread_confidence(off.depth), rtol=1e-6)
    assert on.confidence[:, 31:33].max() < 0.05 < on.confidence[:, :20].min()  # the edge (3 px box), not the planes
