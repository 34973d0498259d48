"""Camera geometry, written once: rays, projection, warping, normals from depth.

Conventions (as COLMAP and ``docs/solver.md``):

- pixel centres at integer coordinates, ``u`` to the right, ``v`` down;
- ``K`` is the 3x3 pinhole matrix, a ray is ``r = K^-1 (u, v, 1)^T`` (so ``r_z = 1``) and a point
  at depth ``d`` is ``P = d * r`` (depth is z, not distance along the ray);
- poses are world-to-camera 4x4 matrices ``cam_from_world`` (COLMAP's ``cam_from_world``);
- normals are unit vectors in the camera frame that face the camera (``n . r < 0``);
- depth ``0`` or non-finite means "no measurement".

All functions are pure torch, batched, differentiable, and run on any device and float dtype.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple, TypeVar

import numpy as np
import torch
import torch.nn.functional as F

Tensor = torch.Tensor
KT = TypeVar("KT", Tensor, np.ndarray)

#: slopes ``a, b`` of ``n ∝ (a, b, -1)`` are clipped to this range (spec: [-20, 20])
SLOPE_LIMIT = 20.0


def norm3(x: Tensor, eps: float = 1e-20) -> Tensor:
    """Euclidean norm over the channel axis: ``(B, C, H, W) -> (B, 1, H, W)``.

    ``torch.linalg.vector_norm(dim=1)`` is ~100x slower than this on CPU (measured, torch 2.13);
    ``eps`` keeps the gradient finite at 0.
    """
    return torch.sqrt((x * x).sum(1, keepdim=True).clamp(min=eps))


def pixel_grid(h: int, w: int, *, device=None, dtype=torch.float32) -> Tensor:
    """Homogeneous pixel coordinates.

    Returns:
        ``(1, 3, H, W)`` with channels ``(u, v, 1)``.
    """
    v, u = torch.meshgrid(
        torch.arange(h, device=device, dtype=dtype),
        torch.arange(w, device=device, dtype=dtype),
        indexing="ij",
    )
    return torch.stack([u, v, torch.ones_like(u)], 0)[None]


def rays(K: Tensor, h: int, w: int) -> Tensor:
    """Camera rays ``K^-1 (u, v, 1)`` with ``z = 1``.

    Args:
        K: ``(B, 3, 3)`` intrinsics.
    Returns:
        ``(B, 3, H, W)``.
    """
    grid = pixel_grid(h, w, device=K.device, dtype=K.dtype).flatten(2)  # (1,3,HW)
    r = torch.linalg.inv(K) @ grid
    return r.view(K.shape[0], 3, h, w)


def ray_step(K: Tensor, dy: int, dx: int) -> Tensor:
    """Change of the ray when moving ``(dx, dy)`` pixels: ``K^-1 (dx, dy, 0)``.

    Returns:
        ``(B, 3, 1, 1)``, so that ``rays(K)`` shifted by ``(dy, dx)`` is ``rays(K) + ray_step``.
    """
    step = torch.tensor([float(dx), float(dy), 0.0], device=K.device, dtype=K.dtype)
    return (torch.linalg.inv(K) @ step)[..., None, None]


def unproject(depth: Tensor, K: Tensor) -> Tensor:
    """Camera-frame points of a depth map.

    Args:
        depth: ``(B, 1, H, W)``.
        K: ``(B, 3, 3)``.
    Returns:
        ``(B, 3, H, W)`` points ``d * r``.
    """
    return depth * rays(K, depth.shape[-2], depth.shape[-1])


def transform_points(T: Tensor, points: Tensor) -> Tensor:
    """Apply a rigid 4x4 transform.

    Args:
        T: ``(B, 4, 4)``.
        points: ``(B, 3, *)``.
    Returns:
        ``(B, 3, *)``.
    """
    shape = points.shape
    p = points.reshape(shape[0], 3, -1)
    out = T[:, :3, :3] @ p + T[:, :3, 3:4]
    return out.reshape(shape)


def rotate(T: Tensor, vectors: Tensor) -> Tensor:
    """Rotate direction vectors (normals) by the rotation part of ``T``: ``(B,4,4), (B,3,*) -> (B,3,*)``."""
    shape = vectors.shape
    return (T[:, :3, :3] @ vectors.reshape(shape[0], 3, -1)).reshape(shape)


def relative_pose(cam_from_world_a: Tensor, cam_from_world_b: Tensor) -> Tensor:
    """``b_from_a = b_from_world @ world_from_a``: ``(B,4,4), (B,4,4) -> (B,4,4)``."""
    return cam_from_world_b @ torch.linalg.inv(cam_from_world_a)


def project(points: Tensor, K: Tensor, eps: float = 1e-12) -> tuple[Tensor, Tensor]:
    """Project camera-frame points.

    Args:
        points: ``(B, 3, *)``.
        K: ``(B, 3, 3)``.
    Returns:
        ``uv (B, 2, *)`` pixel coordinates and ``z (B, 1, *)`` depths. Points with ``z <= eps``
        get ``uv`` of ``-inf`` so that they fall outside every image.
    """
    shape = points.shape
    p = points.reshape(shape[0], 3, -1)
    q = K @ p
    z = q[:, 2:3]
    front = z > eps
    zs = torch.where(front, z, torch.ones_like(z))
    uv = torch.where(front, q[:, :2] / zs, torch.full_like(q[:, :2], float("-inf")))
    return uv.reshape(shape[0], 2, *shape[2:]), p[:, 2:3].reshape(shape[0], 1, *shape[2:])


def reproject_depth(depth: Tensor, K_src: Tensor, dst_from_src: Tensor, K_dst: Tensor) -> tuple[Tensor, Tensor]:
    """Where each pixel of a depth map lands in another camera.

    Args:
        depth: ``(B, 1, H, W)`` of the source camera.
        K_src, K_dst: ``(B, 3, 3)``.
        dst_from_src: ``(B, 4, 4)``.
    Returns:
        ``uv (B, 2, H, W)`` in the destination image and the depth ``z (B, 1, H, W)`` there.
    """
    pts = transform_points(dst_from_src, unproject(depth, K_src))
    return project(pts, K_dst)


def sample(image: Tensor, uv: Tensor, mode: str = "bilinear") -> tuple[Tensor, Tensor]:
    """Sample a map at pixel coordinates (pixel centres at integers, no wrap-around).

    Args:
        image: ``(B, C, Hs, Ws)``.
        uv: ``(B, 2, H, W)``.
        mode: ``"bilinear"`` or ``"nearest"``.
    Returns:
        ``(B, C, H, W)`` samples (0 outside) and an ``(B, 1, H, W)`` bool mask of pixels inside.
    """
    hs, ws = image.shape[-2:]
    u, v = uv[:, 0], uv[:, 1]
    inside = (u >= -0.5) & (u <= ws - 0.5) & (v >= -0.5) & (v <= hs - 0.5) & torch.isfinite(u) & torch.isfinite(v)
    gx = torch.where(inside, (2 * u + 1) / ws - 1, torch.zeros_like(u))
    gy = torch.where(inside, (2 * v + 1) / hs - 1, torch.zeros_like(v))
    grid = torch.stack([gx, gy], -1)
    out = F.grid_sample(image, grid, mode=mode, padding_mode="border", align_corners=False)
    return out * inside[:, None].to(out.dtype), inside[:, None]


def scale_intrinsics(K: KT, sx: float, sy: float | None = None) -> KT:
    """Intrinsics of the same camera after resizing the image by ``(sx, sy)``.

    With pixel centres at integers, ``u' = (u + 0.5) * s - 0.5``. Works for ``(3,3)`` or ``(B,3,3)``,
    torch tensors or numpy arrays (the one place this formula is written).
    """
    sy = sx if sy is None else sy
    S = [[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]]
    if isinstance(K, np.ndarray):
        return np.asarray(S, dtype=np.float64) @ K
    return torch.tensor(S, dtype=K.dtype, device=K.device) @ K


def focal(K: Tensor) -> Tensor:
    """``f = sqrt(fx * fy)``: ``(B, 3, 3) -> (B, 1, 1, 1)``."""
    return torch.sqrt(K[:, 0, 0] * K[:, 1, 1]).view(-1, 1, 1, 1)


def neighbour_offsets(offsets: Sequence[int] = (1, 3, 5, 10)) -> list[tuple[int, int]]:
    """The sparse checkerboard: each offset up, down, left and right, as ``(dy, dx)`` pairs."""
    out: list[tuple[int, int]] = []
    for o in offsets:
        o = int(o)
        if o <= 0:
            raise ValueError(f"neighbour offsets must be positive, got {o}")
        out += [(-o, 0), (o, 0), (0, -o), (0, o)]
    return out


def shift(x: Tensor, dy: int, dx: int, fill: float = 0.0) -> Tensor:
    """``y[..., v, u] = x[..., v + dy, u + dx]``, and ``fill`` where that is outside the image.

    No wrap-around: neighbours outside the image do not exist. Differentiable.
    """
    h, w = x.shape[-2:]
    if abs(dy) >= h or abs(dx) >= w:
        return torch.full_like(x, fill)
    pad = (max(-dx, 0), max(dx, 0), max(-dy, 0), max(dy, 0))  # left, right, top, bottom
    xp = F.pad(x, pad, value=fill)
    top, left = max(dy, 0), max(dx, 0)
    return xp[..., top : top + h, left : left + w]


def normal_to_slopes(normal: Tensor) -> tuple[Tensor, Tensor]:
    """The plane's slopes ``(a, b)`` with ``n ∝ ±(a, b, -1)``, each ``(B, 1, H, W)``, clipped to ±SLOPE_LIMIT.

    The slopes describe the plane, not its orientation: ``n`` and ``-n`` give the same ``(a, b)``
    (a facing normal can have ``n_z > 0``, e.g. a ceiling seen by a camera pitched down).
    """
    nz = normal[:, 2:3]
    tiny = torch.full_like(nz, 1e-6)
    nz = torch.where(nz.abs() > 1e-6, nz, torch.where(nz < 0, -tiny, tiny))
    a = (-normal[:, 0:1] / nz).clamp(-SLOPE_LIMIT, SLOPE_LIMIT)
    b = (-normal[:, 1:2] / nz).clamp(-SLOPE_LIMIT, SLOPE_LIMIT)
    return a, b


def orient_to_camera(normal: Tensor, ray: Tensor) -> Tensor:
    """Flip normals with ``n · r > 0`` so that they face the camera: ``(B,3,H,W) x2 -> (B,3,H,W)``."""
    away = (normal * ray).sum(1, keepdim=True) > 0
    return torch.where(away, -normal, normal)


def slopes_to_normal(a: Tensor, b: Tensor) -> Tensor:
    """``(a, b) -> (a, b, -1) / |(a, b, -1)|`` after clipping to ±SLOPE_LIMIT: ``(B,1,H,W) x2 -> (B,3,H,W)``."""
    a = a.clamp(-SLOPE_LIMIT, SLOPE_LIMIT)
    b = b.clamp(-SLOPE_LIMIT, SLOPE_LIMIT)
    n = torch.cat([a, b, -torch.ones_like(a)], 1)
    return n / torch.sqrt(a * a + b * b + 1.0)


def solve_slopes(
    a11: Tensor,
    a12: Tensor,
    a22: Tensor,
    b1: Tensor,
    b2: Tensor,
    fallback: Tensor,
    rel_eps: float = 1e-6,
    ray: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Solve the 2x2 normal equations of the local plane fit; where singular keep ``fallback``.

    Args:
        a11, a12, a22, b1, b2: ``(B, 1, H, W)`` entries of ``[[a11, a12], [a12, a22]] (a, b) = (b1, b2)``.
        fallback: ``(B, 3, H, W)`` normals used where the system is singular.
        ray: ``(B, 3, H, W)`` camera rays; when given, solved normals are turned to face the camera.
    Returns:
        ``normal (B, 3, H, W)`` and a bool mask ``(B, 1, H, W)`` of pixels that were solved.
    """
    # normalise first: with tiny confidences the entries are ~1e-19 and det would be a denormal,
    # which CPU and GPU treat differently
    s = a11 + a22
    ok_s = (s > 0) & torch.isfinite(s)
    s = torch.where(ok_s, s, torch.ones_like(s))
    a11, a12, a22, b1, b2 = a11 / s, a12 / s, a22 / s, b1 / s, b2 / s
    det = a11 * a22 - a12 * a12
    ok = ok_s & (det > rel_eps) & torch.isfinite(det)
    det_s = torch.where(ok, det, torch.ones_like(det))
    a = (a22 * b1 - a12 * b2) / det_s
    b = (a11 * b2 - a12 * b1) / det_s
    n = slopes_to_normal(torch.where(ok, a, torch.zeros_like(a)), torch.where(ok, b, torch.zeros_like(b)))
    if ray is not None:
        n = orient_to_camera(n, ray)
    return torch.where(ok, n, fallback), ok


