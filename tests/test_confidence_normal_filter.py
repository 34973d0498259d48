"""``confidence.normal_filter``: untrusted output normals are averaged within image regions."""

from __future__ import annotations

import numpy as np
import pytest

from idnrefine.confidence.normal_filter import filter_normals, guided_average
from idnrefine.errors import IdnError
from idnrefine.options import COLMAP_CONSISTENCY, MVS_CONSISTENCY, ConsistencyOptions

K = np.array([[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]])


def _angles(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1, 1)))


def _unit(v: np.ndarray) -> np.ndarray:
    return (v / np.linalg.norm(v, axis=-1, keepdims=True)).astype(np.float32)


def _rays(h: int, w: int) -> np.ndarray:
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    return np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(u.shape)], -1)


def _noisy(n0: np.ndarray, deg: float, seed: int = 0) -> np.ndarray:
    """``n0`` tilted by random offsets of about ``deg`` degrees, pixel by pixel, facing the camera."""
    rng = np.random.default_rng(seed)
    n = _unit(n0 + np.tan(np.radians(deg)) * rng.standard_normal(n0.shape))
    return np.where(((n * _rays(*n0.shape[:2])).sum(-1) > 0)[..., None], -n, n)


def _two_planes(h: int = 96, w: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """Normals of a left and a right plane meeting at column w/2, and an image with an edge there."""
    n = np.empty((h, w, 3), np.float32)
    n[:, : w // 2] = _unit(np.array([0.5, 0.0, -1.0]))
    n[:, w // 2 :] = _unit(np.array([-0.5, 0.2, -1.0]))
    img = np.full((h, w, 3), 60, np.uint8)
    img[:, w // 2 :] = 190
    return n, img


def test_a_plane_s_pixel_noise_is_averaged_away():
    n0, img = _two_planes()
    noisy = _noisy(n0, 20.0)
    ones = np.ones(n0.shape[:2], np.float32)
    out = filter_normals(noisy, img, K, trust=0 * ones, weight=ones, window=0.15)  # a 19 px box
    inner = np.s_[:, list(range(10, 54)) + list(range(74, 118))]  # beyond half a box from the edge
    before, after = _angles(noisy, n0)[inner], _angles(out, n0)[inner]
    assert np.median(before) > 15 and np.median(after) < 3
    np.testing.assert_allclose(np.linalg.norm(out, axis=-1), 1.0, atol=1e-5)
    assert out.dtype == np.float32 and out.shape == n0.shape


def test_the_average_stops_at_the_image_edge():
    n0, img = _two_planes()
    ones = np.ones(n0.shape[:2], np.float32)
    out = filter_normals(n0, img, K, trust=0 * ones, weight=ones, window=0.1)  # a 13 px box
    err = _angles(out, n0)
    assert err[:, :60].max() < 3 and err[:, 68:].max() < 3  # the planes keep their normals up to the edge
    blind = filter_normals(n0, np.full_like(img, 120), K, trust=0 * ones, weight=ones, window=0.1)
    assert _angles(blind, n0)[:, 60:68].mean() > 3 * err[:, 60:68].mean()  # without the edge, the two mix


def test_trusted_normals_keep_their_direction():
    n0, img = _two_planes()
    noisy = _noisy(n0, 20.0)
    ones = np.ones(n0.shape[:2], np.float32)
    kept = filter_normals(noisy, img, K, trust=ones, weight=ones)
    np.testing.assert_allclose(kept, noisy, atol=1e-5)
    half = filter_normals(noisy, img, K, trust=0.5 * ones, weight=ones)
    avg = filter_normals(noisy, img, K, trust=0 * ones, weight=ones)
    np.testing.assert_allclose(half, _unit(0.5 * noisy + 0.5 * avg), atol=1e-5)


def test_weights_let_good_normals_speak_for_their_neighbours():
    n0, img = _two_planes()
    noisy = _noisy(n0, 30.0)
    good = np.zeros(n0.shape[:2], bool)
    good[::4, ::4] = True
    noisy[good] = n0[good]
    w = np.where(good, 1.0, 0.0).astype(np.float32)
    ones = np.ones_like(w)
    weighted = filter_normals(noisy, img, K, trust=0 * w, weight=w, window=0.15)
    plain = filter_normals(noisy, img, K, trust=0 * w, weight=ones, window=0.15)
    inner = np.s_[:, 10:54]
    assert np.median(_angles(weighted, n0)[inner]) < 0.5 * np.median(_angles(plain, n0)[inner])


def test_results_face_the_camera():
    n0, img = _two_planes()
    ones = np.ones(n0.shape[:2], np.float32)
    out = filter_normals(_noisy(n0, 60.0, seed=3), img, K, trust=0 * ones, weight=ones)
    assert ((out * _rays(96, 128)).sum(-1) <= 0).all()


@pytest.mark.parametrize("k", [3, 17, 41])
def test_guided_average_of_a_constant_is_the_constant(k):
    rng = np.random.default_rng(1)
    guide = rng.random((60, 80)).astype(np.float32)
    vals = np.stack([np.full((60, 80), 0.3), np.full((60, 80), -2.0)]).astype(np.float32)
    w = rng.random((60, 80)).astype(np.float32) + 0.1
    np.testing.assert_allclose(guided_average(guide, vals, w, k, 1e-2), vals, rtol=1e-4, atol=1e-5)


def test_options_default_and_check():
    assert COLMAP_CONSISTENCY.normal_window == MVS_CONSISTENCY.normal_window == 0.027
    ConsistencyOptions(normal_window=0.0).check()  # 0 switches it off
    with pytest.raises(IdnError, match="normal-window"):
        ConsistencyOptions(normal_window=-0.1).check()
    with pytest.raises(IdnError, match="normal-eps"):
        ConsistencyOptions(normal_eps=0.0).check()


def test_refine_view_filters_only_the_normals():
    from idnrefine.records import View
    from idnrefine.refine import refine_view

    h, w = 48, 64
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    rng = np.random.default_rng(2)
    depth = (2.0 + 0.01 * u + 0.02 * rng.standard_normal((h, w))).astype(np.float32)  # a noisy slanted plane
    image = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    Kv = np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])
    view = View(name="v.png", image=image, K=Kv, cam_from_world=np.eye(4), depth=depth)
    off = refine_view(view, [], consistency=ConsistencyOptions(normal_window=0.0), geometric=False)
    on = refine_view(view, [], consistency=ConsistencyOptions(), geometric=False)
    np.testing.assert_array_equal(on.depth, off.depth)
    np.testing.assert_array_equal(on.confidence, off.confidence)
    expect = filter_normals(off.normal, image, Kv, off.confidence_normal, off.confidence)
    np.testing.assert_allclose(on.normal, expect, atol=1e-6)
    assert not np.allclose(on.normal, off.normal, atol=1e-3)
