"""The solver on real sensor depth: ../shared/data/tum-frame (skipped where absent)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from idnrefine.solver import solve

#: freiburg3 intrinsics (the frame's own README)
K_TUM = np.array([[535.4, 0, 320.1], [0, 539.2, 247.6], [0, 0, 1]])


def hide_blobs(valid: np.ndarray, fraction: float, seed: int) -> np.ndarray:
    """Discs of radius 10–40 px over ``fraction`` of the valid pixels."""
    rng = np.random.default_rng(seed)
    h, w = valid.shape
    hide = np.zeros((h, w), np.uint8)
    while (hide.astype(bool) & valid).sum() < fraction * valid.sum():
        cy, cx, r = int(rng.integers(0, h)), int(rng.integers(0, w)), int(rng.integers(10, 40))
        cv2.circle(hide, (cx, cy), r, 1, -1)
    return hide.astype(bool) & valid


def nearest_fill(depth: np.ndarray) -> np.ndarray:
    from scipy.ndimage import distance_transform_edt

    idx = distance_transform_edt(depth <= 0, return_distances=False, return_indices=True)
    return depth[idx[0], idx[1]]


@pytest.mark.realdata
@pytest.mark.slow
def test_tum_hidden_blobs_beat_nearest_neighbour(tum_frame):
    """Hide 30 % of the valid depth in blobs, refine, compare on the hidden pixels.

    Measured (seed 0, defaults, depth validity as confidence): Abs Rel 0.026 vs 0.038 for
    nearest-neighbour filling, median 0.0076 vs 0.0091, δ<1.05 0.90 vs 0.85; every pixel filled.
    Thresholds: the solver's Abs Rel at most 0.8x nearest-neighbour's and its δ<1.05 higher.
    """
    image = cv2.cvtColor(cv2.imread(str(tum_frame / "color.png")), cv2.COLOR_BGR2RGB).astype(np.float32)
    depth = cv2.imread(str(tum_frame / "depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 5000.0
    valid = depth > 0
    hide = hide_blobs(valid, 0.3, seed=0)
    given = np.where(hide, 0, depth).astype(np.float32)
    res = solve(given, None, image, K_TUM, (given > 0).astype(np.float32))
    nn = nearest_fill(given)
    assert (res.depth > 0).all()

    def metrics(pred):
        p, g = pred[hide], depth[hide]
        ratio = np.maximum(p / g, g / p)
        return np.mean(np.abs(p - g) / g), np.mean(ratio < 1.05)

    absrel, d105 = metrics(res.depth)
    nn_absrel, nn_d105 = metrics(nn)
    assert absrel < 0.8 * nn_absrel, (absrel, nn_absrel)
    assert d105 > nn_d105, (d105, nn_d105)
    # the pixels that were given are kept close to their measurement
    kept = valid & ~hide
    assert np.median(np.abs(res.depth[kept] - depth[kept]) / depth[kept]) < 0.005
