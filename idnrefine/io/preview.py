"""Colourised previews and the side-by-side strip.

- Depth: the turbo colour map (OpenCV's ``COLORMAP_TURBO``) over a robust range, by default the
  2nd-98th percentiles of the valid depth; near = blue, far = red; missing depth is black.
- Normals (camera frame, facing the camera, so ``n_z < 0``): ``RGB = (n + 1) / 2``. Red grows
  with ``n_x`` (surface facing right in the image), green with ``n_y`` (facing down), and a
  surface that faces the camera straight on, ``n = (0, 0, -1)``, is ``(128, 128, 0)`` olive;
  missing normals (zero vector) are black.
- Confidence: grey, 0 = black, 1 = white.

The strip is ``image | input depth | depth | normal | confidence``, the two depths sharing ONE
range (that of the output depth, else of the input) so that their colours compare.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from idnrefine.errors import IdnError
from idnrefine.io.atomic import write_bytes_atomic
from idnrefine.io.maps import PNG_FILTER

PERCENTILES = (2.0, 98.0)


def depth_range(depth: np.ndarray | None) -> tuple[float, float] | None:
    """The robust (2nd, 98th percentile) range of the valid depth, or None if there is none."""
    if depth is None:
        return None
    d = np.asarray(depth, dtype=np.float64)
    valid = d[np.isfinite(d) & (d > 0)]
    if valid.size == 0:
        return None
    lo, hi = np.percentile(valid, PERCENTILES)
    return float(lo), float(hi)


def colorize_depth(depth: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """``(H, W)`` depth -> ``(H, W, 3)`` uint8 RGB (turbo; missing black).

    ``lo``/``hi`` default to the 2nd/98th percentiles of the valid depth; values outside are
    clamped.
    """
    d = np.asarray(depth)
    valid = np.isfinite(d) & (d > 0)
    if lo is None or hi is None:
        r = depth_range(d) or (0.0, 1.0)
        lo = r[0] if lo is None else lo
        hi = r[1] if hi is None else hi
    span = hi - lo if hi > lo else 1.0
    # OpenCV's saturating scale-and-round to 8 bits (NaN -> 0, masked below): 4 -> 2.5 ms a
    # 640x480 preview against numpy in float64
    t = cv2.convertScaleAbs(np.ascontiguousarray(d, np.float64), alpha=255.0 / span, beta=-255.0 * lo / span)
    t = np.where(d > lo, t, np.uint8(0))  # convertScaleAbs folds values below lo back up (|x|)
    rgb = cv2.cvtColor(cv2.applyColorMap(t, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    rgb[~valid] = 0
    return rgb


def colorize_normal(normal: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` camera-frame normals -> ``(H, W, 3)`` uint8, ``(n + 1) / 2``; missing black."""
    # float32, a squared norm (finite only where every component is) and OpenCV's saturating
    # scale-and-round: the float64 version with np.linalg.norm took 22 ms of a 640x480 view's
    # writing, this one 2.5 (a few values at a rounding tie differ by one level)
    n = np.ascontiguousarray(normal, dtype=np.float32)
    h, w = n.shape[:2]
    sq = np.einsum("...i,...i->...", n, n)
    valid = np.isfinite(sq) & (sq > np.float32(1e-12))
    flat = n.reshape(h, w * 3)
    rgb = cv2.addWeighted(flat, 127.5, flat, 0.0, 127.5, dtype=cv2.CV_8U).reshape(h, w, 3)
    rgb[~valid] = 0
    return rgb


def colorize_confidence(conf: np.ndarray) -> np.ndarray:
    """``(H, W)`` confidence in [0, 1] -> ``(H, W, 3)`` uint8 grey (non-finite = black)."""
    c = np.asarray(conf, dtype=np.float64)
    g = np.rint(np.clip(np.where(np.isfinite(c), c, 0.0), 0.0, 1.0) * 255).astype(np.uint8)
    return np.repeat(g[..., None], 3, axis=-1)


#: the strip is an overview next to the full-size single-map previews: wider strips are scaled
#: down (encoding a 5-panel 640x480 strip at full size took longer than the three single previews)
STRIP_MAX_WIDTH = 2000