#: out-of-plane / in-plane spread of the neighbours at which a plane fit counts half
FIT_SPREAD = 1.0


def plane_fit_quality(
    normal: Tensor, s11: Tensor, s12: Tensor, s22: Tensor, t1: Tensor, t2: Tensor, szz: Tensor
) -> Tensor:
    """How planar the neighbourhood is around the fitted plane, in [0, 1].

    With the weighted sums ``s11 = Σ w Δp²``, ``s12 = Σ w Δp Δq``, ``s22 = Σ w Δq²``,
    ``t1 = Σ w Δp Δz``, ``t2 = Σ w Δq Δz``, ``szz = Σ w Δz²`` and the fitted slopes ``(a, b)`` of
    ``normal``, the residual ``Σ w (a Δp + b Δq - Δz)²`` over the in-plane spread ``s11 + s22`` is a
    scale-free ratio ``ρ``: ~0 on a plane, large across a depth edge, where the "plane" is the jump.
    Returns ``1 / (1 + ρ / FIT_SPREAD)``, ``(B, 1, H, W)``.
    """
    a, b = normal_to_slopes(normal)
    res = a * a * s11 + 2 * a * b * s12 + b * b * s22 - 2 * a * t1 - 2 * b * t2 + szz
    spread = s11 + s22
    ok = spread > 0
    rho = torch.where(ok, res.clamp(min=0) / torch.where(ok, spread, torch.ones_like(spread)), torch.zeros_like(res))
    return torch.where(ok, 1.0 / (1.0 + rho / FIT_SPREAD), torch.zeros_like(rho))


