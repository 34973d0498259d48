"""The demo scene: deterministic, exact, and written as a COLMAP workspace + idn ground truth."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from idnrefine import geometry
from idnrefine.demo.scene import make_demo_scene

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_deterministic_and_exact():
    a, b = make_demo_scene(3, num_views=3), make_demo_scene(3, num_views=3)
    c = make_demo_scene(4, num_views=3)
    for va, vb, vc in zip(a.scene.views, b.scene.views, c.scene.views):
        assert np.array_equal(va.image, vb.image) and np.array_equal(va.depth, vb.depth)
        assert not np.array_equal(va.depth, vc.depth)
    v0, v1 = a.scene.views[0], a.scene.views[1]
    assert (v0.gt_depth > 0).all() and v0.image.shape == (240, 320, 3)
    assert v0.image.std() > 20  # texture for stereo
    # exact depth is multi-view consistent: reproject view 0 into view 1
    t = lambda x: torch.as_tensor(np.asarray(x, np.float64))  # noqa: E731
    uv, z = geometry.reproject_depth(t(v0.gt_depth)[None, None], t(v0.K)[None],
                                     geometry.relative_pose(t(v0.cam_from_world)[None], t(v1.cam_from_world)[None]),
                                     t(v1.K)[None])
    d1, inside = geometry.sample(t(v1.gt_depth)[None, None], uv, mode="nearest")
    rel = ((z - d1).abs() / z)[inside & (d1 > 0)]
    assert torch.quantile(rel, 0.8) < 0.01  # the rest: occlusions and edges
    # normals are unit, face the camera and agree with the depth
    n = a.gt_normals[v0.name]
    assert np.allclose(np.linalg.norm(n, axis=-1), 1, atol=1e-5)
    r = np.stack([*np.meshgrid(np.arange(320), np.arange(240)), np.ones((240, 320))], -1) @ np.linalg.inv(v0.K).T
    assert ((n * r).sum(-1) < 0).all()


def test_noisy_input_and_points():
    d = make_demo_scene(0)
    for v in d.scene.views:
        valid = v.depth > 0
        assert 0.85 < valid.mean() < 0.97
        assert d.outlier_masks[v.name].sum() > 300
        assert np.median(np.abs(v.depth[valid] / v.gt_depth[valid] - 1)) < 0.01
        assert len(v.point_ids) > 100
    assert len(d.scene.points) > 300 and (d.scene.point_track_lengths >= 2).all()


def test_written_workspace_reads_back(demo_workspace):
    from idnrefine.io.colmap import read_colmap
    from idnrefine.io.posed import read_posed

    ws, gt, demo = demo_workspace
    dense = read_colmap(ws, input="dense")
    assert dense.meta["input"] == "dense" and len(dense.views) == 5
    v = dense.view("view_000.png")
    ref = demo.scene.view("view_000.png")
    assert np.array_equal(v.image, ref.image) and np.allclose(v.depth, ref.depth)
    assert np.allclose(v.K, ref.K) and np.allclose(v.cam_from_world, ref.cam_from_world, atol=1e-9)
    assert len(dense.points) == len(demo.scene.points)
    sparse = read_colmap(ws, input="sparse")
    sv = sparse.view("view_000.png")
    m = sv.depth > 0
    assert m.sum() > 100 and np.median(np.abs(sv.depth[m] / ref.gt_depth[m] - 1)) < 0.01
    g = read_posed(gt)
    assert np.abs(g.view("view_000.png").gt_depth - ref.gt_depth).max() < 1e-3
