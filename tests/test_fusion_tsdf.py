"""TSDF fusion: the demo room's exact depth gives a non-empty mesh inside the room."""

from __future__ import annotations

import numpy as np
import pytest

from idnrefine.errors import IdnError
from idnrefine.fusion.tsdf import choose_params, fuse_scene

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def exact_scene():
    from idnrefine.demo.scene import make_demo_scene

    demo = make_demo_scene(0)
    for v in demo.scene.views:
        v.depth = v.gt_depth.copy()
        v.confidence = np.ones_like(v.depth)
    return demo.scene


def test_demo_mesh_is_inside_the_room(exact_scene):
    mesh, cloud, p = fuse_scene(exact_scene, device="cpu")
    V = np.asarray(mesh.vertices)
    assert len(mesh.triangles) > 10000 and len(cloud.points) > 1000
    m = 2 * p.voxel_size
    assert V[:, 0].min() > -2.2 - m and V[:, 0].max() < 2.2 + m
    assert V[:, 1].min() > -1.2 - m and V[:, 1].max() < 1.0 + m
    assert V[:, 2].max() < 5.0 + m
    # the floor (y = 1) is there: many vertices within a voxel of it
    assert np.mean(np.abs(V[:, 1] - 1.0) < p.voxel_size) > 0.05
    colors = np.asarray(mesh.vertex_colors)
    assert colors.shape == V.shape and colors.std() > 0.05


def test_params_follow_the_scene_scale(exact_scene):
    p1 = choose_params(exact_scene)
    for v in exact_scene.views:
        v.depth = v.depth * 10
        v.cam_from_world = v.cam_from_world.copy()
        v.cam_from_world[:3, 3] *= 10
    try:
        p10 = choose_params(exact_scene)
    finally:
        for v in exact_scene.views:
            v.depth = v.depth / 10
            v.cam_from_world[:3, 3] /= 10
    assert p10.voxel_size == pytest.approx(10 * p1.voxel_size, rel=1e-3)
    assert p10.max_depth == pytest.approx(10 * p1.max_depth, rel=1e-3)
    assert 0.005 < p1.voxel_size < 0.05


def test_min_confidence_can_leave_nothing(exact_scene):
    saved = [v.confidence for v in exact_scene.views]
    for v in exact_scene.views:
        v.confidence = np.zeros_like(v.depth)
    try:
        with pytest.raises(IdnError):
            fuse_scene(exact_scene, min_confidence=0.5, device="cpu")
    finally:
        for v, c in zip(exact_scene.views, saved):
            v.confidence = c
