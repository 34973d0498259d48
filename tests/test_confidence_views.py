"""Source-view selection from shared points and triangulation angle; pose fallback."""

from __future__ import annotations

import numpy as np

from idnrefine.confidence.views import select_source_views
from idnrefine.demo.scene import look_at
from idnrefine.records import Scene, View


def _view(name, centre, target=(0.0, 0.0, 5.0), point_ids=None, depth=None):
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    return View(name=name, image=np.zeros((48, 64, 3), np.uint8), K=K,
                cam_from_world=look_at(np.asarray(centre, float), np.asarray(target, float)),
                point_ids=None if point_ids is None else np.asarray(point_ids), depth=depth)


def _points(n=200, seed=0):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), np.full(n, 5.0)])


def test_scores_by_shared_points_with_angle():
    pts = _points()
    all_ids = np.arange(200)
    views = [
        _view("t.png", (0, 0, 0), point_ids=all_ids),
        _view("wide.png", (0.8, 0, 0), point_ids=all_ids),          # all shared, ~9 degrees
        _view("half.png", (-0.8, 0, 0), point_ids=all_ids[:100]),   # half shared
        _view("same.png", (0, 0, 0.01), point_ids=all_ids),         # no baseline: angle ~0
        _view("none.png", (0.5, 0.5, 0), point_ids=np.zeros(0, int)),
    ]
    scene = Scene(views=views, points=pts, point_track_lengths=np.full(200, 4), point_errors=np.zeros(200))
    sel = select_source_views(scene, num=4, min_angle_deg=2.0)
    assert sel["t.png"] == ["wide.png", "half.png"]
    sel = select_source_views(scene, num=1, min_angle_deg=2.0, names=["t.png"])
    assert sel == {"t.png": ["wide.png"]}
    # the zero-baseline view only counts once the angle threshold allows it
    assert "same.png" in select_source_views(scene, num=4, min_angle_deg=0.0)["t.png"]


def test_pose_fallback_without_points():
    depth = np.full((48, 64), 5.0, np.float32)
    views = [
        _view("a.png", (0, 0, 0), depth=depth),
        _view("b.png", (0.5, 0, 0), depth=depth),
        _view("c.png", (-0.5, 0.1, 0), depth=depth),
        _view("away.png", (0, 0, 0.2), target=(0, 0, -5.0), depth=depth),   # looks backwards
        _view("same.png", (0.0, 0.0, 0.001), depth=depth),                  # no baseline
    ]
    sel = select_source_views(Scene(views=views), num=4, min_angle_deg=1.0)
    assert set(sel["a.png"]) == {"b.png", "c.png"}
    assert "away.png" not in sel["b.png"]
