"""PatchMatch multi-view stereo on the CPU (numba): per-pixel slanted planes, ACMH-style.

The family of COLMAP's ``patch_match_stereo``, Gipuma and ACMH (Xu & Tao, CVPR 2019). Per target
view every pixel carries a plane hypothesis: a depth and a camera-frame normal.

1. **Random initialisation** over a depth range wider than the triangulated one
   (:attr:`PatchMatchConfig.range_widen`; uniform in inverse depth, random normals facing the
   camera): a wide range costs PatchMatch no extra hypotheses, unlike the plane sweep's planes.
2. **Red-black checkerboard propagation** with ACMH's *adaptive checkerboard sampling*: the pixels
   of one colour are updated in parallel from the other colour's. For each of 8 regions around a
   pixel (4 near V-shaped ones of 7 samples, 4 far strips of 11) the neighbour with the lowest
   current cost gives a candidate plane.
3. **Multi-view photometric cost**: ``1 - NCC`` in [0, 2] between the target window and its image
   in each source under the plane-induced homography, bilateral-weighted (spatial and intensity
   distance to the centre, from the target only, so the weights are precomputed per pixel) over an
   ``11x11`` window sampled every 2nd pixel; a window whose centre leaves a source, or a
   texture-less window, costs 2 (no vote).
4. **Per-pixel view selection** (ACMH's multi-hypothesis joint view selection): from the 8x S cost
   matrix of the candidates, a source counts only where more than ``n_good`` candidates match well
   (cost below a threshold that tightens with the iteration) and fewer than ``n_bad`` match badly;
   its weight is the mean likelihood ``exp(-c^2 / (2 beta^2))`` of the good ones. An occluded or
   unseen source gets weight 0 and does not vote. Every hypothesis of the pixel (current,
   candidates, refinements) is scored with the same weights.
5. **Random refinement**: perturbed and random depths and normals (6 combinations), the
   perturbation halving each iteration.
6. **Coarse to fine**: a few iterations at a reduced scale from the random start, then fewer at
   full resolution from the upsampled planes (texture-poor indoor views need the coarse stage's
   larger effective window).

7. **Geometric pass** (COLMAP's ``geom_consistency``, ACMM's): once every view has its photometric
   planes, each view is refined again from them with each source's cost plus
   ``geom_weight * min(e, geom_max_px)``, ``e`` the forward-backward reprojection error in pixels
   through the source's own depth map (``patch_match(..., source_depths=, init=)``). The hybrid
   confidence of ``idnrefine.refine`` then checks the targets against their neighbours' passes.
   When the pass follows (``PatchMatchPredictor(geometric=True)``, what ``idnrefine mvs`` runs),
   the photometric pass stops after its half-size stage: the pass is the full-size iteration.

The kernels are ``@njit(parallel=True, fastmath=True, cache=True)``, ``prange`` over the rows of
one checkerboard colour; random numbers are a hash of (seed, stage, iteration, pixel, draw), so a
run is deterministic whatever the thread count. The same stage in torch
(:mod:`idnrefine.mvs.patchmatch_torch`, the same random draws) runs on CUDA (``device=``) and where
numba is missing.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from idnrefine.errors import IdnError
from idnrefine.mvs.planesweep import to_gray
from idnrefine.mvs.prediction import Prediction, fitted_normals
from idnrefine.solver.fast import HAVE_NUMBA, jit_kernel, njit, numba_available, prange

Tensor = torch.Tensor

#: cost of a hypothesis a source cannot judge (``1 - NCC`` lies in [0, 2])
MAX_COST = 2.0
#: weighted target variance (0-255 scale) below which NCC is undefined (ACMH: 1e-5)
MIN_NCC_VAR = 1e-4
#: half-window of the texture gate of the confidence (the plane sweep's ZNCC window)
TEXTURE_RADIUS = 3


def window_std(image: np.ndarray, radius: int) -> np.ndarray:
    """Intensity std over a ``(2r+1)^2`` box (inside the image only): ``(H, W) -> (H, W)``."""
    t = torch.from_numpy(np.ascontiguousarray(image, dtype=np.float64))[None, None]
    k = 2 * radius + 1
    m = F.avg_pool2d(t, k, 1, radius, count_include_pad=False)
    m2 = F.avg_pool2d(t * t, k, 1, radius, count_include_pad=False)
    return (m2 - m * m).clamp_min(0).sqrt()[0, 0].numpy()


@dataclass(frozen=True)
class PatchMatchStage:
    """One stage of the coarse-to-fine schedule.

    Attributes:
        scale: image scale (1 = full resolution).
        iterations: red-black iterations (each updates every pixel once).
    """

    scale: float
    iterations: int


@dataclass(frozen=True)
class PatchMatchConfig:
    """Parameters of :func:`patch_match` (ACMH's values where it has one).

    Attributes:
        stages: coarse-to-fine stages, coarse first; the first starts from random planes. 4 at
            half size, 1 at full size: the 12 tuning frames of the bar, Abs Rel / δ1 after the
            solver, 0.058 / 0.955 against 0.059 / 0.952 with 2 at full size, ~1.4x faster;
            3 + 1: 0.061 / 0.953.
        window: half-width of the matching window in pixels (ACMH: 5, i.e. 11x11; 4 here, 9x9).
            12 tuning frames of the bar, Abs Rel / δ1 after the solver and median s/view at
            540x360: 5: 0.058 / 0.955, 6.1 s; **4: 0.058 / 0.957, 3.8 s**; 3: 0.065 / 0.947, 3.2 s;
            6 with step 3 (25 samples, as 4): 0.067 / 0.952, 3.7 s.
        step: sampling step inside the window (ACMH: 2; 25 samples at window 4).
        sigma_spatial, sigma_color: bilateral weights' spatial (px) and intensity (0-255) scales
            (ACMH: 5, 3; 10 here: the HoloLens' soft, noisy images need the wider support,
            2 tuning frames 0.102 -> 0.058 and 0.090 -> 0.055 initial Abs Rel; 6+3 iterations
            instead of 4+2: no change)
        good_threshold: a candidate matches a source well below ``good_threshold * exp(-it^2/90)``.
        bad_threshold: ... and badly above this.
        n_good: a source is selected where more than ``n_good`` of the 8 candidates match it well
        n_bad: ... and fewer than ``n_bad`` badly.
        beta: scale of the view weight ``exp(-c^2 / (2 beta^2))``.
        fallback_k: sources used where none is selected (the ``k`` lowest costs of the best candidate).
        perturbation: relative depth / normal perturbation of the first iteration (halved per iteration).
        fine_perturbation: the same for stages after the first (their start is already close).
        range_widen: the near end of the depth range given is divided by this (near objects the
            triangulation missed). The far end stays: widening it ×2 too let weakly textured pixels
            settle far away with confidence (2 tuning frames: 0.174 Abs Rel after the solver, the
            confident misses 1.5-10x too far), as parallax vanishes there.
        end_margin: confidence is 0 where the depth is within this fraction of either end of the
            range (a minimum there is the range's edge, not a match). Relative to each end, not
            to the whole inverse-depth range (the plane sweep's rule): with a near end close to
            the camera that fraction of the range was most of the far end's inverse depth and
            zeroed every depth beyond 2 m of a check view (00357, triangulated near 0.09 m).
            Tuning frames, Abs Rel after the solver: 0.02 0.060, 0.1 0.059, 0.3 0.059 (the old
            rule 0.058).
        min_texture: target 7x7 intensity std (0-255) below which the confidence is 0 (the plane
            sweep's gate).
        conf_sigma: confidence ``exp(-c^2 / (2 conf_sigma^2))`` of the final weighted cost ``c``...
        min_views: ... times ``min(1, selected sources / min_views)`` (view support).
        fitted_normals: take normals from the depth by plane fitting (as the plane sweep) instead
            of PatchMatch's own planes.
        seed: of the hashed random numbers.
        stages_before_geom: the photometric schedule when the geometric pass follows
            (:class:`PatchMatchPredictor` ``geometric=True``): ``stages`` without its full-size
            iteration, which the geometric pass takes over. 12 tuning frames of the bar, Abs Rel /
            δ1 after the solver, every predicted view passed: 0.051 / 0.965 against 0.049 / 0.966
            after the full schedule, at 0.93-1.01x the photometric schedule's time per 640x480
            view (4 sources; the full schedule + the pass: ~1.54x). Without the pass the half-size
            stage alone gives 0.055 / 0.958 (the full schedule 0.054 / 0.958).
        geom_stages: the geometric pass's schedule (``patch_match(..., source_depths=)``; it starts
            from the photometric planes, so its stages refine: ``fine_perturbation``). One
            iteration at full size: the same frames after the full schedule (targets only, weight
            0.3) 0.051 / 0.962; 2 iterations 0.053 / 0.960 at 2.2x the time; 2 at half size + 1 at
            full 0.053 / 0.961 (photometric only: 0.054 / 0.958).
        geom_weight: weight of the reprojection error in each source's cost (COLMAP's
            ``geom_consistency_regularizer``: 0.3; ACMM 0.2). 0.5: the same frames with every
            predicted view passed, 0.049 / 0.966 (0.3: 0.050 / 0.965; targets only: 0.2 0.055 /
            0.957, 0.3 0.051 / 0.962, 0.5 0.051 / 0.963); after ``stages_before_geom`` (the
            default) 0.5 gives 0.051 / 0.965, 0.3 and 0.8 0.052 / 0.963.
        geom_max_px: the reprojection error is clipped here (COLMAP's ``geom_consistency_max_cost``:
            3; 5 measured the same, 0.051 / 0.962).
    """

    stages: Sequence[PatchMatchStage] = field(
        default_factory=lambda: (PatchMatchStage(0.5, 4), PatchMatchStage(1.0, 1))
    )
    window: int = 4
    step: int = 2
    sigma_spatial: float = 5.0
    sigma_color: float = 10.0
    good_threshold: float = 0.8
    bad_threshold: float = 1.2
    n_good: int = 2
    n_bad: int = 3
    beta: float = 0.3
    fallback_k: int = 2
    perturbation: float = 0.1
    fine_perturbation: float = 0.02
    range_widen: float = 2.0
    end_margin: float = 0.1
    min_texture: float = 1.0
    conf_sigma: float = 0.35
    min_views: int = 2
    fitted_normals: bool = False
    seed: int = 0
    stages_before_geom: Sequence[PatchMatchStage] = (PatchMatchStage(0.5, 4),)
    geom_stages: Sequence[PatchMatchStage] = (PatchMatchStage(1.0, 1),)
    geom_weight: float = 0.5
    geom_max_px: float = 3.0

    def check(self) -> PatchMatchConfig:
        """IdnError naming the first parameter out of its range."""
        for name in ("stages", "stages_before_geom", "geom_stages"):
            st = getattr(self, name)
            if not st or any(s.scale <= 0 or s.scale > 1 or s.iterations < 1 for s in st):
                raise IdnError(f"patchmatch {name} need 0 < scale <= 1 and iterations >= 1, got {st!r}")
        for name, low in (
            ("window", 1),
            ("step", 1),
            ("n_good", 0),
            ("n_bad", 1),
            ("fallback_k", 1),
            ("min_views", 1),
            ("seed", 0),
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise IdnError(f"patchmatch {name} must be an integer >= {low}, got {v!r}")
        for name in (
            "sigma_spatial", "sigma_color", "good_threshold", "bad_threshold", "beta", "conf_sigma", "geom_max_px"
        ):  # fmt: skip
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise IdnError(f"patchmatch {name} must be > 0, got {v!r}")
        for name in ("perturbation", "fine_perturbation", "min_texture", "end_margin", "geom_weight"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise IdnError(f"patchmatch {name} must be >= 0, got {v!r}")
        if not (math.isfinite(self.range_widen) and self.range_widen >= 1):
            raise IdnError(f"patchmatch range_widen must be >= 1, got {self.range_widen!r}")
        return self


@dataclass
class PatchMatchResult:
    """Output of :func:`patch_match` (numpy, target resolution).

    Attributes:
        depth: ``(H, W)``, 0 where no source judged the pixel.
        normal: ``(H, W, 3)`` unit camera-frame normals facing the camera.
        cost: ``(H, W)`` the final view-weighted cost in [0, 2].
        views: ``(H, W)`` number of selected sources.
        confidence: ``(H, W)`` in [0, 1] from cost and view support (0 on texture-less pixels).
    """

    depth: np.ndarray
    normal: np.ndarray
    cost: np.ndarray
    views: np.ndarray
    confidence: np.ndarray


def _inline(fn):
    """A serial helper the kernels call (not ``inline="always"``: numba's own inlining of the
    cost into its four call sites quadrupled the compile time; LLVM still inlines the small ones)."""
    if not HAVE_NUMBA:
        return fn
    return njit(fastmath=True, cache=True, error_model="numpy")(fn)


# ------------------------------------------------------------------------------ sampling patterns


def window_offsets(radius: int, step: int) -> tuple[np.ndarray, np.ndarray]:
    """``(dy, dx)`` int64 offsets of the sampled window (``-r, -r+step, ..., <= r`` per axis)."""
    a = np.arange(-radius, radius + 1, step, dtype=np.int64)
    dy, dx = np.meshgrid(a, a, indexing="ij")
    return dy.ravel(), dx.ravel()


def checkerboard_regions() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ACMH's adaptive checkerboard: 4 near V-shaped regions (7 samples) and 4 far strips (11).

    All offsets have odd ``dx + dy``: they are pixels of the other colour.
    Returns:
        ``dy (8, 11)``, ``dx (8, 11)`` int64 and ``count (8,)`` samples used per region.
    """
    dy = np.zeros((8, 11), np.int64)
    dx = np.zeros((8, 11), np.int64)
    count = np.zeros(8, np.int64)
    # "up" in (along, across) coordinates, rotated to the 4 directions
    near = [(1, 0)] + [(1 + i, s * i) for i in (1, 2, 3) for s in (-1, 1)]
    far = [(3 + 2 * i, 0) for i in range(11)]
    rot = [(0, -1), (0, 1), (-1, 0), (1, 0)]  # (ax, ay) direction of "along": up, down, left, right
    for r, (ax, ay) in enumerate(rot):
        for k, (along, across) in enumerate(near):
            # across is perpendicular to along: (ay, -ax) up to sign
            dx[r, k], dy[r, k] = ax * along + ay * across, ay * along + ax * across
        count[r] = len(near)
        for k, (along, _) in enumerate(far):
            dx[4 + r, k], dy[4 + r, k] = ax * along, ay * along
        count[4 + r] = len(far)
    return dy, dx, count


# --------------------------------------------------------------------------------- kernels (numba)


def _weights_kernel(ref, wdy, wdx, sigma_s, sigma_c, min_var, wts, stats):
    """Normalised bilateral weights ``wts (H, W, N)`` and ``stats (H, W, 2)`` = weighted mean and
    variance of the target window (variance -1 where below ``min_var``: NCC undefined).

    The weighted variance is far below the window's own (the weights favour the centre's
    intensity), so it gates only NCC's division; texture is judged on the unweighted window."""
    h, w = ref.shape
    n = wdy.shape[0]
    for y_ in prange(h):
        y = np.int64(y_)
        for x in range(w):
            c = ref[y, x]
            tot = 0.0
            for k in range(n):
                v = min(max(y + wdy[k], 0), h - 1)
                u = min(max(x + wdx[k], 0), w - 1)
                d = ref[v, u] - c
                g = math.exp(
                    -(wdy[k] * wdy[k] + wdx[k] * wdx[k]) / (2 * sigma_s * sigma_s) - d * d / (2 * sigma_c * sigma_c)
                )
                wts[y, x, k] = g
                tot += g
            # the moments of the stored (float32) weights, about the mean: the one-pass
            # E[v^2] - E[v]^2 with float32 weights was off by ~1e-3 (0-255 scale), as much as a
            # texture-poor window's whole variance
            gs = 0.0
            m = 0.0
            for k in range(n):
                v = min(max(y + wdy[k], 0), h - 1)
                u = min(max(x + wdx[k], 0), w - 1)
                wts[y, x, k] = wts[y, x, k] / tot
                g = np.float64(wts[y, x, k])
                gs += g
                m += g * ref[v, u]
            m /= gs
            var = 0.0
            for k in range(n):
                v = min(max(y + wdy[k], 0), h - 1)
                u = min(max(x + wdx[k], 0), w - 1)
                e = ref[v, u] - m
                var += wts[y, x, k] * e * e
            var /= gs
            stats[y, x, 0] = m
            stats[y, x, 1] = var if var >= min_var else -1.0


def _view_cost(ref, src, wts, stats, x, y, wdy, wdx, h0, h1, h2, h3, h4, h5, h6, h7, h8):
    """``1 - NCC`` in [0, 2] of the window at ``(x, y)`` against ``src`` under the homography
    ``H`` (row-major ``h0..h8``, target pixel -> source pixel); 2 where it cannot be judged."""
    h, w = ref.shape
    hs, ws = src.shape
    vr = stats[y, x, 1]
    if vr <= 0.0:
        return 2.0
    z = h6 * x + h7 * y + h8
    if z <= 1e-9:
        return 2.0
    cu = (h0 * x + h1 * y + h2) / z
    cv = (h3 * x + h4 * y + h5) / z
    if cu < 0.0 or cv < 0.0 or cu > ws - 1.0 or cv > hs - 1.0:
        return 2.0
    # moments about the target's mean (the source matches it where it matters): the one-pass
    # formula about 0 with float32 weights lost ~1e-3 of a 0-255 variance to rounding
    mr = stats[y, x, 0]
    gs = 0.0
    ms = 0.0
    m2 = 0.0
    mrs = 0.0
    mr_ = 0.0
    for k in range(wdy.shape[0]):
        v = min(max(y + wdy[k], 0), h - 1)
        u = min(max(x + wdx[k], 0), w - 1)
        z = h6 * u + h7 * v + h8
        if z <= 1e-9:
            return 2.0
        iz = 1.0 / z
        su = min(max((h0 * u + h1 * v + h2) * iz, 0.0), ws - 1.001)
        sv = min(max((h3 * u + h4 * v + h5) * iz, 0.0), hs - 1.001)
        iu = np.int64(su)
        iv = np.int64(sv)
        fu = su - iu
        fv = sv - iv
        s = (
            (src[iv, iu] * (1 - fu) + src[iv, iu + 1] * fu) * (1 - fv)
            + (src[iv + 1, iu] * (1 - fu) + src[iv + 1, iu + 1] * fu) * fv
            - mr
        )
        r = ref[v, u] - mr
        g = wts[y, x, k]
        gs += g
        ms += g * s
        m2 += g * s * s
        mrs += g * s * r
        mr_ += g * r
    ms /= gs
    vs = m2 / gs - ms * ms
    if vs < 1e-6:
        return 2.0
    ncc = (mrs / gs - mr_ / gs * ms) / math.sqrt(vr * vs)
    return min(2.0, max(0.0, 1.0 - ncc))


def _all_costs(ref, srcs, A, b, kinv, wts, stats, geo, x, y, wdy, wdx, d, n0, n1, n2, sel, out):
    """Per-source costs of the plane ``(d, n)`` at ``(x, y)`` into ``out (S,)``; only sources with
    ``sel[j] > 0`` are computed (the rest get 2). ``geo`` = ``(source depths (S, Hs, Ws), A^-1
    (S, 3, 3), weights (S,), max_px)``: each judged cost gets ``weights[j] * min(reprojection error,
    max_px)`` (weight 0: that source votes photometrically only)."""
    rx = kinv[0, 0] * x + kinv[0, 1] * y + kinv[0, 2]
    ry = kinv[1, 0] * x + kinv[1, 1] * y + kinv[1, 2]
    rz = kinv[2, 0] * x + kinv[2, 1] * y + kinv[2, 2]
    c = d * (n0 * rx + n1 * ry + n2 * rz)  # plane n.X = c (< 0: it faces the camera)
    # m = K^-T n / c: H = A + b m^T (A = Ks R K^-1, b = Ks t)
    m0 = (kinv[0, 0] * n0 + kinv[1, 0] * n1 + kinv[2, 0] * n2) / c
    m1 = (kinv[0, 1] * n0 + kinv[1, 1] * n1 + kinv[2, 1] * n2) / c
    m2 = (kinv[0, 2] * n0 + kinv[1, 2] * n1 + kinv[2, 2] * n2) / c
    for j in range(srcs.shape[0]):
        if sel[j] <= 0.0:
            out[j] = 2.0
            continue
        out[j] = _view_cost(
            ref, srcs[j], wts, stats, x, y, wdy, wdx,
            A[j, 0, 0] + b[j, 0] * m0, A[j, 0, 1] + b[j, 0] * m1, A[j, 0, 2] + b[j, 0] * m2,
            A[j, 1, 0] + b[j, 1] * m0, A[j, 1, 1] + b[j, 1] * m1, A[j, 1, 2] + b[j, 1] * m2,
            A[j, 2, 0] + b[j, 2] * m0, A[j, 2, 1] + b[j, 2] * m1, A[j, 2, 2] + b[j, 2] * m2,
        )  # fmt: skip
        if geo[2][j] > 0.0 and out[j] < MAX_COST:
            out[j] = min(MAX_COST - 1e-3, out[j] + geo[2][j] * _reprojection(A, b, geo[0], geo[1], geo[3], j, x, y, d))


def _reprojection(A, b, srcd, Ainv, max_px, j, x, y, d):
    """Forward-backward reprojection error in target pixels of depth ``d`` at ``(x, y)`` through
    source ``j``'s depth map ``srcd[j]`` (COLMAP's geometric consistency), at most ``max_px``."""
    hs, ws = srcd.shape[1], srcd.shape[2]
    p0 = d * (A[j, 0, 0] * x + A[j, 0, 1] * y + A[j, 0, 2]) + b[j, 0]
    p1 = d * (A[j, 1, 0] * x + A[j, 1, 1] * y + A[j, 1, 2]) + b[j, 1]
    p2 = d * (A[j, 2, 0] * x + A[j, 2, 1] * y + A[j, 2, 2]) + b[j, 2]
    if p2 <= 1e-9:
        return max_px
    u = p0 / p2
    v = p1 / p2
    iu = np.int64(math.floor(u + 0.5))
    iv = np.int64(math.floor(v + 0.5))
    if iu < 0 or iv < 0 or iu >= ws or iv >= hs:
        return max_px
    ds = srcd[j, iv, iu]
    if ds <= 0.0:
        return max_px
    # the source's point back in the target: K X_t = A^-1 (d_s [u, v, 1] - b)
    q0 = ds * u - b[j, 0]
    q1 = ds * v - b[j, 1]
    q2 = ds - b[j, 2]
    r2 = Ainv[j, 2, 0] * q0 + Ainv[j, 2, 1] * q1 + Ainv[j, 2, 2] * q2
    if r2 <= 1e-9:
        return max_px
    ex = (Ainv[j, 0, 0] * q0 + Ainv[j, 0, 1] * q1 + Ainv[j, 0, 2] * q2) / r2 - x
    ey = (Ainv[j, 1, 0] * q0 + Ainv[j, 1, 1] * q1 + Ainv[j, 1, 2] * q2) / r2 - y
    return min(max_px, math.sqrt(ex * ex + ey * ey))


def _hash(a, b):
    """A uniform number in [0, 1) from two integers (splitmix64 finaliser)."""
    z = np.uint64(a) * np.uint64(0x9E3779B97F4A7C15) + np.uint64(b) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return np.float64(z >> np.uint64(11)) * (1.0 / 9007199254740992.0)


def _facing(n0, n1, n2, rx, ry, rz):
    """Unit normal turned to face the camera along the ray ``r`` (``n . r < 0``)."""
    s = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2) + 1e-12
    n0, n1, n2 = n0 / s, n1 / s, n2 / s
    if n0 * rx + n1 * ry + n2 * rz > 0:
        return -n0, -n1, -n2
    return n0, n1, n2


def _random_normal(key, salt, rx, ry, rz):
    z = 2.0 * _hash(key, salt) - 1.0
    phi = 2.0 * math.pi * _hash(key, salt + 1)
    s = math.sqrt(max(0.0, 1.0 - z * z))
    return _facing(s * math.cos(phi), s * math.sin(phi), z, rx, ry, rz)


def _init_kernel(depth, normal, kinv, inv_near, inv_far, key):
    """Random planes: inverse depth uniform in ``[inv_far, inv_near]``, normals facing the camera."""
    h, w = depth.shape
    for y_ in prange(h):
        y = np.int64(y_)
        for x in range(w):
            p = np.int64(key) * np.int64(1 << 40) + y * w + x
            depth[y, x] = 1.0 / (inv_far + (inv_near - inv_far) * _hash(p, 1))
            rx = kinv[0, 0] * x + kinv[0, 1] * y + kinv[0, 2]
            ry = kinv[1, 0] * x + kinv[1, 1] * y + kinv[1, 2]
            rz = kinv[2, 0] * x + kinv[2, 1] * y + kinv[2, 2]
            normal[y, x, 0], normal[y, x, 1], normal[y, x, 2] = _random_normal(p, 2, rx, ry, rz)


def _score_kernel(ref, srcs, A, b, kinv, wts, stats, geo, wdy, wdx, depth, normal, fallback_k, vcost, cost, nviews):
    """Per-source costs of the current planes and their cost: mean of the ``fallback_k`` best."""
    h, w = depth.shape
    s = srcs.shape[0]
    for y_ in prange(h):
        y = np.int64(y_)
        out = np.empty(s)
        sel = np.ones(s)
        for x in range(w):
            _all_costs(ref, srcs, A, b, kinv, wts, stats, geo, x, y, wdy, wdx, depth[y, x],
                       normal[y, x, 0], normal[y, x, 1], normal[y, x, 2], sel, out)  # fmt: skip
            for j in range(s):
                vcost[j, y, x] = out[j]
            srt = np.sort(out)
            k = min(fallback_k, s)
            cost[y, x] = srt[:k].mean()
            nviews[y, x] = 0


def _pass_kernel(
    ref, srcs, A, b, kinv, wts, stats, geo, wdy, wdx, rdy, rdx, rcount,
    depth, normal, vcost, cost, nviews,
    colour, it, key, inv_near, inv_far, perturb,
    good_thr, bad_thr, n_good, n_bad, beta, fallback_k,
):  # fmt: skip
    """One checkerboard half-iteration: pixels with ``(x + y) % 2 == colour`` take the best of their
    current plane, 8 propagated candidates and 6 refinements, all scored with the same per-pixel
    view weights (from the candidates' cost matrix). Reads only the other colour's planes."""
    h, w = depth.shape
    s = srcs.shape[0]
    d_lo = 1.0 / inv_near
    d_hi = 1.0 / inv_far
    for y_ in prange(h):
        y = np.int64(y_)
        cc = np.empty((8, s))
        cd = np.empty((8, 4))
        out = np.empty(s)
        wv = np.empty(s)
        ones = np.ones(s)
        for x in range((y + colour) % 2, w, 2):
            rx = kinv[0, 0] * x + kinv[0, 1] * y + kinv[0, 2]
            ry = kinv[1, 0] * x + kinv[1, 1] * y + kinv[1, 2]
            rz = kinv[2, 0] * x + kinv[2, 1] * y + kinv[2, 2]
            # 1. candidates: per region, the plane of the neighbour with the lowest cost
            nc = 0
            for r in range(8):
                best = 1e30
                bx = -1
                by = -1
                for k in range(rcount[r]):
                    qx = x + rdx[r, k]
                    qy = y + rdy[r, k]
                    if qx >= 0 and qx < w and qy >= 0 and qy < h and cost[qy, qx] < best:
                        best = cost[qy, qx]
                        bx = qx
                        by = qy
                if bx < 0:
                    continue
                n0 = normal[by, bx, 0]
                n1 = normal[by, bx, 1]
                n2 = normal[by, bx, 2]
                qrx = kinv[0, 0] * bx + kinv[0, 1] * by + kinv[0, 2]
                qry = kinv[1, 0] * bx + kinv[1, 1] * by + kinv[1, 2]
                qrz = kinv[2, 0] * bx + kinv[2, 1] * by + kinv[2, 2]
                den = n0 * rx + n1 * ry + n2 * rz
                if den >= -1e-6:
                    continue
                dp = depth[by, bx] * (n0 * qrx + n1 * qry + n2 * qrz) / den  # the plane through q, at p
                if not (dp >= d_lo and dp <= d_hi):
                    continue
                cd[nc, 0] = dp
                cd[nc, 1] = n0
                cd[nc, 2] = n1
                cd[nc, 3] = n2
                _all_costs(ref, srcs, A, b, kinv, wts, stats, geo, x, y, wdy, wdx, dp, n0, n1, n2, ones, out)
                for j in range(s):
                    cc[nc, j] = out[j]
                nc += 1
            # 2. view weights from the candidates' cost matrix (ACMH)
            nsel = 0
            for j in range(s):
                ng = 0
                nb = 0
                lw = 0.0
                for i in range(nc):
                    c = cc[i, j]
                    if c < good_thr:
                        ng += 1
                        lw += math.exp(-c * c / (2 * beta * beta))
                    elif c > bad_thr:
                        nb += 1
                wv[j] = lw / ng if (ng > n_good and nb < n_bad) else 0.0
                if wv[j] > 0:
                    nsel += 1
            if nsel == 0:
                # no source is trusted: the fallback_k best sources of the current plane or a candidate
                for j in range(s):
                    out[j] = vcost[j, y, x]
                    for i in range(nc):
                        out[j] = min(out[j], cc[i, j])
                srt = np.sort(out)
                lim = srt[min(fallback_k, s) - 1]
                for j in range(s):
                    wv[j] = 1.0 if (out[j] <= lim and out[j] < 2.0) else 0.0
            wsum = 0.0
            for j in range(s):
                wsum += wv[j]
            if wsum <= 0:
                continue
            # 3. the best of current and candidates under these weights
            cur = 0.0
            for j in range(s):
                cur += wv[j] * vcost[j, y, x]
            cur /= wsum
            bi = -1
            for i in range(nc):
                c = 0.0
                for j in range(s):
                    c += wv[j] * cc[i, j]
                c /= wsum
                if c < cur:
                    cur = c
                    bi = i
            if bi >= 0:
                depth[y, x] = cd[bi, 0]
                normal[y, x, 0] = cd[bi, 1]
                normal[y, x, 1] = cd[bi, 2]
                normal[y, x, 2] = cd[bi, 3]
                for j in range(s):
                    vcost[j, y, x] = cc[bi, j]
            # 4. refinement: random and perturbed depths and normals
            p = (np.int64(key) * np.int64(1 << 20) + it * 2 + colour) * np.int64(1 << 24) + y * w + x
            d0 = depth[y, x]
            m0 = normal[y, x, 0]
            m1 = normal[y, x, 1]
            m2 = normal[y, x, 2]
            d_rand = 1.0 / (inv_far + (inv_near - inv_far) * _hash(p, 11))
            r0, r1, r2 = _random_normal(p, 12, rx, ry, rz)
            d_pert = min(max(d0 * (1.0 + perturb * (2.0 * _hash(p, 14) - 1.0)), d_lo), d_hi)
            q0, q1, q2 = _facing(
                m0 + perturb * (2.0 * _hash(p, 15) - 1.0),
                m1 + perturb * (2.0 * _hash(p, 16) - 1.0),
                m2 + perturb * (2.0 * _hash(p, 17) - 1.0),
                rx, ry, rz,
            )  # fmt: skip
            for t in range(6):
                if t == 0:
                    dd, a0, a1, a2 = d_rand, m0, m1, m2
                elif t == 1:
                    dd, a0, a1, a2 = d0, r0, r1, r2
                elif t == 2:
                    dd, a0, a1, a2 = d_rand, r0, r1, r2
                elif t == 3:
                    dd, a0, a1, a2 = d_pert, m0, m1, m2
                elif t == 4:
                    dd, a0, a1, a2 = d0, q0, q1, q2
                else:
                    dd, a0, a1, a2 = d_pert, q0, q1, q2
                if a0 * rx + a1 * ry + a2 * rz >= -1e-6:
                    continue
                _all_costs(ref, srcs, A, b, kinv, wts, stats, geo, x, y, wdy, wdx, dd, a0, a1, a2, wv, out)
                c = 0.0
                for j in range(s):
                    c += wv[j] * out[j]
                c /= wsum
                if c < cur:
                    cur = c
                    depth[y, x] = dd
                    normal[y, x, 0] = a0
                    normal[y, x, 1] = a1
                    normal[y, x, 2] = a2
                    # the unselected sources' costs too: the next iteration's weights may pick them
                    _all_costs(ref, srcs, A, b, kinv, wts, stats, geo, x, y, wdy, wdx, dd, a0, a1, a2, ones, out)
                    for j in range(s):
                        vcost[j, y, x] = out[j]
            cost[y, x] = cur
            nviews[y, x] = nsel


if HAVE_NUMBA:
    _view_cost = _inline(_view_cost)
    _all_costs = _inline(_all_costs)
    _reprojection = _inline(_reprojection)
    _hash = _inline(_hash)
    _facing = _inline(_facing)
    _random_normal = _inline(_random_normal)
    _weights_kernel = jit_kernel(_weights_kernel, fastmath=True)
    _init_kernel = jit_kernel(_init_kernel, fastmath=True)
    _score_kernel = jit_kernel(_score_kernel, fastmath=True)
    _pass_kernel = jit_kernel(_pass_kernel, fastmath=True)


def kernels_cached() -> bool:
    """True when numba's on-disk cache holds PatchMatch's kernels (compiling them takes ~20 s on
    the first run after an install: the CLI says so first); as :func:`idnrefine.solver.fast.kernels_cached`."""
    from idnrefine.solver import fast

    return fast.kernels_cached((_weights_kernel, _init_kernel, _score_kernel, _pass_kernel))


# ------------------------------------------------------------------------------------------ driver


def _resize(img: np.ndarray, h: int, w: int) -> np.ndarray:
    """``(C, H0, W0)`` float -> ``(C, h, w)`` by area averaging (antialiased)."""
    if img.shape[-2:] == (h, w):
        return img
    t = torch.from_numpy(img)[None]
    return F.interpolate(t, (h, w), mode="area")[0].numpy()


def _scaled_K(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics of an image resized by ``(sx, sy)`` (pixel centres kept)."""
    S = np.diag([sx, sy, 1.0])
    S[0, 2], S[1, 2] = 0.5 * sx - 0.5, 0.5 * sy - 0.5
    return S @ K


def _nearest_index(n_in: int, n_out: int) -> np.ndarray:
    """Source index of each of ``n_out`` pixels resampled by nearest neighbour from ``n_in``."""
    return np.minimum((np.arange(n_out) + 0.5) * n_in / n_out, n_in - 1).astype(np.int64)


def _upsample_planes(depth: np.ndarray, normal: np.ndarray, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-neighbour upsampling of planes ``(h0, w0)``, ``(h0, w0, 3)`` to ``(h, w)`` (a plane
    keeps its identity; the next stage's refinement smooths the blocks)."""
    ys, xs = _nearest_index(depth.shape[0], h), _nearest_index(depth.shape[1], w)
    return np.ascontiguousarray(depth[ys][:, xs]), np.ascontiguousarray(normal[ys][:, xs])


def _stage_maps(image, sources, K, K_src, R, t, h, w, hs, ws, scale):
    """The images, intrinsics and homography parts of one stage (scaled by ``scale``)."""
    sh, sw = max(8, round(h * scale)), max(8, round(w * scale))
    shs, sws = max(8, round(hs * scale)), max(8, round(ws * scale))
    # float32 maps: the kernels' scalar maths is float64, but the gathers stay in cache
    ref = np.ascontiguousarray(_resize(image[None].astype(np.float32), sh, sw)[0])
    srcs = np.ascontiguousarray(_resize(sources.astype(np.float32), shs, sws))
    k_t = _scaled_K(K, sw / w, sh / h)
    k_s = np.stack([_scaled_K(K_src[j], sws / ws, shs / hs) for j in range(len(K_src))])
    kinv = np.linalg.inv(k_t)
    A = np.ascontiguousarray(k_s @ R @ kinv)
    b = np.ascontiguousarray(np.einsum("sij,sj->si", k_s, t))
    return ref, srcs, kinv, A, b


def _nearest(maps: np.ndarray, h: int, w: int) -> np.ndarray:
    """``(S, H0, W0)`` depth maps to ``(S, h, w)`` by nearest neighbour (depths are not averaged)."""
    ys, xs = _nearest_index(maps.shape[1], h), _nearest_index(maps.shape[2], w)
    return np.ascontiguousarray(maps[:, ys][:, :, xs], dtype=np.float32)


def _backend(device: str | torch.device | None, backend: str) -> tuple[torch.device, bool]:
    """The device and whether the torch back end runs (the rule in :func:`patch_match`'s docstring)."""
    if backend not in ("auto", "numba", "torch"):
        raise ValueError(f"patchmatch backend must be auto, numba or torch, got {backend!r}")
    dev = torch.device(device if device is not None else "cpu")
    if backend == "numba" and dev.type != "cpu":
        raise ValueError(f"the numba back end runs on the CPU, not {dev}")
    # numba_available: numba importable and not switched off (IDNREFINE_NO_NUMBA, as for the solver)
    return dev, backend == "torch" or (backend == "auto" and (dev.type != "cpu" or not numba_available()))


def _random_planes(h, w, kinv, inv_near, inv_far, key, device, use_torch):
    """Random start planes ``(h, w)``, ``(h, w, 3)`` float64 (the same draws on both back ends)."""
    if use_torch:
        from idnrefine.mvs.patchmatch_torch import init_planes

        d, n = init_planes(h, w, torch.as_tensor(kinv, dtype=torch.float64, device=device), inv_near, inv_far, key)
        return d.cpu().numpy(), n.cpu().numpy()
    depth, normal = np.empty((h, w)), np.empty((h, w, 3))
    _init_kernel(depth, normal, kinv, inv_near, inv_far, key)
    return depth, normal


def _passes(cfg: PatchMatchConfig, iterations: int, perturb: float) -> list[tuple[int, int, float, float]]:
    """A stage's red-black half-iterations, the one schedule of both back ends: ``(iteration,
    colour, good threshold, perturbation)``; the threshold tightens as ``exp(-it^2 / 90)`` (ACMH),
    the perturbation halves per iteration."""
    out = []
    for it in range(iterations):
        good = cfg.good_threshold * math.exp(-(it * it) / 90.0)
        out += [(it, 0, good, perturb), (it, 1, good, perturb)]
        perturb *= 0.5
    return out


def _numba_stage(
    ref, srcs, kinv, A, b, geo, wdy, wdx, regions, depth, normal,
    *, cfg, passes, key, inv_near, inv_far, min_var, device,
):  # fmt: skip
    """One stage on the numba kernels: score the start planes, then the half-iterations of
    :func:`_passes`. Returns ``depth, normal, cost, nviews`` (as :func:`patchmatch_torch.run_stage`)."""
    sh, sw = ref.shape
    s = srcs.shape[0]
    rdy, rdx, rcount = regions
    wts = np.empty((sh, sw, wdy.size), np.float32)
    stats = np.empty((sh, sw, 2), np.float32)
    _weights_kernel(ref, wdy, wdx, cfg.sigma_spatial, cfg.sigma_color, min_var, wts, stats)
    depth, normal = np.ascontiguousarray(depth, np.float64), np.ascontiguousarray(normal, np.float64)
    vcost, cost, nviews = np.empty((s, sh, sw)), np.empty((sh, sw)), np.zeros((sh, sw), np.int64)
    _score_kernel(
        ref, srcs, A, b, kinv, wts, stats, geo, wdy, wdx, depth, normal, cfg.fallback_k, vcost, cost, nviews
    )  # fmt: skip
    for it, colour, good, perturb in passes:
        _pass_kernel(
            ref, srcs, A, b, kinv, wts, stats, geo, wdy, wdx, rdy, rdx, rcount,
            depth, normal, vcost, cost, nviews,
            colour, it, key, inv_near, inv_far, perturb,
            good, cfg.bad_threshold, cfg.n_good, cfg.n_bad, cfg.beta, cfg.fallback_k,
        )  # fmt: skip
    return depth, normal, cost, nviews


def _torch_stage(*args, **kwargs):
    """One stage on the torch back end (:func:`idnrefine.mvs.patchmatch_torch.run_stage`)."""
    from idnrefine.mvs.patchmatch_torch import run_stage

    return run_stage(*args, **kwargs)


def patch_match(
    image: np.ndarray,
    sources: np.ndarray,
    K: np.ndarray,
    K_src: np.ndarray,
    src_from_tgt: np.ndarray,
    depth_min: float,
    depth_max: float,
    config: PatchMatchConfig | None = None,
    *,
    source_depths: np.ndarray | None = None,
    init: tuple[np.ndarray, np.ndarray] | None = None,
    device: str | torch.device | None = None,
    backend: str = "auto",
) -> PatchMatchResult:
    """PatchMatch stereo of one target against its sources.

    Args:
        image: ``(H, W)`` target grey intensities 0-255.
        sources: ``(S, Hs, Ws)`` source grey intensities 0-255.
        K: ``(3, 3)``; K_src: ``(S, 3, 3)``; src_from_tgt: ``(S, 4, 4)`` source-from-target poses.
        depth_min, depth_max: the depth range (widened by ``config.range_widen``).
        source_depths: ``(S, Hs', Ws')`` the sources' own depth maps (0: none), any size: the
            geometric pass (COLMAP's ``geom_consistency``): ``config.geom_stages`` starting from
            ``init``, each source's cost plus ``geom_weight * min(reprojection error, geom_max_px)``
            (``geom_max_px`` where the source has no depth there; a source whose map is all 0 has
            no geometric term).
        init: ``(depth (H, W), normal (H, W, 3))`` the photometric result to start the geometric
            pass from (pixels with depth 0 start from random planes); needed with ``source_depths``.
        device: where the torch back end runs (``"cuda"`` selects it); None: the CPU.
        backend: ``"numba"`` (the CPU kernels), ``"torch"`` (:mod:`idnrefine.mvs.patchmatch_torch`,
            the same stage vectorised, on ``device``) or ``"auto"``: torch on a non-CPU ``device``
            or where numba is missing (or ``IDNREFINE_NO_NUMBA`` is set), else numba.
    Returns:
        :class:`PatchMatchResult` at the target's resolution.
    """
    cfg = (config or PatchMatchConfig()).check()
    dev, use_torch = _backend(device, backend)
    if not (0 < depth_min < depth_max):
        raise ValueError(f"need 0 < depth_min < depth_max, got {depth_min}, {depth_max}")
    if (source_depths is None) != (init is None):
        raise ValueError("the geometric pass needs both source_depths and init")
    near, far = depth_min / cfg.range_widen, depth_max
    inv_near, inv_far = 1.0 / near, 1.0 / far
    h, w = image.shape
    s, hs, ws = sources.shape
    wdy, wdx = window_offsets(cfg.window, cfg.step)
    rdy, rdx, rcount = checkerboard_regions()
    R, t = src_from_tgt[:, :3, :3], src_from_tgt[:, :3, 3]
    geometric = source_depths is not None
    stages = cfg.geom_stages if geometric else cfg.stages
    depth = normal = None
    if init is not None:
        if init[0].shape != (h, w) or init[1].shape != (h, w, 3):
            raise ValueError(f"init maps must be ({h}, {w}) and ({h}, {w}, 3)")
        depth = np.ascontiguousarray(init[0], dtype=np.float64)
        normal = np.ascontiguousarray(init[1], dtype=np.float64)
        missing = ~(np.isfinite(depth) & (depth > 0)) | ~np.isfinite(normal).all(-1)
        if missing.any():  # random planes where the photometric pass judged nothing
            rd, rn = _random_planes(h, w, np.linalg.inv(K), inv_near, inv_far, cfg.seed * 16 + 15, dev, use_torch)
            depth[missing], normal[missing] = rd[missing], rn[missing]
        depth = np.clip(depth, near, far)
    for si, stage in enumerate(stages):
        ref, srcs, kinv, A, b = _stage_maps(image, sources, K, K_src, R, t, h, w, hs, ws, stage.scale)
        sh, sw = ref.shape
        if geometric:
            assert source_depths is not None
            srcd = _nearest(np.nan_to_num(np.asarray(source_depths)), srcs.shape[1], srcs.shape[2])
            # a source without a depth map (all 0) keeps its photometric vote, unpenalised
            gw = np.where((srcd > 0).any(axis=(1, 2)), float(cfg.geom_weight), 0.0)
            geo = (srcd, np.ascontiguousarray(np.linalg.inv(A)), gw, float(cfg.geom_max_px))
        else:
            geo = (np.zeros((s, 1, 1), np.float32), np.zeros((s, 3, 3)), np.zeros(s), 1.0)
        if depth is None:
            depth, normal = _random_planes(sh, sw, kinv, inv_near, inv_far, cfg.seed * 16 + si, dev, use_torch)
            perturb = cfg.perturbation
        else:
            assert normal is not None  # set with depth by the first stage
            depth, normal = _upsample_planes(depth, normal, sh, sw)
            perturb = cfg.fine_perturbation
        key = cfg.seed * 16 + si + (8 if geometric else 0)
        run = _torch_stage if use_torch else _numba_stage
        depth, normal, cost, nviews = run(
            ref, srcs, kinv, A, b, geo, wdy, wdx, (rdy, rdx, rcount), depth, normal,
            cfg=cfg, passes=_passes(cfg, stage.iterations, perturb), key=key, inv_near=inv_near,
            inv_far=inv_far, min_var=MIN_NCC_VAR, device=dev,
        )  # fmt: skip
    assert depth is not None and normal is not None
    if depth.shape != (h, w):  # the last stage below full resolution
        depth, normal = _upsample_planes(depth, normal, h, w)
        cost = _upsample_planes(cost, cost[..., None], h, w)[0]
        nviews = _upsample_planes(nviews.astype(np.float64), cost[..., None], h, w)[0].astype(np.int64)
    textured = window_std(image, TEXTURE_RADIUS) >= cfg.min_texture
    judged = cost < MAX_COST - 1e-6
    conf = np.exp(-(cost**2) / (2 * cfg.conf_sigma**2)) * np.minimum(1.0, nviews / cfg.min_views)
    inv = 1.0 / np.maximum(depth, 1e-12)
    # relative to each end (the docstring of end_margin)
    inside = (inv > inv_far * (1.0 + cfg.end_margin)) & (inv < inv_near / (1.0 + cfg.end_margin))
    conf = np.where(textured & judged & inside, conf, 0.0)
    return PatchMatchResult(
        depth=np.where(judged, depth, 0.0).astype(np.float32),
        normal=normal.astype(np.float32),
        cost=cost.astype(np.float32),
        views=nviews,
        confidence=conf.astype(np.float32),
    )


class PatchMatchPredictor:
    """:func:`patch_match` as a :class:`~idnrefine.mvs.prediction.Predictor`: the numba kernels for
    CPU tensors, the torch back end on the tensors' device otherwise (CUDA).

    ``geometric``: a geometric pass will follow every prediction (``MvsOptions.geometric``), so the
    photometric pass runs ``config.stages_before_geom`` instead of ``config.stages``. ``backend``: as
    :func:`patch_match`'s (``"torch"`` on CPU tensors runs the CUDA code path on the CPU)."""

    name = "patchmatch"

    def __init__(
        self, config: PatchMatchConfig | None = None, *, geometric: bool = False, backend: str = "auto"
    ) -> None:
        self.config = (config or PatchMatchConfig()).check()
        self.geometric = bool(geometric)
        _backend(None, backend)  # a bad name fails here, not at the first view
        self.backend = backend
        self._photometric = (
            dataclasses.replace(self.config, stages=tuple(self.config.stages_before_geom))
            if self.geometric
            else self.config
        )

    @torch.no_grad()
    def __call__(
        self,
        image: Tensor,
        sources: Tensor,
        K: Tensor,
        K_src: Tensor,
        src_from_tgt: Tensor,
        depth_min: float,
        depth_max: float,
        *,
        source_depths: Tensor | None = None,
        init: Prediction | None = None,
    ) -> Prediction:
        """Shapes as :class:`~idnrefine.mvs.prediction.Predictor`; runs per batch item, on the CPU's
        numba kernels or on ``image``'s device (:func:`patch_match`'s ``device``).

        With ``source_depths (B, S, 1, H, W)`` (the sources' predictions, 0 = none) and ``init``
        (the target's own photometric prediction): the geometric pass of :func:`patch_match`."""
        outs = []
        for i in range(image.shape[0]):
            geo: dict = {}
            if source_depths is not None:
                assert init is not None
                geo = {
                    "source_depths": source_depths[i, :, 0].double().cpu().numpy(),
                    "init": (
                        init.depth[i, 0].double().cpu().numpy(),
                        init.normal[i].permute(1, 2, 0).double().cpu().numpy(),
                    ),
                }
            gray = to_gray(image[i : i + 1].float().cpu())[0, 0].numpy() * 255.0
            src = to_gray(sources[i].float().cpu()).squeeze(1).numpy() * 255.0
            r = patch_match(
                gray.astype(np.float64),
                src.astype(np.float64),
                K[i].double().cpu().numpy(),
                K_src[i].double().cpu().numpy(),
                src_from_tgt[i].double().cpu().numpy(),
                depth_min,
                depth_max,
                self.config if geo else self._photometric,
                device=image.device,
                backend=self.backend,
                **geo,
            )
            outs.append(r)
        dev = image.device
        depth = torch.from_numpy(np.stack([r.depth for r in outs]))[:, None].to(dev)
        conf = torch.from_numpy(np.stack([r.confidence for r in outs]))[:, None].to(dev)
        if self.config.fitted_normals:
            normal, conf_n = fitted_normals(depth, conf, K)
        else:
            normal = torch.from_numpy(np.stack([r.normal for r in outs])).permute(0, 3, 1, 2).to(dev)
            conf_n = conf.clone()
        return Prediction(depth, normal, conf, conf_n)