def default_normal(like: Tensor) -> Tensor:
    """Fronto-parallel normals ``(0, 0, -1)`` shaped ``(B, 3, H, W)`` like ``like`` ``(B, *, H, W)``."""
    n = torch.zeros(like.shape[0], 3, *like.shape[-2:], device=like.device, dtype=like.dtype)
    n[:, 2] = -1.0
    return n


def valid_depth(depth: Tensor) -> Tensor:
    """Bool mask of pixels that carry a measurement (finite and > 0)."""
    return torch.isfinite(depth) & (depth > 0)


class PlaneSums(NamedTuple):
    """Weighted sums of a local plane fit, each ``(B, 1, H, W)`` (see :func:`plane_fit_sums`)."""

    s11: Tensor
    s12: Tensor
    s22: Tensor
    t1: Tensor
    t2: Tensor
    szz: Tensor
    weight: Tensor
    total: Tensor


def plane_fit_sums(
    depth: Tensor, ray: Tensor, K: Tensor, weight: Tensor, offsets: Sequence[int], affinity: Tensor | None = None
) -> PlaneSums:
    """The sums behind the N-step's plane fit (docs/solver.md), over the checkerboard.

    Offsets are measured in units of the pixel footprint at ``i`` (``Δ · f / d_i``), so the fit
    does not depend on the depth scale: ``s11 = Σ w Δp²``, ``s12 = Σ w Δp Δq``, ``s22 = Σ w Δq²``,
    ``t1 = Σ w Δp Δz``, ``t2 = Σ w Δq Δz``, ``szz = Σ w Δz²``, ``weight = Σ w``, with
    ``w = weight_j · affinity_ij``, and ``total = Σ affinity_ij`` over the neighbours that exist.

    Args:
        depth: ``(B, 1, H, W)``, 0 where missing; ray ``(B, 3, H, W)``; K ``(B, 3, 3)``;
        weight: ``(B, 1, H, W)`` per-pixel weights (0 where depth is missing).
        affinity: ``(B, N, H, W)`` in the order of :func:`neighbour_offsets`, or None for 1.
    """
    valid = depth > 0
    P = depth * ray
    scale = focal(K) / torch.where(valid, depth, torch.ones_like(depth))
    zero = torch.zeros_like(depth)
    s11, s12, s22, t1, t2, szz, sw, total = (zero,) * 8
    ones = torch.ones_like(depth)
    for k, (dy, dx) in enumerate(neighbour_offsets(offsets)):
        aff = shift(ones, dy, dx) if affinity is None else affinity[:, k : k + 1]
        w = shift(weight, dy, dx) * aff
        D = (shift(P, dy, dx) - P) * scale
        dp, dq, dz = D[:, 0:1], D[:, 1:2], D[:, 2:3]
        s11 = s11 + w * dp * dp
        s12 = s12 + w * dp * dq
        s22 = s22 + w * dq * dq
        t1 = t1 + w * dp * dz
        t2 = t2 + w * dq * dz
        szz = szz + w * dz * dz
        sw = sw + w
        total = total + aff
    return PlaneSums(s11, s12, s22, t1, t2, szz, sw, total)


