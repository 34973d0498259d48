"""The paper's metrics against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from idnrefine.evaluation.evaluate import format_table
from idnrefine.evaluation.metrics import aggregate, depth_metrics, evaluate_view, normal_metrics


def test_depth_metrics_by_hand():
    gt = np.array([[1.0, 2.0], [4.0, 0.0]])
    pred = np.array([[1.5, 2.0], [0.0, 3.0]])  # one pixel missing, one without gt
    m = depth_metrics(pred, gt)
    # evaluated pixels: (1.5 vs 1), (2 vs 2)
    assert m["abs_rel"] == pytest.approx((0.5 / 1 + 0) / 2)
    assert m["abs_diff"] == pytest.approx(0.25)
    assert m["sq_rel"] == pytest.approx((0.25 / 1) / 2)
    assert m["rmse"] == pytest.approx(math.sqrt(0.25 / 2))
    assert m["rmse_log"] == pytest.approx(math.sqrt(math.log(1.5) ** 2 / 2))
    assert m["delta1"] == pytest.approx(0.5)   # 1.5 >= 1.25
    assert m["delta2"] == pytest.approx(1.0)   # 1.5 < 1.5625
    assert m["completeness"] == pytest.approx(2 / 3)
    assert m["pixels"] == 2


def test_median_alignment_and_empty():
    gt = np.array([[1.0, 2.0, 3.0]])
    m = depth_metrics(gt * 7, gt, align=True)
    assert m["abs_rel"] == pytest.approx(0) and m["scale"] == pytest.approx(1 / 7)
    assert depth_metrics(gt * 7, gt)["abs_rel"] == pytest.approx(6)
    e = depth_metrics(np.zeros((2, 2)), np.ones((2, 2)))
    assert e["completeness"] == 0 and math.isnan(e["abs_rel"])


def test_normal_metrics_by_hand():
    z = np.array([0.0, 0.0, -1.0])
    def tilt(deg):
        r = math.radians(deg)
        return np.array([math.sin(r), 0.0, -math.cos(r)])
    gt = np.tile(z, (1, 4, 1))
    pred = np.stack([tilt(5), tilt(15), tilt(25), tilt(40)])[None]
    m = normal_metrics(pred, gt)
    assert m["normal_mean"] == pytest.approx(21.25, abs=1e-6)
    assert m["normal_median"] == pytest.approx(20.0, abs=1e-6)
    assert m["normal_11"] == pytest.approx(25.0)
    assert m["normal_22"] == pytest.approx(50.0)
    assert m["normal_30"] == pytest.approx(75.0)


def test_normals_from_gt_depth_on_a_plane():
    K = np.array([[50.0, 0, 15.5], [0, 50.0, 11.5], [0, 0, 1]])
    v, u = np.mgrid[0:24, 0:32]
    # plane z = 2 + 0.01 u in pixel terms: slanted; depth from the plane n.X = c
    n = np.array([0.3, 0.0, -1.0]) / np.linalg.norm([0.3, 0.0, -1.0])
    r = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    depth = (-2.0 / (r @ n)).astype(np.float32)
    pred_n = np.broadcast_to(n, (24, 32, 3)).copy()
    m = evaluate_view(depth, depth, K=K, pred_normal=pred_n)
    assert m["abs_rel"] == 0 and m["normal_mean"] < 0.01


def test_aggregate_weights_by_pixels_and_table():
    rows = [{"abs_rel": 0.1, "completeness": 1.0, "pixels": 100.0}, {"abs_rel": 0.4, "completeness": 0.5, "pixels": 300.0}]
    a = aggregate(rows)
    assert a["abs_rel"] == pytest.approx((10 + 120) / 400)
    assert a["completeness"] == pytest.approx(0.75) and a["views"] == 2
    text = format_table({"mean": a})
    assert "AbsRel" in text and "0.3250" in text
