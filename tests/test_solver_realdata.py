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
    """Hide 30 % of the valid depth in blobs (4 draws), refine, compare on the hidden pixels.

    Measured (defaults, depth validity as confidence), Abs Rel solver vs nearest neighbour:
    seed 0 0.0252 vs 0.0382, seed 1 0.0420 vs 0.0422, seed 2 0.0301 vs 0.0384, seed 3 0.0351 vs
    0.0420 (mean 0.0331 vs 0.0402); δ<1.25 0.987/0.955/0.977/0.960 vs 0.957/0.955/0.952/0.950.
    Seed 1's blobs fall on the chair's thin legs, where neither method has anything to go on.
    Thresholds: mean Abs Rel over the draws at most 0.9x nearest neighbour's, δ<1.25 never worse
    (0.002 slack for the tie), every pixel filled, given pixels kept within 0.5 % (median).
    """
    image = cv2.cvtColor(cv2.imread(str(tum_frame / "color.png")), cv2.COLOR_BGR2RGB).astype(np.float32)
    depth = cv2.imread(str(tum_frame / "depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 5000.0
    valid = depth > 0

    def metrics(pred, hide):
        p, g = pred[hide], depth[hide]
        ratio = np.maximum(p / g, g / p)
        return np.mean(np.abs(p - g) / g), np.mean(ratio < 1.25)

    ours, theirs = [], []
    for seed in range(4):
        hide = hide_blobs(valid, 0.3, seed=seed)
        given = np.where(hide, 0, depth).astype(np.float32)
        res = solve(given, None, image, K_TUM, (given > 0).astype(np.float32))
        assert (res.depth > 0).all()
        ours.append(metrics(res.depth, hide))
        theirs.append(metrics(nearest_fill(given), hide))
        kept = valid & ~hide
        assert np.median(np.abs(res.depth[kept] - depth[kept]) / depth[kept]) < 0.005
    ours, theirs = np.array(ours), np.array(theirs)
    assert ours[:, 0].mean() < 0.9 * theirs[:, 0].mean(), (ours, theirs)
    assert (ours[:, 1] >= theirs[:, 1] - 0.002).all(), (ours, theirs)