def normals_from_depth(
    depth: Tensor,
    K: Tensor,
    weight: Tensor | None = None,
    offsets: Sequence[int] = (1, 2, 3),
    affinity: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Normals by weighted local plane fitting on valid neighbours.

    This is the N-step of ``docs/solver.md`` without the data term (:func:`plane_fit_sums`).

    Args:
        depth: ``(B, 1, H, W)``; 0 / non-finite is missing.
        K: ``(B, 3, 3)``.
        weight: ``(B, 1, H, W)`` per-pixel weights (default: validity).
        offsets: checkerboard offsets of the neighbourhood.
        affinity: optional ``(B, N, H, W)`` neighbour weights, ``N = 4 * len(offsets)`` in the order
            of :func:`neighbour_offsets`.
    Returns:
        ``normal (B, 3, H, W)`` (fronto-parallel where the fit is singular or depth missing) and
        ``support (B, 1, H, W)`` in [0, 1]: the weighted share of the neighbourhood that had depth
        times :func:`plane_fit_quality` (low across depth edges).
    """
    valid = valid_depth(depth)
    d = torch.where(valid, depth, torch.zeros_like(depth))
    w_i = valid.to(depth.dtype) if weight is None else torch.where(valid, weight, torch.zeros_like(weight))
    r = rays(K, *depth.shape[-2:])
    S = plane_fit_sums(d, r, K, w_i, offsets, affinity)
    n, ok = solve_slopes(S.s11, S.s12, S.s22, S.t1, S.t2, default_normal(depth), ray=r)
    n = torch.where(valid, n, default_normal(depth))  # as documented: no depth, no fitted normal
    share = S.weight / torch.where(S.total > 0, S.total, torch.ones_like(S.total))
    quality = plane_fit_quality(n, S.s11, S.s12, S.s22, S.t1, S.t2, S.szz)
    support = torch.where(ok & valid, share * quality, torch.zeros_like(d))
    return n, support.clamp(0, 1)


def face_camera(normal: Tensor, K: Tensor) -> Tensor:
    """Flip normals that point away from the camera (``n . r > 0``): ``(B,3,H,W), (B,3,3) -> (B,3,H,W)``.

    The slope parameterisation ``n ∝ (a, b, -1)`` always has ``n_z < 0``, so for planes whose
    facing normal has ``n_z > 0`` (a ceiling seen by a camera pitched down) it yields the
    opposite vector: the same plane, but not facing. This restores the convention.
    """
    return orient_to_camera(normal, rays(K, *normal.shape[-2:]))


# ------------------------------------------------------------------ numpy: sparse points and poses


def world_to_camera(points: np.ndarray, cam_from_world: np.ndarray) -> np.ndarray:
    """World points into a camera: ``(N, 3), (4, 4) -> (N, 3)`` float64 (numpy)."""
    T = np.asarray(cam_from_world, np.float64)
    return np.asarray(points, np.float64) @ T[:3, :3].T + T[:3, 3]


def camera_to_world(points: np.ndarray, cam_from_world: np.ndarray) -> np.ndarray:
    """Camera points into the world: ``(N, 3), (4, 4) -> (N, 3)`` float64 (numpy; ``R^T (P - t)``)."""
    T = np.asarray(cam_from_world, np.float64)
    return (np.asarray(points, np.float64) - T[:3, 3]) @ T[:3, :3]


def project_world(
    points: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray, eps: float = 1e-9
) -> tuple[np.ndarray, np.ndarray]:
    """World points to pixels: ``(N, 3) -> uv (N, 2), z (N,)`` float64 (numpy).

    ``uv`` has pixel centres at integers and is NaN for points with ``z <= eps`` (behind the camera).
    """
    Xc = world_to_camera(points, cam_from_world)
    z = Xc[:, 2]
    q = Xc @ np.asarray(K, np.float64).T
    front = z > eps
    uv = np.full((len(z), 2), np.nan)
    uv[front] = q[front, :2] / q[front, 2:3]
    return uv, z


def unproject_pixels(u: np.ndarray, v: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels ``(u, v)`` at camera depth ``z`` to camera points: ``(N,), (N,), (N,) -> (N, 3)`` (numpy)."""
    pix = np.stack([u, v, np.ones_like(u)], 1).astype(np.float64)
    return pix @ np.linalg.inv(np.asarray(K, np.float64)).T * np.asarray(z, np.float64)[:, None]
