"""The image's local texture: stereo depth where the image has none is a guess.

A matcher (SGBM, PatchMatch, a plane sweep) finds depth by comparing patches; on a white wall every
patch matches every other, and what comes back is the matcher's smoothness term or speckle, at any
depth. Such depth is often consistent across views too (the views' guesses drift alike), so the
geometric check does not catch it. ``texture_confidence`` says how much a patch can be matched at
all: ``v / (v + sigma^2)``, ``v`` the variance of the grey image over a small window, so grey noise
of ``sigma`` levels is worth one half. It multiplies the input's confidence before the solve; the
solver then fills texture-less areas from the planes of the textured pixels around them (the
planar prior's role, as in ACMP). Sparse input (SfM points: triangulated features, not a
dense matcher's output) keeps its confidence (``refine._confidence``).
"""

from __future__ import annotations

import cv2
import numpy as np


def texture_confidence(image: np.ndarray, window: int = 7, sigma: float = 4.0) -> np.ndarray:
    """``v / (v + sigma^2)`` with ``v`` the grey variance over a ``window`` x ``window`` box.

    Args:
        image: ``(H, W, 3)`` RGB or ``(H, W)`` grey, in [0, 255] (any real dtype or uint8).
        window: odd box side in pixels (borders reflected).
        sigma: grey standard deviation, in levels, at which the factor is 1/2.
    Returns:
        ``(H, W)`` float32 in [0, 1).
    """
    if window < 1 or window % 2 == 0:
        raise ValueError(f"window must be a positive odd number of pixels, got {window}")
    if sigma <= 0:
        raise ValueError(f"sigma must be positive, got {sigma}")
    im = np.asarray(image, np.float32)
    g = cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) if im.ndim == 3 else im
    mean = cv2.blur(g, (window, window))
    var = np.maximum(cv2.blur(g * g, (window, window)) - mean * mean, 0.0)
    return (var / (var + sigma * sigma)).astype(np.float32)