def strip_range(depth: np.ndarray | None, input_depth: np.ndarray | None) -> tuple[float, float]:
    """The one depth range of a view's previews: robust range of ``depth``, else of ``input_depth``."""
    return depth_range(depth) or depth_range(input_depth) or (0.0, 1.0)


def preview_strip(
    image: np.ndarray | None,
    input_depth: np.ndarray | None,
    depth: np.ndarray,
    normal: np.ndarray,
    confidence: np.ndarray,
    *,
    max_width: int | None = None,
    coloured: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    rng: tuple[float, float] | None = None,
) -> np.ndarray:
    """``image | input depth | depth | normal | confidence`` -> ``(H, 5W, 3)`` uint8.

    Both depths use the same range (:func:`strip_range`, or ``rng`` where the caller has it). A
    missing image or input depth is a black panel. All inputs must share ``(H, W)``.
    ``max_width`` scales the strip down (area averaging) to at most that width;
    ``coloured`` passes the already colourised depth, normal and confidence panels (the depth
    coloured with the same range).
    """
    h, w = np.shape(depth)[:2]
    black = np.zeros((h, w, 3), np.uint8)
    rng = rng or strip_range(depth, input_depth)
    if coloured is None:
        coloured = (colorize_depth(depth, *rng), colorize_normal(normal), colorize_confidence(confidence))
    panels = [
        black if image is None else np.asarray(image, np.uint8),
        black if input_depth is None else _visible(colorize_depth(input_depth, *rng), input_depth),
        *coloured,
    ]
    for p in panels:
        if p.shape[:2] != (h, w):
            raise ValueError(f"preview panels must all be {w}x{h}, got {p.shape[1]}x{p.shape[0]}")
    strip = np.concatenate(panels, axis=1)
    if max_width is not None and strip.shape[1] > max_width:
        s = max_width / strip.shape[1]
        strip = cv2.resize(strip, (max_width, max(1, round(h * s))), interpolation=cv2.INTER_AREA)
    return strip


def _visible(panel: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Sparse input (SfM points: ~0.1 % of pixels) is invisible at 1 px: draw points as 5x5 dots."""
    d = np.nan_to_num(np.asarray(depth, np.float32))
    valid = d > 0
    if valid.mean() >= 0.05 or not valid.any():
        return panel
    grown = cv2.dilate(valid.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    # each dot takes the colour of its nearest point
    hole = (~valid).astype(np.uint8)
    labels = cv2.distanceTransformWithLabels(hole, cv2.DIST_L2, 3, labelType=cv2.DIST_LABEL_PIXEL)[1]
    idx = np.asarray(labels, dtype=np.intp)  # an index array (the stubs type the labels loosely)
    ys, xs = np.nonzero(valid)
    lut = np.zeros((idx.max() + 1, 3), np.uint8)
    lut[idx[ys, xs]] = panel[ys, xs]
    out = panel.copy()
    out[grown] = lut[idx[grown]]
    return out


#: zlib level 1 (previews are looked at, not archived: 3x faster than the default 3 for ~10 % more
#: bytes) and one row filter, "up", instead of libpng's per-row trial of all five, which cost more
#: than the deflate: 640x480 previews 30-45 % faster for 0-6 % more bytes. An OpenCV without the
#: flag keeps libpng's choice.
PNG_PREVIEW = [cv2.IMWRITE_PNG_COMPRESSION, 1] + (
    [] if PNG_FILTER is None else [PNG_FILTER, int(cv2.IMWRITE_PNG_FILTER_UP)]
)


def save_png(path: str | Path, rgb: np.ndarray) -> Path:
    """Write an ``(H, W, 3)`` uint8 RGB (or ``(H, W)`` grey) image as PNG, atomically."""
    a = np.asarray(rgb)
    if a.dtype != np.uint8:
        raise ValueError(f"save_png wants uint8, got {a.dtype}")
    bgr = a[..., ::-1] if a.ndim == 3 else a
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(bgr), PNG_PREVIEW)
    if not ok:
        raise IdnError("PNG encoding failed", path)
    return write_bytes_atomic(path, buf.tobytes())
