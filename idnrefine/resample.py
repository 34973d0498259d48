"""Working at a smaller size and writing at the input's: the one view resizer and its inverse.

The depth rule (both directions): depth, normal and confidence are never interpolated, which would
blend surfaces across edges and turn holes into fake depths.

* :func:`downscale_view`: every valid input pixel is sent to the low-resolution pixel that contains
  its centre; where several meet, the most confident wins, then the one nearest the centre. Sparse
  maps keep all their points (unless two share a pixel). Ground truth follows the same rule.
* :func:`upscale_result`: each full-resolution pixel intersects its own ray with the plane (depth +
  normal) of the low-resolution pixel that contains it.
"""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np

from idnrefine.geometry import scale_intrinsics
from idnrefine.records import RefineResult, View


def target_size(height: int, width: int, max_image_size: int | None) -> tuple[int, int]:
    """``(h, w)`` with the long side at most ``max_image_size`` (unchanged when it already fits)."""
    if not max_image_size or max(height, width) <= max_image_size:
        return height, width
    s = max_image_size / max(height, width)
    return max(1, int(round(height * s))), max(1, int(round(width * s)))


def _winners(valid: np.ndarray, conf: np.ndarray | None, h2: int, w2: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each low-resolution pixel hit by valid input pixels, the input pixel that wins.

    Returns ``(target index, v, u)`` of the winners (flat index into ``(h2, w2)``).
    """
    h, w = valid.shape
    sx, sy = w2 / w, h2 / h
    vv, uu = np.nonzero(valid)
    u2 = np.clip(np.round((uu + 0.5) * sx - 0.5).astype(np.int64), 0, w2 - 1)
    v2 = np.clip(np.round((vv + 0.5) * sy - 0.5).astype(np.int64), 0, h2 - 1)
    target = v2 * w2 + u2
    c = conf[vv, uu] if conf is not None else np.ones(len(vv), np.float32)
    # distance of the input pixel from the low-resolution pixel's centre: breaks confidence ties
    dist = np.hypot((u2 + 0.5) / sx - 0.5 - uu, (v2 + 0.5) / sy - 0.5 - vv)
    order = np.lexsort((dist, -c, target))  # by target pixel, most confident first, then nearest
    first = order[np.r_[True, target[order][1:] != target[order][:-1]]] if len(order) else order
    return target[first], vv[first], uu[first]


def _splat(values: np.ndarray, idx: tuple[np.ndarray, np.ndarray, np.ndarray], h2: int, w2: int) -> np.ndarray:
    target, vv, uu = idx
    out = np.zeros((h2 * w2,) + values.shape[2:], np.float32)
    out[target] = values[vv, uu]
    return out.reshape((h2, w2) + values.shape[2:])


def downscale_view(view: View, max_image_size: int | None) -> View:
    """The view with its long side at most ``max_image_size``; maps resampled valid-aware (module doc).

    The image is area-averaged and ``K`` scaled (``geometry.scale_intrinsics``);
    ``meta["scale"] = (sx, sy)`` records the factors. A view that fits is returned as it is.
    """
    h, w = view.height, view.width
    h2, w2 = target_size(h, w, max_image_size)
    if (h2, w2) == (h, w):
        return view
    sx, sy = w2 / w, h2 / h
    out = replace(
        view,
        image=cv2.resize(view.image, (w2, h2), interpolation=cv2.INTER_AREA),
        K=scale_intrinsics(np.asarray(view.K, np.float64), sx, sy),
        meta=dict(view.meta, scale=(sx, sy)),
    )
    if view.gt_depth is not None:
        gt = np.asarray(view.gt_depth)
        out.gt_depth = _splat(gt, _winners(np.isfinite(gt) & (gt > 0), None, h2, w2), h2, w2)
    if view.depth is None:
        return out
    idx = _winners(np.isfinite(view.depth) & (view.depth > 0), view.confidence, h2, w2)
    out.depth = _splat(view.depth, idx, h2, w2)
    if view.confidence is not None:
        out.confidence = _splat(view.confidence, idx, h2, w2)
    if view.normal is not None:
        out.normal = _splat(view.normal, idx, h2, w2)
    return out


def upscale_result(res: RefineResult, small: View, full: View) -> RefineResult:
    """Bring a result computed on ``small`` back to ``full``'s resolution.

    Each full-resolution pixel takes the plane (depth + normal) of the low-resolution pixel that
    contains it and intersects its own ray with it, so slanted surfaces stay smooth instead of
    turning into steps; where that plane is seen edge-on the pixel takes the plain depth.
    Normals and confidences are nearest (normals stay unit).
    """
    H, W = full.height, full.width
    h, w = res.depth.shape
    if (h, w) == (H, W):
        return res
    sx, sy = w / W, h / H
    U, V = np.meshgrid(np.arange(W), np.arange(H))
    uc = np.clip(np.round((U + 0.5) * sx - 0.5).astype(np.int64), 0, w - 1)
    vc = np.clip(np.round((V + 0.5) * sy - 0.5).astype(np.int64), 0, h - 1)
    d_j = res.depth[vc, uc].astype(np.float64)
    n_j = res.normal[vc, uc].astype(np.float64)
    r_j = np.einsum("ij,hwj->hwi", np.linalg.inv(small.K), np.stack([uc, vc, np.ones_like(uc)], -1).astype(np.float64))
    r_i = np.einsum("ij,hwj->hwi", np.linalg.inv(full.K), np.stack([U, V, np.ones_like(U)], -1).astype(np.float64))
    num = d_j * (n_j * r_j).sum(-1)
    den = (n_j * r_i).sum(-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        d_i = num / den
    ok = (den < -1e-3) & np.isfinite(d_i) & (d_i > 0.5 * d_j) & (d_i < 2.0 * d_j)
    depth = np.where(ok, d_i, d_j).astype(np.float32)
    depth = np.where(d_j > 0, depth, 0).astype(np.float32)
    normal = n_j.astype(np.float32)
    norm = np.linalg.norm(normal, axis=-1, keepdims=True)
    normal = np.where(norm > 1e-6, normal / np.maximum(norm, 1e-6), normal).astype(np.float32)
    return replace(
        res,
        depth=depth,
        normal=normal,
        confidence=res.confidence[vc, uc],
        confidence_normal=res.confidence_normal[vc, uc],
        input_confidence=res.input_confidence[vc, uc],
    )


def match_size(image: np.ndarray, K: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """An image (area-averaged) and its intrinsics resized to ``(height, width)``."""
    h, w = image.shape[:2]
    if (h, w) == (height, width):
        return image, K
    return (
        cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA),
        scale_intrinsics(np.asarray(K, np.float64), width / w, height / h),
    )
