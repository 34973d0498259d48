"""Previews: colour maps, missing values, the shared depth range of the strip."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from idnrefine.io.preview import (
    colorize_confidence,
    colorize_depth,
    colorize_normal,
    depth_range,
    preview_strip,
    save_png,
    strip_range,
)


def test_colorize_depth_range_and_missing():
    d = np.tile(np.linspace(1, 5, 50, dtype=np.float32), (4, 1))
    d[0, 0] = 0
    d[0, 1] = np.nan
    d[0, 2] = 1000.0  # outlier: clamped by the 98th percentile, does not squash the rest
    rgb = colorize_depth(d)
    assert rgb.shape == (4, 50, 3) and rgb.dtype == np.uint8
    assert np.all(rgb[0, 0] == 0) and np.all(rgb[0, 1] == 0)
    assert len({tuple(c) for c in rgb[1]}) > 20  # the ramp keeps many distinct colours
    lo, hi = depth_range(d)
    assert 1.0 <= lo < 1.2 and 4.8 < hi <= 5.0
    # turbo: near is blue-ish, far is red-ish
    assert rgb[1, 0, 2] > rgb[1, 0, 0] and rgb[1, -1, 0] > rgb[1, -1, 2]
    np.testing.assert_array_equal(colorize_depth(d, 1, 5)[1:], colorize_depth(d * 1, lo=1, hi=5)[1:])
    assert np.all(colorize_depth(np.zeros((3, 3))) == 0)


def test_colorize_normal_convention():
    n = np.zeros((1, 3, 3), np.float32)
    n[0, 0] = [0, 0, -1]
    n[0, 1] = [1, 0, 0]
    rgb = colorize_normal(n)
    np.testing.assert_array_equal(rgb[0, 0], [128, 128, 0])
    np.testing.assert_array_equal(rgb[0, 1], [255, 128, 128])
    np.testing.assert_array_equal(rgb[0, 2], [0, 0, 0])  # zero vector = missing


def test_colorize_normal_is_the_rounded_map_and_blacks_out_non_finite():
    """(n + 1) / 2 * 255 rounded (float32 arithmetic: one level off at a tie at most), clamped;
    any non-finite component or a zero vector is black."""
    rng = np.random.default_rng(0)
    n = rng.normal(size=(40, 50, 3)).astype(np.float32)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    n[0, :3] = [[np.nan, 0, -1], [0, np.inf, -1], [0, 0, 0]]
    n[1, 0] = [2.0, -3.0, -1.0]  # out of range: clamped
    rgb = colorize_normal(n)
    want = np.rint(np.clip((n.astype(np.float64) + 1) * 0.5, 0, 1) * 255)
    ok = np.ones(n.shape[:2], bool)
    ok[0, :3] = False
    assert np.abs(rgb[ok].astype(int) - want[ok]).max() <= 1 and (rgb[ok] != want[ok]).mean() < 1e-3
    np.testing.assert_array_equal(rgb[0, :3], 0)
    np.testing.assert_array_equal(rgb[1, 0], [255, 0, 0])


def test_colorize_depth_clamps_and_blacks_out_missing():
    d = np.array([[0.5, 1.0, 1.5, 2.0, 2.5, 0.0, np.nan, np.inf, -1.0]], np.float32)
    rgb = colorize_depth(d, 1.0, 2.0)
    turbo = cv2.applyColorMap(np.uint8([[0, 0, 128, 255, 255]]), cv2.COLORMAP_TURBO)[0, :, ::-1]
    np.testing.assert_array_equal(rgb[0, :5], turbo)  # below lo = lo, above hi = hi, 1.5 -> 128 (tie: even)
    np.testing.assert_array_equal(rgb[0, 5:], 0)


def test_colorize_confidence():
    c = np.array([[0, 0.5, 1, np.nan, 2]], np.float32)
    g = colorize_confidence(c)
    np.testing.assert_array_equal(g[0, :, 0], [0, 128, 255, 0, 255])
    assert np.all(g[..., 0] == g[..., 2])


def test_strip_uses_one_depth_range():
    h, w = 8, 10
    depth = np.full((h, w), 2.0, np.float32)
    depth[:, 5:] = 4.0
    inp = np.full((h, w), 4.0, np.float32)  # alone it would map to the bottom of its own range
    img = np.full((h, w, 3), 7, np.uint8)
    s = preview_strip(img, inp, depth, np.tile(np.float32([0, 0, -1]), (h, w, 1)), np.ones((h, w), np.float32))
    assert s.shape == (h, 5 * w, 3)
    np.testing.assert_array_equal(s[:, :w], img)
    np.testing.assert_array_equal(s[:, w:2 * w][0, 0], s[:, 2 * w:3 * w][0, -1])  # 4 m == 4 m
    assert not np.array_equal(s[:, w:2 * w][0, 0], s[:, 2 * w:3 * w][0, 0])
    np.testing.assert_array_equal(s[:, 4 * w:], 255)
    s2 = preview_strip(None, None, depth, np.zeros((h, w, 3)), np.zeros((h, w)))
    assert np.all(s2[:, :2 * w] == 0)
    with pytest.raises(ValueError):
        preview_strip(np.zeros((3, 3, 3), np.uint8), None, depth, np.zeros((h, w, 3)), np.zeros((h, w)))


def test_strip_is_scaled_to_max_width_and_reuses_panels():
    h, w = 40, 100
    depth = np.full((h, w), 2.0, np.float32)
    img = np.full((h, w, 3), 50, np.uint8)
    normal = np.tile(np.float32([0, 0, -1]), (h, w, 1))
    full = preview_strip(img, None, depth, normal, np.ones((h, w), np.float32))
    small = preview_strip(img, None, depth, normal, np.ones((h, w), np.float32), max_width=250)
    assert full.shape == (h, 500, 3) and small.shape == (20, 250, 3)
    np.testing.assert_array_equal(small[:, :50], 50)  # area averaging of a flat panel keeps it
    same = preview_strip(img, None, depth, normal, np.ones((h, w), np.float32), max_width=500)
    np.testing.assert_array_equal(same, full)
    red = np.zeros((h, w, 3), np.uint8)
    red[..., 0] = 255
    s = preview_strip(img, None, depth, normal, np.ones((h, w), np.float32), coloured=(red, red, red))
    np.testing.assert_array_equal(s[:, 2 * w:, 0], 255)
    # the caller's range (the one its coloured panels used) is the strip's own default
    given = preview_strip(img, None, depth, normal, np.ones((h, w), np.float32), rng=strip_range(depth, None))
    np.testing.assert_array_equal(given, full)


def test_strip_range_falls_back_to_the_input_depth():
    depth_in = np.linspace(1.0, 3.0, 100).reshape(10, 10)
    assert strip_range(np.zeros((10, 10)), depth_in) == depth_range(depth_in)
    assert strip_range(None, None) == (0.0, 1.0)


def test_save_png_rgb_order(tmp_path):
    rgb = np.zeros((2, 2, 3), np.uint8)
    rgb[..., 0] = 255
    save_png(tmp_path / "p.png", rgb)
    back = cv2.imread(str(tmp_path / "p.png"))
    assert back[0, 0, 2] == 255 and back[0, 0, 0] == 0
    assert [p.name for p in tmp_path.iterdir()] == ["p.png"]


def test_sparse_input_depth_is_drawn_as_visible_dots():
    d = np.zeros((50, 60), np.float32)
    d[10, 10], d[30, 40] = 2.0, 3.0
    normal = np.zeros((50, 60, 3), np.float32)
    normal[..., 2] = -1
    strip = preview_strip(None, d, np.full((50, 60), 2.5, np.float32), normal, np.ones((50, 60), np.float32))
    panel = strip[:, 60:120]
    assert (panel.sum(-1) > 0).sum() == 50  # two 5x5 dots
    assert (panel[12, 12] == panel[10, 10]).all() and (panel[32, 42] == panel[30, 40]).all()
    assert not (panel[10, 10] == panel[30, 40]).all()
