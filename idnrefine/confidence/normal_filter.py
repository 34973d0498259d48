"""The output's normals, filtered where the solver does not trust them.

On real stereo the solver's normals are noisy pixel to pixel: a 1 % depth error tilts a plane fitted
over a few pixels by tens of degrees, and the solver's normal confidence is low almost everywhere
there. Those normals are replaced by a confidence-weighted, image-guided average over their
neighbourhood (He et al.'s guided filter with the grey image as guide, so the average stops at
image edges); a normal the solver trusts keeps its own direction in proportion to that trust. The
depth is not changed.
"""

from __future__ import annotations

import cv2
import numpy as np

from idnrefine.confidence.spread import window_size


def _box(x: np.ndarray, k: int) -> np.ndarray:
    """Box mean of a ``(H, W)`` map or of each of a ``(C, H, W)`` stack's maps."""
    if x.ndim == 3:
        return np.stack([_box(c, k) for c in x])
    return np.asarray(cv2.boxFilter(x, -1, (k, k), normalize=True, borderType=cv2.BORDER_REFLECT))


def guided_average(guide: np.ndarray, values: np.ndarray, weight: np.ndarray, k: int, eps: float) -> np.ndarray:
    """Weighted guided filter ``GF(w v) / GF(w)`` of each map of ``values``, by He and Sun's fast
    guided filter (arXiv:1505.00996): the linear coefficients on a grid ``s = k // 4`` times
    coarser, where the box is about 5 px, brought back bilinearly and applied to the full-size guide.

    Args:
        guide: ``(H, W)`` grey image in [0, 1].
        values: ``(C, H, W)``.
        weight: ``(H, W)`` non-negative weights.
        k: box side in full-size pixels (odd), ``eps``: the filter's regulariser (in the guide's
            units squared).
    Returns:
        ``(C, H, W)`` float32.
    """
    # float32 throughout: the guide's local variance is in [0, 1/4] against eps ~1e-2, so its
    # rounding (~1e-7) is far below what the filter resolves. Channel-first, so that each
    # operation with an (H, W) map runs over contiguous memory.
    g = np.asarray(guide, np.float32)
    h, w_ = g.shape
    w = np.asarray(weight, np.float32)
    p = np.concatenate([np.asarray(values, np.float32) * w, w[None]])
    s = max(1, k // 4)
    if s > 1:
        lo = (max(1, round(w_ / s)), max(1, round(h / s)))
        gl = cv2.resize(g, lo, interpolation=cv2.INTER_AREA)
        pl = np.stack([cv2.resize(c, lo, interpolation=cv2.INTER_AREA) for c in p])
        kl = max(3, int(round(k / s)) | 1)
    else:
        gl, pl, kl = g, p, k
    mg = _box(gl, kl)
    inv_var = 1.0 / (np.maximum(_box(gl * gl, kl) - mg * mg, 0.0) + np.float32(eps))
    mp = _box(pl, kl)
    a = (_box(gl * pl, kl) - mg * mp) * inv_var
    ma, mb = _box(a, kl), _box(mp - a * mg, kl)
    if s > 1:
        ma = np.stack([cv2.resize(c, (w_, h), interpolation=cv2.INTER_LINEAR) for c in ma])
        mb = np.stack([cv2.resize(c, (w_, h), interpolation=cv2.INTER_LINEAR) for c in mb])
    q = ma * g + mb
    # GF(w) of positive weights can undershoot across a strong edge: keep it positive
    return q[:-1] / np.maximum(q[-1], np.float32(1e-6))


def _unit(v: np.ndarray) -> np.ndarray:
    """``(3, H, W)`` vectors scaled to unit length (zero stays zero)."""
    return v / np.maximum(np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]), np.float32(1e-6))


def filter_normals(
    normal: np.ndarray,
    image: np.ndarray,
    K: np.ndarray,
    trust: np.ndarray,
    weight: np.ndarray,
    window: float = 0.027,
    eps: float = 1e-2,
) -> np.ndarray:
    """``unit(trust * n + (1 - trust) * unit(GF_w(n)))``, facing the camera.

    Args:
        normal: ``(H, W, 3)`` unit normals (camera frame, facing the camera).
        image: ``(H, W, 3)`` uint8 RGB or ``(H, W)`` grey (0-255), the filter's guide.
        K: ``(3, 3)`` intrinsics (to keep the result facing the camera).
        trust: ``(H, W)`` in [0, 1], how far a normal keeps its own direction (the solver's
            normal confidence).
        weight: ``(H, W)`` non-negative, each normal's weight in its neighbours' averages (the
            solver's depth confidence: a normal on well-supported depth counts more).
        window: box side as a fraction of the long image side (0.027: 17 px at 640x480).
        eps: guided-filter regulariser, grey levels in [0, 1] (1e-2: edges of ~0.1 stop it).
    Returns:
        ``(H, W, 3)`` float32 unit normals.
    """
    img = np.asarray(image)
    grey = img if img.ndim == 2 else cv2.cvtColor(np.ascontiguousarray(img, np.uint8), cv2.COLOR_RGB2GRAY)
    h, w = grey.shape
    k = window_size(h, w, window)
    n = np.ascontiguousarray(np.moveaxis(np.asarray(normal, np.float32), -1, 0))
    wt = np.asarray(weight, np.float32) + np.float32(1e-3)  # a view trusted nowhere still averages
    avg = guided_average(grey.astype(np.float32) / np.float32(255.0), n, wt, k, eps)
    t = np.clip(np.asarray(trust, np.float32), 0.0, 1.0)
    out = _unit(avg)
    out += t * (n - out)
    out = _unit(out)
    # the average of facing normals faces the camera unless the filter's linear model overshoots
    Ki = np.linalg.inv(np.asarray(K, np.float64)).astype(np.float32)
    u = np.arange(w, dtype=np.float32)[None, :]
    v = np.arange(h, dtype=np.float32)[:, None]
    dot = out[0] * (Ki[0, 0] * u + Ki[0, 1] * v + Ki[0, 2]) + out[1] * (Ki[1, 1] * v + Ki[1, 2]) + out[2]
    out *= np.where(dot > 0, np.float32(-1.0), np.float32(1.0))
    return np.ascontiguousarray(np.moveaxis(out, 0, -1))
