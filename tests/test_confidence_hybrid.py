"""The confidence is the product: with geometric consistency an outlier blob is found and fixed;
with validity alone the solver keeps (and spreads) it."""

from __future__ import annotations

import numpy as np
import pytest

from idnrefine.confidence.hybrid import view_confidence
from idnrefine.refine import refine_view

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def demo():
    from idnrefine.demo.scene import make_demo_scene

    return make_demo_scene(0)


@pytest.mark.parametrize("index", [1, 4])  # a blob 12 % too near and one 12 % too far
def test_outlier_blob_gets_low_confidence_and_is_corrected(demo, index):
    v = demo.scene.views[index]
    srcs = [s for s in demo.scene.views if s is not v]
    blob = demo.outlier_masks[v.name]
    good = (v.depth > 0) & ~blob & (np.abs(v.depth / v.gt_depth - 1) < 0.02)
    c = view_confidence(v, srcs)
    conf = c.depth[0, 0].numpy()
    assert conf[blob].mean() < 0.1
    assert conf[good].mean() > 0.6

    err_before = np.abs(v.depth[blob] / v.gt_depth[blob] - 1)
    res = refine_view(v, srcs)
    err_after = np.abs(res.depth[blob] / v.gt_depth[blob] - 1)
    assert np.median(err_after) < 0.1 * np.median(err_before)

    # validity alone: the blob is trusted and survives
    plain = refine_view(v, srcs, geometric=False)
    err_plain = np.abs(plain.depth[blob] / v.gt_depth[blob] - 1)
    assert np.median(err_plain) > 0.5 * np.median(err_before)
    # and the whole map: geometric confidence beats validity on the input's pixels
    valid = v.depth > 0
    e = lambda r: np.abs(r.depth[valid] / v.gt_depth[valid] - 1).mean()  # noqa: E731
    assert e(res) < e(plain)
    assert e(res) < np.abs(v.depth[valid] / v.gt_depth[valid] - 1).mean()


def test_sparse_input_skips_geometric_term(demo):
    v = demo.scene.views[0]
    sparse = type(v)(name=v.name, image=v.image, K=v.K, cam_from_world=v.cam_from_world, depth=v.depth,
                     confidence=np.full(v.depth.shape, 0.5, np.float32), meta={"input": "sparse"})
    c = view_confidence(sparse, demo.scene.views[1:])
    valid = v.depth > 0
    assert np.allclose(c.depth[0, 0].numpy()[valid], 0.5) and np.all(c.depth[0, 0].numpy()[~valid] == 0)
    assert c.normal is None


def test_sources_that_observe_nothing_leave_the_view_unchecked(demo):
    """With ``unobserved=0`` a pixel no source sees gets no trust, but a view of which no source
    sees any pixel (their depth lies elsewhere, or is SfM points that miss it) was not checked at
    all: it keeps the input's confidence, as with no sources, instead of 0 everywhere."""
    v = demo.scene.views[0]
    blind = [s.__class__(name=s.name, image=s.image, K=s.K, cam_from_world=s.cam_from_world,
                         depth=np.zeros_like(s.depth)) for s in demo.scene.views[1:]]
    c = view_confidence(v, blind, unobserved=0.0)
    valid = v.depth > 0
    assert np.array_equal(c.depth[0, 0].numpy(), valid.astype(np.float32))
    assert int(c.observed.sum()) == 0
    # one source that sees the view: the check is made, and what it does not see gets 0
    one = view_confidence(v, [*blind, demo.scene.views[1]], unobserved=0.0)
    seen = one.observed[0, 0].numpy() > 0
    assert seen.any() and (~seen & valid).any()
    assert np.all(one.depth[0, 0].numpy()[~seen] == 0)
    assert one.depth[0, 0].numpy()[seen & valid].mean() > 0.5
