"""Analytic planar scenes with exact depth and normals, for solver tests."""

from __future__ import annotations

import numpy as np


def intrinsics(h: int, w: int, f: float = 200.0) -> np.ndarray:
    return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]], dtype=np.float64)


def plane_maps(K: np.ndarray, h: int, w: int, normal, offset: float) -> tuple[np.ndarray, np.ndarray]:
    """Depth and normal of the plane ``n . P + offset = 0`` (``n`` facing the camera, offset > 0)."""
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    r = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    depth = -offset / (r @ n)
    return depth, np.broadcast_to(n, (h, w, 3)).copy()


def four_planes(size: int = 200, f: float = 200.0, seed: int = 0):
    """The paper's proof of concept: four size/2 x size/2 regions, each a plane of another slant.

    Returns image (H,W,3) float RGB 0-255, K, depth (H,W), normal (H,W,3), region labels (H,W).
    """
    rng = np.random.default_rng(seed)
    K = intrinsics(size, size, f)
    normals = [(0.0, 0.0, -1.0), (0.4, 0.0, -1.0), (0.0, -0.5, -1.0), (-0.3, 0.3, -1.0)]
    offsets = [2.0, 2.5, 3.0, 2.2]
    colours = np.array([[200, 60, 60], [60, 200, 60], [60, 60, 200], [200, 200, 60]], dtype=np.float64)
    half = size // 2
    labels = np.zeros((size, size), dtype=np.int64)
    labels[:half, half:] = 1
    labels[half:, :half] = 2
    labels[half:, half:] = 3
    depth = np.zeros((size, size))
    normal = np.zeros((size, size, 3))
    for i in range(4):
        d, n = plane_maps(K, size, size, normals[i], offsets[i])
        m = labels == i
        depth[m] = d[m]
        normal[m] = n[m]
    image = colours[labels] + rng.normal(0, 3, (size, size, 3))
    return image.clip(0, 255), K, depth, normal, labels


def corrupt(depth: np.ndarray, normal: np.ndarray, p: float, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Replace a share ``p`` of depths and normals by random values (the paper's proof of concept).

    Depths uniform in [0.5 min, 1.5 max], normals random facing the camera. Returns the corrupted
    depth, normal and the bool mask of corrupted pixels.
    """
    rng = np.random.default_rng(seed)
    mask = rng.random(depth.shape) < p
    d = depth.copy()
    d[mask] = rng.uniform(depth.min() * 0.5, depth.max() * 1.5, mask.sum())
    n = normal.copy()
    rn = rng.normal(size=(mask.sum(), 3))
    rn[:, 2] = -np.abs(rn[:, 2])
    n[mask] = rn / np.linalg.norm(rn, axis=1, keepdims=True)
    return d, n, mask
