"""Classical plane-sweep stereo in torch: the built-in predictor that needs no weights.

Per target view, fronto-parallel depth hypotheses are sampled uniformly in inverse depth; each
source image is warped onto every hypothesis with :mod:`idnrefine.geometry` (unproject, transform,
project, sample: a per-pixel evaluation of the plane-induced homography) and compared with the
target by zero-mean normalised cross-correlation (ZNCC) over a small window, which is invariant to
the affine exposure changes of a moving auto-exposure camera. Per-source costs are combined by the
mean of the best ``k`` sources (an occluded source is simply not among the best), each cost slice is
smoothed with a guided filter on the target image (edge-aware aggregation), the first stage's volume
is aggregated semi-globally along four scanlines (:func:`semi_global`, so texture-less surfaces take
the depth of their textured borders), the winner takes all
and a parabola through the three costs around the winner gives a sub-plane depth. A coarse stage on
a downsampled image narrows a fine stage's per-pixel hypotheses (coarse-to-fine). Confidence comes
from the shape of the cost curve (the softmax mass around the winner).

Memory is bounded: hypotheses are processed in chunks of ``chunk`` planes, so nothing larger than
``(B, chunk, H, W)`` per source exists besides the ``(B, D, H, W)`` aggregated cost volume.

Tensors are ``(B, C, H, W)``; images are RGB in [0, 255].
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from idnrefine import geometry

Tensor = torch.Tensor

#: cost given to a hypothesis that projects outside a source image (ZNCC cost is in [0, 1])
INVALID_COST = 1.0


@dataclass(frozen=True)
class SweepStage:
    """One stage of the coarse-to-fine sweep.

    Attributes:
        scale: image scale of the stage (1 = full resolution).
        planes: number of hypotheses per pixel.
        radius: half-width of the hypothesis band around the previous stage's inverse depth, in
            units of that stage's plane step (ignored by the first stage, which spans the range).
    """

    scale: float
    planes: int
    radius: float = 3.0


@dataclass(frozen=True)
class PlaneSweepConfig:
    """Parameters of :func:`plane_sweep` (defaults measured on hololens-000 at 540x360).

    Attributes:
        stages: coarse-to-fine stages, coarse first.
        window: ZNCC half-window in pixels (window ``2r+1``).
        best_k: sources averaged per hypothesis (``None``: ``ceil(S / 2)``).
        guided_radius: half-window of the guided filter over cost slices (0 disables it).
        guided_eps: guided-filter regulariser on intensities in [0, 1].
        chunk: hypotheses processed at once (memory bound).
        tau: temperature of the softmax over costs used for the confidence.
        band: hypotheses either side of the winner whose softmax mass is the confidence.
        min_texture: target intensity std (0-255 scale) below which ZNCC is meaningless; such
            pixels get confidence 0.
        sgm_p1, sgm_p2: semi-global aggregation (:func:`semi_global`) of the first (full-range)
            stage's cost volume: penalty for a one-plane step between neighbours and for a larger
            jump (the latter lowered across image edges by ``sgm_edge``); ``sgm_p2 = 0`` disables it.
        sgm_edge: intensity step (0-255) that halves ``sgm_p2``.
        sgm_stages: how many stages, from the first, get the semi-global aggregation.

    ``min_texture``, ``sgm_*`` were chosen on 16 tuning frames of hololens-000's first three quarters
    (Abs Rel after the solver, docs/mvs.md): no SGM 0.089, P1/P2 0.05/0.3 0.085, 0.08/0.5 0.084 and
    with ``min_texture`` 2 -> 1 0.082 (no gate at all: 0.087); SGM on the fine stage too: no gain.
    The penalties are on the ZNCC cost's own [0, 1] scale, not on this sequence's depths.
    """

    stages: Sequence[SweepStage] = field(default_factory=lambda: (SweepStage(0.5, 64), SweepStage(1.0, 12, 3.0)))
    window: int = 3
    best_k: int | None = None
    guided_radius: int = 4
    guided_eps: float = 1e-3
    chunk: int = 16
    tau: float = 0.02
    band: int = 1
    min_texture: float = 1.0
    sgm_p1: float = 0.08
    sgm_p2: float = 0.5
    sgm_edge: float = 8.0
    sgm_stages: int = 1

    def check(self) -> PlaneSweepConfig:
        """IdnError naming the first parameter out of its range."""
        from idnrefine.errors import IdnError

        if not self.stages or any(s.scale <= 0 or s.planes < 2 for s in self.stages):
            raise IdnError(f"plane sweep stages need scale > 0 and at least 2 planes, got {self.stages!r}")
        for name, low in (("window", 1), ("guided_radius", 0), ("chunk", 1), ("band", 0), ("sgm_stages", 0)):
            v = getattr(self, name)
            if not isinstance(v, int) or v < low:
                raise IdnError(f"plane sweep {name} must be an integer >= {low}, got {v!r}")
        if self.best_k is not None and self.best_k < 1:
            raise IdnError(f"plane sweep best_k must be at least 1, got {self.best_k}")
        for name in ("guided_eps", "tau", "min_texture", "sgm_p1", "sgm_p2", "sgm_edge"):
            if not getattr(self, name) >= 0:
                raise IdnError(f"plane sweep {name} must be >= 0, got {getattr(self, name)!r}")
        return self


@dataclass
class PlaneSweepResult:
    """Output of :func:`plane_sweep`.

    Attributes:
        depth: ``(B, 1, H, W)``, 0 where no source saw the pixel.
        confidence: ``(B, 1, H, W)`` in [0, 1] from the cost curve.
        cost: ``(B, 1, H, W)`` the winning aggregated cost.
    """

    depth: Tensor
    confidence: Tensor
    cost: Tensor


def to_gray(image: Tensor) -> Tensor:
    """RGB in [0, 255] to luminance in [0, 1]: ``(B, 3, H, W) -> (B, 1, H, W)``."""
    w = torch.tensor([0.299, 0.587, 0.114], device=image.device, dtype=image.dtype).view(1, 3, 1, 1)
    return (image * w).sum(1, keepdim=True) / 255.0


def box_filter(x: Tensor, radius: int) -> Tensor:
    """Mean over a ``(2r+1)^2`` window, averaging only pixels inside the image: ``(B,C,H,W) -> same``."""
    if radius <= 0:
        return x
    k = 2 * radius + 1
    return F.avg_pool2d(x, k, stride=1, padding=radius, count_include_pad=False)


def guided_filter(guide: Tensor, src: Tensor, radius: int, eps: float) -> Tensor:
    """He et al.'s guided filter with a grey guide, applied to every channel of ``src``.

    Args:
        guide: ``(B, 1, H, W)`` intensities in [0, 1].
        src: ``(B, C, H, W)`` (e.g. cost slices).
    Returns:
        ``(B, C, H, W)``: locally affine in the guide, so cost edges follow image edges.
    """
    mean_i = box_filter(guide, radius)
    var_i = box_filter(guide * guide, radius) - mean_i * mean_i
    mean_p = box_filter(src, radius)
    cov_ip = box_filter(guide * src, radius) - mean_i * mean_p
    a = cov_ip / (var_i + eps)
    b = mean_p - a * mean_i
    return box_filter(a, radius) * guide + box_filter(b, radius)


def inverse_depth_planes(depth_min: float, depth_max: float, n: int, *, device=None, dtype=torch.float32) -> Tensor:
    """``n`` inverse depths uniformly spaced from ``1/depth_min`` (near) to ``1/depth_max`` (far): ``(n,)``."""
    if not (0 < depth_min < depth_max):
        raise ValueError(f"need 0 < depth_min < depth_max, got {depth_min}, {depth_max}")
    return torch.linspace(1.0 / depth_min, 1.0 / depth_max, n, device=device, dtype=dtype)


def warp_source(source: Tensor, depth: Tensor, K_t: Tensor, K_s: Tensor, s_from_t: Tensor) -> tuple[Tensor, Tensor]:
    """Sample a source image at where each target pixel lands for each depth hypothesis.

    Args:
        source: ``(B, C, Hs, Ws)``.
        depth: ``(B, D, H, W)`` per-pixel depth hypotheses of the target.
        K_t, K_s: ``(B, 3, 3)``.
        s_from_t: ``(B, 4, 4)`` source-from-target pose.
    Returns:
        ``(B, C * D, H, W)`` samples (channel-major: ``[c0 d0..dD, c1 ...]``) and a
        ``(B, D, H, W)`` bool mask of hypotheses that land inside the source.
    """
    b, d, h, w = depth.shape
    r = geometry.rays(K_t, h, w)  # (B,3,H,W)
    pts = depth[:, None] * r[:, :, None]  # (B,3,D,H,W)
    uv, _ = geometry.project(geometry.transform_points(s_from_t, pts), K_s)  # (B,2,D,H,W)
    samples, inside = geometry.sample(source, uv.reshape(b, 2, d * h, w))
    return samples.reshape(b, -1, h, w), inside.reshape(b, d, h, w)


def zncc_cost(ref: Tensor, ref_mean: Tensor, ref_var: Tensor, warped: Tensor, radius: int, eps: float = 1e-4) -> Tensor:
    """ZNCC matching cost ``(1 - ncc) / 2`` in [0, 1] over a ``(2r+1)^2`` window.

    Args:
        ref: ``(B, 1, H, W)`` target intensities; ``ref_mean``, ``ref_var`` its window statistics.
        warped: ``(B, D, H, W)`` source intensities per hypothesis.
    Returns:
        ``(B, D, H, W)``.
    """
    mu = box_filter(warped, radius)
    var = (box_filter(warped * warped, radius) - mu * mu).clamp_min(0)
    cov = box_filter(warped * ref, radius) - mu * ref_mean
    ncc = cov / torch.sqrt(ref_var * var + eps * eps)
    return ((1.0 - ncc) * 0.5).clamp(0.0, 1.0)


def best_k_mean(costs: Tensor, valid: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """Mean of the ``k`` lowest valid costs across sources (occlusion-robust aggregation).

    Args:
        costs: ``(B, S, D, H, W)``; valid: same shape, bool.
    Returns:
        ``(B, D, H, W)`` aggregated cost (:data:`INVALID_COST` where no source is valid) and the
        ``(B, D, H, W)`` number of valid sources.
    """
    k = max(1, min(k, costs.shape[1]))
    big = torch.where(valid, costs, torch.full_like(costs, 1e3))
    low, _ = torch.topk(big, k, dim=1, largest=False)
    n_valid = valid.sum(1)
    used = (low < 1e2).to(costs.dtype)
    total = (low * used).sum(1)
    count = used.sum(1)
    agg = torch.where(count > 0, total / count.clamp_min(1), torch.full_like(total, INVALID_COST))
    return agg, n_valid


def _sgm_scan(cost: Tensor, p1: float, p2: Tensor) -> Tensor:
    """One semi-global path, left to right along the last axis.

    Args:
        cost: ``(B, D, H, W)``; p2: ``(B, 1, H, W)`` jump penalty between column ``x - 1`` and ``x``.
    Returns:
        ``(B, D, H, W)`` path costs ``L(p, d) = C(p, d) + min(L(p-1, d), L(p-1, d±1) + P1,
        min_k L(p-1, k) + P2) - min_k L(p-1, k)``: each stays within ``[C, C + P2]``.
    """
    out = torch.empty_like(cost)
    prev = cost[..., 0]
    out[..., 0] = prev
    inf = torch.full_like(prev[:, :1], float("inf"))
    for x in range(1, cost.shape[-1]):
        m = prev.amin(1, keepdim=True)
        step = torch.minimum(torch.cat([prev[:, 1:], inf], 1), torch.cat([inf, prev[:, :-1]], 1)) + p1
        best = torch.minimum(torch.minimum(prev, step), m + p2[..., x])
        prev = cost[..., x] + best - m
        out[..., x] = prev
    return out


def semi_global(cost: Tensor, guide: Tensor, p1: float, p2: float, edge: float) -> Tensor:
    """Semi-global aggregation (Hirschmüller's SGM) of a cost volume over four paths, averaged.

    Along each image row and column (both directions) a hypothesis pays ``p1`` for moving one plane
    between neighbours (slanted surfaces) and ``p2`` for any larger jump; ``p2`` falls with the
    intensity step between the two pixels (``p2 / (1 + |ΔI| / edge)``, never below ``p1``), so depth
    jumps are cheap at image edges. A texture-less surface, whose own cost curve is flat, takes the
    depth its textured borders agree on, instead of the window's noise: this is what the local
    window and the guided filter cannot do beyond their radius.

    Args:
        cost: ``(B, D, H, W)``, planes in order (neighbouring indices = neighbouring depths).
        guide: ``(B, 1, H, W)`` intensities in [0, 1].
    Returns:
        ``(B, D, H, W)`` the mean of the four path costs (same scale as ``cost`` plus at most ``p2``).
    """

    def penalty(g: Tensor) -> Tensor:  # jump penalty between column x-1 and x of g
        dg = torch.cat([torch.zeros_like(g[..., :1]), (g[..., 1:] - g[..., :-1]).abs()], -1) * 255.0
        return (p2 / (1.0 + dg / edge)).clamp_min(p1)

    total = torch.zeros_like(cost)
    for c, g, back in (
        (cost, guide, lambda r: r),  # left to right
        (cost.flip(-1), guide.flip(-1), lambda r: r.flip(-1)),  # right to left
        (cost.transpose(-1, -2), guide.transpose(-1, -2), lambda r: r.transpose(-1, -2)),  # top to bottom
        (cost.transpose(-1, -2).flip(-1), guide.transpose(-1, -2).flip(-1), lambda r: r.flip(-1).transpose(-1, -2)),
    ):  # bottom to top
        total += back(_sgm_scan(c.contiguous(), p1, penalty(g)))
    return total / 4.0


def sweep_volume(
    image_t: Tensor,
    sources: Tensor,
    K_t: Tensor,
    K_s: Tensor,
    s_from_t: Tensor,
    inv_depth: Tensor,
    config: PlaneSweepConfig,
) -> tuple[Tensor, Tensor]:
    """Aggregated, guided-filtered cost volume over per-pixel inverse-depth hypotheses.

    Args:
        image_t: ``(B, 3, H, W)`` RGB 0-255.
        sources: ``(B, S, 3, Hs, Ws)`` RGB 0-255.
        K_t: ``(B, 3, 3)``; K_s: ``(B, S, 3, 3)``; s_from_t: ``(B, S, 4, 4)``.
        inv_depth: ``(B, D, H, W)`` hypotheses.
    Returns:
        cost ``(B, D, H, W)`` and the number of valid sources per hypothesis ``(B, D, H, W)``.
    """
    b, s = sources.shape[:2]
    k = config.best_k if config.best_k is not None else (s + 1) // 2
    ref = to_gray(image_t)
    ref_mean = box_filter(ref, config.window)
    ref_var = (box_filter(ref * ref, config.window) - ref_mean * ref_mean).clamp_min(0)
    src_gray = [to_gray(sources[:, j]) for j in range(s)]
    out_cost, out_n = [], []
    for start in range(0, inv_depth.shape[1], config.chunk):
        depth = 1.0 / inv_depth[:, start : start + config.chunk]
        costs, valids = [], []
        for j in range(s):
            warped, inside = warp_source(src_gray[j], depth, K_t, K_s[:, j], s_from_t[:, j])
            c = zncc_cost(ref, ref_mean, ref_var, warped, config.window)
            costs.append(torch.where(inside, c, torch.full_like(c, INVALID_COST)))
            valids.append(inside)
        agg, n_valid = best_k_mean(torch.stack(costs, 1), torch.stack(valids, 1), k)
        if config.guided_radius > 0:
            agg = guided_filter(ref, agg, config.guided_radius, config.guided_eps)
        out_cost.append(agg)
        out_n.append(n_valid)
    return torch.cat(out_cost, 1), torch.cat(out_n, 1)


def winner_take_all(cost: Tensor, inv_depth: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Lowest-cost hypothesis with parabolic sub-plane refinement.

    Args:
        cost: ``(B, D, H, W)``; inv_depth: ``(B, D, H, W)`` hypotheses, uniformly spaced per pixel.
    Returns:
        refined inverse depth ``(B, 1, H, W)``, winning index ``(B, 1, H, W)`` (long) and the winning
        cost ``(B, 1, H, W)``.
    """
    d = cost.shape[1]
    best_cost, idx = cost.min(1, keepdim=True)
    lo = (idx - 1).clamp(0, d - 1)
    hi = (idx + 1).clamp(0, d - 1)
    c0, c2 = cost.gather(1, lo), cost.gather(1, hi)
    denom = c0 - 2 * best_cost + c2
    # a parabola only where both neighbours exist and the winner is a strict local minimum
    ok = (idx > 0) & (idx < d - 1) & (denom > 1e-9)
    offset = torch.where(
        ok, 0.5 * (c0 - c2) / torch.where(ok, denom, torch.ones_like(denom)), torch.zeros_like(denom)
    ).clamp(-0.5, 0.5)
    step = (inv_depth[:, -1:] - inv_depth[:, :1]) / max(d - 1, 1)
    inv = inv_depth.gather(1, idx) + offset * step
    return inv, idx, best_cost


def cost_confidence(cost: Tensor, idx: Tensor, tau: float, band: int) -> Tensor:
    """Softmax mass of the hypotheses within ``band`` of the winner: ``(B,D,H,W) -> (B,1,H,W)``.

    A sharp, unique minimum gives ~1; a flat or multi-modal cost curve (texture-less or repetitive
    regions) spreads the mass and gives a low value.
    """
    prob = torch.softmax(-cost / tau, dim=1)
    d = cost.shape[1]
    ar = torch.arange(d, device=cost.device).view(1, d, 1, 1)
    near = (ar - idx).abs() <= band
    return (prob * near).sum(1, keepdim=True).clamp(0, 1)


def plane_sweep(
    image_t: Tensor,
    sources: Tensor,
    K_t: Tensor,
    K_s: Tensor,
    s_from_t: Tensor,
    depth_min: float,
    depth_max: float,
    config: PlaneSweepConfig | None = None,
) -> PlaneSweepResult:
    """Coarse-to-fine plane-sweep stereo for one target and its source views.

    Args:
        image_t: ``(B, 3, H, W)`` target RGB 0-255.
        sources: ``(B, S, 3, Hs, Ws)`` source RGB 0-255 (any common size).
        K_t: ``(B, 3, 3)``; K_s: ``(B, S, 3, 3)`` intrinsics of the images as given.
        s_from_t: ``(B, S, 4, 4)`` source-from-target poses.
        depth_min, depth_max: the depth range to sweep.
    Returns:
        :class:`PlaneSweepResult` at the target's resolution.
    """
    config = config or PlaneSweepConfig()
    b, _, h, w = image_t.shape
    hs, ws = sources.shape[-2:]
    inv = None  # previous stage's inverse depth, at that stage's resolution
    prev_step = None
    for i, stage in enumerate(config.stages):
        sh, sw = max(8, round(h * stage.scale)), max(8, round(w * stage.scale))
        img = image_t if (sh, sw) == (h, w) else F.interpolate(image_t, (sh, sw), mode="area")
        kt = geometry.scale_intrinsics(K_t, sw / w, sh / h)
        sh_s, sw_s = max(8, round(hs * stage.scale)), max(8, round(ws * stage.scale))
        if (sh_s, sw_s) == (hs, ws):
            src, ks = sources, K_s
        else:
            src = F.interpolate(sources.flatten(0, 1), (sh_s, sw_s), mode="area").view(b, -1, 3, sh_s, sw_s)
            ks = geometry.scale_intrinsics(K_s.flatten(0, 1), sw_s / ws, sh_s / hs).view(b, -1, 3, 3)
        if inv is None:
            planes = inverse_depth_planes(
                depth_min, depth_max, stage.planes, device=image_t.device, dtype=image_t.dtype
            )
            hyp = planes.view(1, -1, 1, 1).expand(b, -1, sh, sw)
            prev_step = float(planes[0] - planes[1])
        else:
            assert prev_step is not None  # set with inv by the previous stage
            centre = F.interpolate(inv, (sh, sw), mode="bilinear", align_corners=False)
            half = stage.radius * prev_step
            t = torch.linspace(1.0, -1.0, stage.planes, device=image_t.device, dtype=image_t.dtype).view(1, -1, 1, 1)
            hyp = (centre + half * t).clamp(1.0 / depth_max, 1.0 / depth_min)
            prev_step = 2 * half / max(stage.planes - 1, 1)
        cost, n_valid = sweep_volume(img, src, kt, ks, s_from_t, hyp, config)
        if i < config.sgm_stages and config.sgm_p2 > 0:
            cost = semi_global(cost, to_gray(img), config.sgm_p1, config.sgm_p2, config.sgm_edge)
        inv, idx, best = winner_take_all(cost, hyp)
        if i == 0:
            conf = cost_confidence(cost, idx, config.tau, config.band)
            # a minimum on the first or last plane is the range's edge, not a match: texture-less
            # surfaces drift there (mostly to the far plane, where parallax vanishes)
            d0 = cost.shape[1]
            conf = torch.where((idx == 0) | (idx == d0 - 1), torch.zeros_like(conf), conf)
        else:
            # the fine band is narrow: its curve says little about ambiguity at large, so the
            # coarse confidence (upsampled) is combined with the fine one
            conf = (
                F.interpolate(conf, (sh, sw), mode="bilinear", align_corners=False)
                * cost_confidence(cost, idx, config.tau, config.band).sqrt()
            )
        seen = n_valid.gather(1, idx) > 0
    assert inv is not None, "PlaneSweepConfig.stages is empty"
    if inv.shape[-2:] != (h, w):
        inv = F.interpolate(inv, (h, w), mode="bilinear", align_corners=False)
        conf = F.interpolate(conf, (h, w), mode="bilinear", align_corners=False)
        best = F.interpolate(best, (h, w), mode="bilinear", align_corners=False)
        seen = F.interpolate(seen.float(), (h, w), mode="nearest") > 0.5
    ref = to_gray(image_t)
    m = box_filter(ref, config.window)
    std = (box_filter(ref * ref, config.window) - m * m).clamp_min(0).sqrt() * 255.0
    textured = std >= config.min_texture
    inv = inv.clamp(1.0 / depth_max, 1.0 / depth_min)
    depth = torch.where(seen, 1.0 / inv, torch.zeros_like(inv))
    conf = torch.where(seen & textured, conf, torch.zeros_like(conf))
    return PlaneSweepResult(depth=depth, confidence=conf, cost=best)
