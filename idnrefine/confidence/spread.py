"""The output's own depth spread: errors gather where the refined depth changes across a window.

The solver's confidence says how well a pixel is vouched for by its neighbours' evidence; it does
not see that a pixel lies where surfaces meet (a depth edge the fill put slightly wrong, a mix of
two surfaces in a hole, an outlier patch). The spread of log depth over a window around the pixel
does. ``spread_confidence`` turns it into a factor in (0, 1] that multiplies the solver's
confidence; it changes no depth.
"""

from __future__ import annotations

import cv2
import numpy as np


def window_size(height: int, width: int, fraction: float) -> int:
    """The odd box side, ``fraction`` of the long side, at least 3 px."""
    k = max(3, int(round(fraction * max(height, width))))
    return k if k % 2 == 1 else k + 1


def spread_confidence(depth: np.ndarray, window: float = 0.04, tau: float = 0.05) -> np.ndarray:
    """``exp(-σ / tau)``, ``σ`` the standard deviation of ``log depth`` over a box of ``window`` x
    the long side (pixels without depth ignored; 0 there).

    Args:
        depth: ``(H, W)`` depth, 0 / non-finite = missing.
        window: box side as a fraction of the long image side (0.04: 25 px at 640x480).
        tau: the log-depth spread (~ relative depth) at which the factor is 1/e.
    Returns:
        ``(H, W)`` float32 in [0, 1].
    """
    d = np.asarray(depth, np.float64)
    ok = np.isfinite(d) & (d > 0)
    ld = np.where(ok, np.log(np.where(ok, d, 1.0)), 0.0)
    h, w = d.shape
    k = window_size(h, w, window)

    def box(x: np.ndarray) -> np.ndarray:  # sums over the box; outside the image counts as missing
        return np.asarray(cv2.boxFilter(x, -1, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT))

    n = box(ok.astype(np.float64))
    s1 = box(ld)
    s2 = box(ld * ld)
    with np.errstate(divide="ignore", invalid="ignore"):
        mu = s1 / n
        var = np.maximum(s2 / n - mu * mu, 0.0)
    f = np.exp(-np.sqrt(np.nan_to_num(var)) / tau)
    return np.where(ok, f, 0.0).astype(np.float32)
