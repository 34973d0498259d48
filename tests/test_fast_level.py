"""The fused numba kernels (``solver.fast``) reproduce the torch reference level and solve."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from idnrefine.demo.planes import corrupt, four_planes
from idnrefine.geometry import neighbour_offsets
from idnrefine.solver import bilateral_affinity, fast, solve
from idnrefine.solver.solve import _solve_level, resolve_backend

pytestmark = pytest.mark.skipif(not fast.numba_available(), reason="numba not installed")

LEVEL = dict(offsets=(1, 3, 5, 10), alpha=1.0, sigma_spatial=5.0, sigma_color=50.0, decay=0.9)


def _noisy_planes(size=96, p=0.5, seed=1):
    """The four-planes scene with a share ``p`` of depths and normals replaced by noise (conf 0.05)."""
    image, K, depth, normal, _ = four_planes(size, f=float(size))
    d, n, mask = corrupt(depth, normal, p, seed)
    conf = np.where(mask, 0.05, 1.0)
    return image, K, d, n, conf, conf.copy()


def _sparse(size=96, seed=0):
    image, K, depth, normal, _ = four_planes(size, f=float(size))
    keep = np.random.default_rng(seed).random(depth.shape) < 0.05
    n = np.broadcast_to(np.array([0.0, 0.0, -1.0]), normal.shape).copy()
    return image, K, np.where(keep, depth, 0.0), n, keep.astype(float), 0.5 * keep


def _realish(seed=2):
    """Smooth random surface (sum of sines), general K (skew, fx != fy, off-centre), 5 % holes,
    1 % depth noise, noisy normals, random confidences (0 at holes) and a textured image."""
    rng = np.random.default_rng(seed)
    h, w = 70, 90
    K = np.array([[80.0, 1.5, 40.0], [0.0, 95.0, 37.0], [0.0, 0.0, 1.0]])
    v, u = np.mgrid[0:h, 0:w].astype(float)
    depth = 3 + 0.3 * np.sin(u / 9.0) + 0.2 * np.cos(v / 7.0) + 0.1 * (u > 50)
    depth *= 1 + 0.01 * rng.normal(size=depth.shape)
    depth[rng.random(depth.shape) < 0.05] = 0
    n = rng.normal(size=(h, w, 3)) * 0.1 + np.array([0.1, -0.1, -1.0])
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    image = np.clip(128 + 60 * np.sin(u / 5.0)[..., None] * np.array([1, 0.5, -1]) + rng.normal(0, 5, (h, w, 3)), 0, 255)
    has = depth > 0  # as solve()'s cleaning: no confidence without depth
    return image, K, depth, n, has * rng.uniform(0.1, 1, (h, w)), has * rng.uniform(0.1, 1, (h, w))


SCENES = {"noisy_planes": _noisy_planes, "sparse": _sparse, "realish": _realish}


def _batch(scenes, dtype):
    def t(x, kind):
        x = torch.as_tensor(np.asarray(x), dtype=dtype)
        return x.permute(2, 0, 1) if kind == 3 else (x[None] if kind == 1 else x)

    cols = list(zip(*scenes))
    image, K, d, n, cd, cn = ([t(x, k) for x in c] for c, k in zip(cols, (3, 0, 1, 3, 1, 1)))
    return [torch.stack(list(x)) for x in (d, n, cd, cn, image, K)]


def _diffs(ref, out) -> tuple[float, float, float, float]:
    """The largest differences of a level's ``out`` from ``ref``: relative in depth, absolute in the
    normals and both confidences (what :func:`_close` bounds; ``benchmarks/device_check.py`` reports them)."""
    d_ref, n_ref, cd_ref, cn_ref = ref
    d, n, cd, cn = out
    rel = (d - d_ref).abs() / d_ref.abs().clamp(min=1e-12)
    return (float(rel.max()), float((n - n_ref).abs().max()), float((cd - cd_ref).abs().max()),
            float((cn - cn_ref).abs().max()))  # fmt: skip


def _close(ref, out, depth_rtol, normal_atol, conf_atol):
    depth_rel, normal_abs, conf_d_abs, conf_n_abs = _diffs(ref, out)
    assert depth_rel < depth_rtol
    assert normal_abs < normal_atol
    assert conf_d_abs < conf_atol
    assert conf_n_abs < conf_atol


@pytest.mark.parametrize("scene", list(SCENES))
@pytest.mark.parametrize("anchor", ["current", "initial"])
@pytest.mark.parametrize("propagation,mean", [("plane", "depth"), ("blend", "depth"), ("blend", "inverse")])
def test_level_float32_matches_torch(scene, anchor, propagation, mean):
    """float32 kernels keep the affinity as bfloat16 (``fast.BF16_AFFINITY``): the reference gets
    the same weights, rounded to bfloat16."""
    d, n, cd, cn, image, K = _batch([SCENES[scene]()], torch.float32)
    kw = dict(LEVEL, iterations=4, anchor=anchor, propagation=propagation, mean=mean)
    aff = bilateral_affinity(image, LEVEL["offsets"], 5.0, 50.0).to(torch.bfloat16).float()
    ref = _solve_level(d, n, cd, cn, image, K, backend="torch", affinity=aff, **kw)
    out = _solve_level(d, n, cd, cn, image, K, backend="numba", **kw)
    _close(ref, out, 1e-4, 1e-4, 1e-4)
    assert (out[0] != d).any()  # it did something


@pytest.mark.parametrize("scene", list(SCENES))
def test_bf16_affinity_changes_a_level_by_less_than_its_rounding(scene, monkeypatch):
    """The departure bfloat16 weights make (relative error <= 2^-9 per weight), against float32
    weights, after 4 iterations on noisy input: depth within 0.1 % (median 1e-5), normals within
    1e-2 (0.6°; 99 % of pixels within 2e-3) and confidences within 3e-3. Measured: depth
    <= 3.2e-4, normals <= 6.7e-3 (p99 <= 8.8e-4), confidences <= 1.8e-3."""
    d, n, cd, cn, image, K = _batch([SCENES[scene]()], torch.float32)
    kw = dict(LEVEL, iterations=4, anchor="initial", propagation="blend", mean="inverse")
    packed = _solve_level(d, n, cd, cn, image, K, backend="numba", **kw)
    monkeypatch.setattr(fast, "BF16_AFFINITY", False)
    full = _solve_level(d, n, cd, cn, image, K, backend="numba", **kw)
    _close(full, packed, 1e-3, 1e-2, 3e-3)
    assert float((packed[1] - full[1]).abs().amax(1).flatten().quantile(0.99)) < 2e-3
    rel = (packed[0] - full[0]).abs() / full[0].clamp(min=1e-12)
    assert float(rel.median()) < 1e-5 and (rel > 0).any()  # rounded, and only just


def test_bf16_affinity_is_the_float_one_rounded_to_nearest():
    image = 255 * torch.rand(3, 23, 31, generator=torch.Generator().manual_seed(1))
    offsets = (1, 3, 5, 10)
    f32 = fast.compact_affinity(image.numpy(), offsets, 5.0, 50.0, bf16=False)
    b16 = fast.compact_affinity(image.numpy(), offsets, 5.0, 50.0)
    assert f32.dtype == np.float32 and b16.dtype == np.uint16 and fast.BF16_AFFINITY
    want = torch.from_numpy(f32).to(torch.bfloat16).float().numpy()
    assert np.array_equal(fast.widen_affinity(b16), want)
    assert fast.compact_affinity(image.double().numpy(), offsets, 5.0, 50.0, dtype=np.float64).dtype == np.float64


def test_level_float64_batch_general_K_is_exact():
    """Batch of two different scenes (and K) in float64: agreement to rounding."""
    a, b = _realish(2), _realish(5)
    b = (b[0], b[1] * np.array([[1.1, 1, 1], [1, 0.9, 1], [1, 1, 1]]), *b[2:])
    d, n, cd, cn, image, K = _batch([a, b], torch.float64)
    # every propagation x mean (the D kernel has a loop per pair), and a partial full-slope confidence
    for anchor, propagation, mean, full in (("current", "plane", "depth", 1.0), ("initial", "plane", "inverse", 1.0),
                                            ("initial", "blend", "depth", 1.0), ("initial", "blend", "inverse", 1.0),
                                            ("current", "blend", "inverse", 0.5)):
        kw = dict(LEVEL, iterations=3, anchor=anchor, propagation=propagation, mean=mean, full_slope=full)
        ref = _solve_level(d, n, cd, cn, image, K, backend="torch", **kw)
        out = _solve_level(d, n, cd, cn, image, K, backend="numba", **kw)
        _close(ref, out, 1e-10, 1e-10, 1e-10)


def test_level_reuses_a_given_full_affinity_and_leaves_inputs_alone():
    d, n, cd, cn, image, K = _batch([_noisy_planes(64)], torch.float64)
    copies = [x.clone() for x in (d, n, cd, cn)]
    aff = bilateral_affinity(image, LEVEL["offsets"], 5.0, 50.0)
    kw = dict(LEVEL, iterations=2, anchor="current")
    ref = _solve_level(d, n, cd, cn, image, K, backend="torch", affinity=aff, **kw)
    out = _solve_level(d, n, cd, cn, image, K, backend="numba", affinity=aff, **kw)
    _close(ref, out, 1e-10, 1e-10, 1e-10)
    for x, c in zip((d, n, cd, cn), copies):
        assert torch.equal(x, c)


def test_compact_affinity_is_the_symmetric_half():
    image = 255 * torch.rand(1, 3, 23, 31, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    offsets = (1, 3, 5, 10)
    full = bilateral_affinity(image, offsets)[0].numpy()
    half = fast.compact_affinity(image[0].numpy(), offsets, 5.0, 50.0, dtype=np.float64)
    dys, dxs, ch, at_j = fast.neighbour_table(offsets, compact=True)
    h, w = full.shape[1:]
    for k, (dy, dx) in enumerate(neighbour_offsets(offsets)):
        for y in range(h):
            for x in range(w):
                yj, xj = y + dy, x + dx
                inside = 0 <= yj < h and 0 <= xj < w
                want = half[ch[k], yj, xj] if (inside and at_j[k]) else (half[ch[k], y, x] if inside else 0.0)
                assert abs(full[k, y, x] - want) < 1e-14, (k, y, x)


def test_normals_from_depth_kernel_matches_geometry(monkeypatch):
    """float32 weights (the bfloat16 departure: ``test_bf16_affinity_*``). The kernel's fit mode is ``geometry.normals_from_depth`` with the bilateral affinity:
    general K, holes, and valid pixels of weight 0 (their own weight must not matter). Exact in
    float64. In float32 a few ill-conditioned fits (borders, the step) flip in both
    implementations, so there the kernel must be no further from float64 than torch's float32."""
    from idnrefine.geometry import normals_from_depth

    monkeypatch.setattr(fast, "BF16_AFFINITY", False)
    image, K, depth, _, _, _ = _realish(3)
    w = np.random.default_rng(3).uniform(0, 1, depth.shape) * (depth > 0)
    w[::7, ::5] = 0.0
    offsets = (1, 3, 5)
    out = {}
    for dtype in (torch.float64, torch.float32):
        d, _, cd, _, img, Kt = _batch([(image, K, depth, np.zeros(depth.shape + (3,)), w, w)], dtype)
        ref = normals_from_depth(d, Kt, weight=cd, offsets=offsets, affinity=bilateral_affinity(img, offsets, 5.0, 50.0))
        n, s, aff = fast.normals_from_depth_numba(d, cd, img, Kt, offsets, 5.0, 50.0)
        out[dtype] = [x.double() for x in (*ref, n, s)]
        assert aff.offsets == offsets and aff.maps[0].shape == (2 * len(offsets),) + depth.shape
    ref_n, ref_s, n, s = out[torch.float64]
    assert float((n - ref_n).abs().max()) < 1e-10
    assert float((s - ref_s).abs().max()) < 1e-10
    assert float(ref_s.max()) > 0.5 and (ref_s == 0).any()  # both branches exercised
    t_n, t_s, k_n, k_s = out[torch.float32]
    for t, k, ref in ((t_n, k_n, ref_n), (t_s, k_s, ref_s)):
        off_torch = int(((t - ref).abs().amax(1) > 1e-4).sum())
        off_kernel = int(((k - ref).abs().amax(1) > 1e-4).sum())
        assert off_kernel <= max(off_torch, 5) and off_kernel < 0.005 * depth.size


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-10), (torch.float32, 2e-5)])
def test_upsample_prior_kernel_matches_pyramid(dtype, tol):
    """Odd fine size (35x47 from 18x24), general K, coarse holes and zero confidences."""
    from idnrefine.geometry import scale_intrinsics
    from idnrefine.solver.pyramid import upsample_prior

    image, K, depth, n, cd, cn = _realish(4)
    d, n, cd, cn, img, Kt = _batch([(image[:35, :47], K, depth[:35, :47], n[:35, :47], cd[:35, :47],
                                     cn[:35, :47])], dtype)
    g = torch.Generator().manual_seed(0)
    dc = 3 + torch.rand(1, 1, 18, 24, generator=g, dtype=dtype)
    dc[torch.rand(dc.shape, generator=g) < 0.2] = 0
    nc = torch.nn.functional.normalize(torch.randn(1, 3, 18, 24, generator=g, dtype=dtype)
                                       + torch.tensor([0, 0, -2.0], dtype=dtype).view(1, 3, 1, 1), dim=1)
    cdc = torch.rand(1, 1, 18, 24, generator=g, dtype=dtype) * (dc > 0)
    cnc = torch.rand(1, 1, 18, 24, generator=g, dtype=dtype) * (torch.rand(dc.shape, generator=g) > 0.2)
    imgc = 255 * torch.rand(1, 3, 18, 24, generator=g, dtype=dtype)
    kc = scale_intrinsics(Kt, 0.5)
    ref = upsample_prior(dc, nc, cdc, cnc, imgc, kc, img, Kt, 50.0, 20.0)
    out = fast.upsample_prior_numba(dc, nc, cdc, cnc, imgc, kc, img, Kt, 50.0, 20.0)
    for r, o in zip(ref, out):
        assert r.shape == o.shape and o.dtype == dtype
        assert float((r - o).abs().max()) < tol * max(1.0, float(r.abs().max()))
    assert (ref[0] == 0).any() and (ref[0] > 0).mean(dtype=torch.float64) > 0.5


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-12), (torch.float32, 1e-5)])
def test_downsample_kernel_matches_pyramid(dtype, tol):
    """Odd size (35x47), holes, zero confidences (no weight in a block), general K."""
    from idnrefine.solver.pyramid import downsample

    image, K, depth, n, cd, cn = _realish(6)
    d, n, cd, cn, img, Kt = _batch([(image[:35, :47], K, depth[:35, :47], n[:35, :47], cd[:35, :47],
                                     cn[:35, :47])], dtype)
    cn[..., :4, :6] = 0  # whole 2x2 blocks without normal weight
    ref = downsample(d, n, cd, cn, img, Kt)
    out = fast.downsample_numba(d, n, cd, cn, img, Kt)
    for r, o in zip(ref, out):
        assert r.shape == o.shape and o.dtype == dtype
        assert float((r - o).abs().max()) < tol * max(1.0, float(r.abs().max()))
    assert (ref[3] == 0).any()


@pytest.mark.parametrize("anchor,propagation,mean", [("current", "plane", "depth"), ("initial", "plane", "depth"),
                                                    ("initial", "blend", "depth"), ("initial", "blend", "inverse")])
def test_full_pyramid_solve_matches_torch(anchor, propagation, mean, monkeypatch):
    """Through ``solve()`` (pyramid, estimated normals) on sparse input, float32 weights (the
    bfloat16 departure: ``test_bf16_affinity_*``). In float32 the torch path
    itself is ~1e-4 from float64 here (the 2x2 fits of sparse pyramids are ill-conditioned), so the
    float32 fast path is checked against float64 torch, and float64 against float64."""
    monkeypatch.setattr(fast, "BF16_AFFINITY", False)
    image, K, depth, _, _ = four_planes(128, f=128.0, seed=0)
    keep = np.random.default_rng(0).random(depth.shape) < 0.01
    sparse = np.where(keep, depth, 0.0)
    kw = dict(anchor=anchor, propagation=propagation, mean=mean)
    ref = solve(sparse, None, image, K, keep.astype(float), backend="torch", **kw)
    f64 = solve(sparse, None, image, K, keep.astype(float), backend="numba", **kw)
    f32 = solve(sparse.astype(np.float32), None, image, K, keep.astype(np.float32), backend="numba", **kw)
    assert ref.levels == f64.levels == f32.levels > 1
    np.testing.assert_allclose(f64.depth, ref.depth, rtol=1e-9)
    np.testing.assert_allclose(f64.normal, ref.normal, atol=1e-8)
    np.testing.assert_allclose(f64.confidence, ref.confidence, atol=1e-9)
    np.testing.assert_allclose(f32.depth, ref.depth, rtol=1e-4)
    np.testing.assert_allclose(f32.normal, ref.normal, atol=1e-4)
    np.testing.assert_allclose(f32.confidence, ref.confidence, atol=1e-4)


def test_full_solve_noisy_planes_float32_matches_torch_float32(monkeypatch):
    monkeypatch.setattr(fast, "BF16_AFFINITY", False)  # float32 weights, as torch's
    image, K, d, n, conf, _ = _noisy_planes(96, p=0.9)
    kw = dict(iterations=5)
    ref = solve(d.astype(np.float32), n.astype(np.float32), image, K, conf.astype(np.float32), backend="torch", **kw)
    out = solve(d.astype(np.float32), n.astype(np.float32), image, K, conf.astype(np.float32), backend="numba", **kw)
    np.testing.assert_allclose(out.depth, ref.depth, rtol=1e-4)
    np.testing.assert_allclose(out.normal, ref.normal, atol=1e-4)


def test_auto_backend_uses_torch_only_when_a_gradient_is_wanted(monkeypatch):
    d = torch.ones(1, 1, 8, 8)
    assert resolve_backend("auto", d) == "numba"
    g = d.clone().requires_grad_(True)
    assert resolve_backend("auto", g) == "torch"
    with torch.no_grad():
        assert resolve_backend("auto", g) == "numba"
    assert resolve_backend("triton", d) == "triton"
    with pytest.raises(ValueError):
        resolve_backend("cuda", d)
    monkeypatch.setenv("IDNREFINE_NO_NUMBA", "1")
    assert resolve_backend("auto", d) == "torch"


def test_auto_dispatch_keeps_gradients():
    image, K, d, n, conf, _ = _noisy_planes(24)
    dt = torch.as_tensor(d, dtype=torch.float64)[None, None].requires_grad_(True)
    nt = torch.as_tensor(n, dtype=torch.float64).permute(2, 0, 1)[None]
    it = torch.as_tensor(image, dtype=torch.float64).permute(2, 0, 1)[None]
    res = solve(dt, nt, it, torch.as_tensor(K)[None], torch.as_tensor(conf)[None, None], iterations=2)
    res.depth.sum().backward()
    assert dt.grad is not None and torch.isfinite(dt.grad).all()


def test_stacked_baseline_implements_the_same_level():
    """``benchmarks/baseline_stacked.py`` (the speed baseline) is the same maths."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "baseline_stacked.py"
    spec = importlib.util.spec_from_file_location("baseline_stacked", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    d, n, cd, cn, image, K = _batch([_realish()], torch.float64)
    for anchor in ("current", "initial"):
        kw = dict(LEVEL, iterations=3, anchor=anchor)
        ref = _solve_level(d, n, cd, cn, image, K, backend="torch", **kw)
        _close(ref, mod.stacked_level(d, n, cd, cn, image, K, **kw), 1e-10, 1e-10, 1e-10)


@pytest.mark.parametrize("size", [(70, 90), (23, 7), (9, 41)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_row_blocks_equal_rows_bit_for_bit(size, dtype, monkeypatch):
    """The D- and N-steps see a block of rows as one span per neighbour (``fast._block_span``):
    a pixel whose neighbour lies past its row's end reads the next row there, at weight 0. The
    results must be those of one span per row, bit for bit: every propagation x mean, both
    anchors, holes (the D-step's fallback pass), the plane fit, widths below the largest offset."""
    h, w = size
    rng = np.random.default_rng(h * w)
    image, K, d, n, cd, cn = _realish(3)
    sl = (slice(0, h), slice(0, w))
    scene = (image[sl], K, d[sl] * (rng.random((h, w)) > 0.2), n[sl], cd[sl], cn[sl])
    d, n, cd, cn, image, K = _batch([scene], dtype)
    cd, cn = cd * (d > 0), cn * (d > 0)

    def run(block_pixels):
        monkeypatch.setattr(fast, "BLOCK_PIXELS", block_pixels)
        outs = [fast.normals_from_depth_numba(d, cd, image, K, LEVEL["offsets"], 5.0, 50.0)[:2]]
        for anchor, propagation, mean in (("current", "plane", "depth"), ("initial", "plane", "inverse"),
                                          ("current", "blend", "depth"), ("initial", "blend", "inverse")):
            kw = dict(LEVEL, iterations=3, anchor=anchor, propagation=propagation, mean=mean, full_slope=0.5)
            outs.append(_solve_level(d, n, cd, cn, image, K, backend="numba", **kw))
        return outs

    rows, blocks, whole = run(1), run(3 * w), run(10**9)  # one row a block; three; the whole map
    for a, b, c in zip(rows, blocks, whole):
        for x, y, z in zip(a, b, c):
            assert torch.equal(x, y) and torch.equal(x, z)


@pytest.mark.parametrize("size,keep", [((70, 90), 0.03), ((70, 90), 0.6), ((23, 7), 0.5), ((9, 41), 1.0), ((1, 30), 1.0)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("block_pixels", [1, 10**9])
def test_plane_fit_pixel_by_pixel_equals_the_span_kernel_bit_for_bit(size, keep, dtype, block_pixels, monkeypatch):
    """The plane fit of a sparse level visits only its pixels with depth (``fast._fit_at_kernel``):
    its normals and support must be the span kernel's bit for bit, with the neighbours summed in
    the table's order, those outside the image left out (the spans add them at weight 0), up /
    left weights read at the neighbour; general K, weights 0 at some pixels with depth, widths
    below the largest offset, single-row blocks (the spans cut to their row) and float32 /
    bfloat16 weights."""
    h, w = size
    rng = np.random.default_rng(h * w + int(100 * keep))
    image, K, d, _, _, _ = _realish(3)
    sl = (slice(0, h), slice(0, w))
    d = d[sl] * (rng.random((h, w)) < keep)
    wt = rng.uniform(0, 1, (h, w)) * (d > 0) * (rng.random((h, w)) > 0.1)
    d, _, cd, _, img, Kt = _batch([(image[sl], K, d, np.zeros((h, w, 3)), wt, wt)], dtype)
    monkeypatch.setattr(fast, "BLOCK_PIXELS", block_pixels)
    for bf16 in (True, False):
        monkeypatch.setattr(fast, "BF16_AFFINITY", bf16)
        spans = fast.normals_from_depth_numba(d, cd, img, Kt, LEVEL["offsets"], 5.0, 50.0, per_pixel=False)[:2]
        at = fast.normals_from_depth_numba(d, cd, img, Kt, LEVEL["offsets"], 5.0, 50.0, per_pixel=True)[:2]
        for x, y in zip(spans, at):  # bytes: -0 and +0 apart
            assert torch.equal(x.view(torch.uint8), y.view(torch.uint8))
    if h * w > 100:  # the fit made (it falls back where it is singular)
        assert (spans[1] > 0).any()


def test_plane_fit_goes_pixel_by_pixel_only_where_few_pixels_have_depth(monkeypatch):
    """``per_pixel=None`` takes ``fast._fit_at_kernel`` where at most ``FIT_AT_FRACTION`` of the
    pixels have depth (per batch item), the span kernel elsewhere."""
    calls = []
    for name in ("_fit_at_nb", "_n_nb"):
        kernel = getattr(fast, name)
        monkeypatch.setattr(fast, name, lambda *a, k=kernel, n=name: (calls.append(n), k(*a))[1])
    image, K, d, _, _, _ = _realish(3)
    rng = np.random.default_rng(0)
    sparse = d * (rng.random(d.shape) < 0.5 * fast.FIT_AT_FRACTION)
    dense = d * (rng.random(d.shape) < 4 * fast.FIT_AT_FRACTION)
    items = [(image, K, x, np.zeros(d.shape + (3,)), (x > 0) * 1.0, (x > 0) * 1.0) for x in (sparse, dense)]
    dd, _, cd, _, img, Kt = _batch(items, torch.float32)
    fast.normals_from_depth_numba(dd, cd, img, Kt, LEVEL["offsets"], 5.0, 50.0)
    assert calls == ["_fit_at_nb", "_n_nb"]


@pytest.mark.parametrize("size", [(9, 7), (23, 31), (40, 90)])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_affinity_totals_are_each_pixels_weights_summed_in_table_order(size, dtype):
    """``fast.affinity_totals`` replaces the sum both steps made per iteration: every neighbour's
    weight inside the image, added in the neighbour table's order (so bit for bit), 0 outside."""
    h, w = size
    image = np.random.default_rng(w).uniform(0, 255, (3, h, w))
    offsets = LEVEL["offsets"]
    aff = fast.compact_affinity(image, offsets, 5.0, 50.0, dtype=dtype)
    wide = fast.widen_affinity(aff)
    dys, dxs, ch, at_j = fast.neighbour_table(offsets, compact=True)
    expect = np.zeros((h, w), dtype)
    for dy, dx, c, j in zip(dys, dxs, ch, at_j):
        wk = np.zeros((h, w), dtype)
        y0, y1, x0, x1 = max(0, -dy), min(h, h - dy), max(0, -dx), min(w, w - dx)  # j inside the image
        if y1 > y0 and x1 > x0:
            src = wide[c][y0 + dy : y1 + dy, x0 + dx : x1 + dx] if j else wide[c][y0:y1, x0:x1]
            wk[y0:y1, x0:x1] = src
        expect += wk
    for rows in (1, 2, fast.block_rows(w), h):
        got = fast.affinity_totals(aff, ch, at_j, dys, dxs, rows, (h, w), dtype)
        assert got.dtype == dtype
        np.testing.assert_array_equal(got, expect)


@pytest.mark.parametrize("size", [(9, 7), (30, 23), (61, 90)])
@pytest.mark.parametrize("propagation,mean", [("plane", "depth"), ("blend", "inverse")])
def test_d_step_in_place_holds_rows_back(size, propagation, mean):
    """The D-kernel writes the maps it reads (no second pair per level): each chunk of row blocks
    keeps its rows until no block reads them. In place or into other arrays, with any number of
    chunks and rows per block (a width below the largest offset wraps a span across two rows),
    the step is the same Jacobi step, bit for bit."""
    h, w = size
    rng = np.random.default_rng(h + w)
    image, K, d, n, cd, cn = _realish(4)
    d, n, cd, cn, image = (x[:h, :w] for x in (d, n, cd, cn, image))
    d = (d * (rng.random((h, w)) > 0.2)).astype(np.float32)  # holes: the fallback pass reads too
    cd, cn = (np.where(d > 0, x, 0).astype(np.float32) for x in (cd, cn))
    n = np.ascontiguousarray(n.transpose(2, 0, 1), np.float32)
    offsets = LEVEL["offsets"]
    aff = fast.compact_affinity(np.ascontiguousarray(image.transpose(2, 0, 1)), offsets, 5.0, 50.0)
    dys, dxs, ch, at_j = fast.neighbour_table(offsets, compact=True)
    kinv = np.linalg.inv(K)
    from idnrefine.solver.steps import MAX_DEPTH_RATIO, PLANE_EPS

    def step(rows, chunks, in_place):
        tot = fast.affinity_totals(aff, ch, at_j, dys, dxs, rows, (h, w), np.float32)
        dd, cc = d.copy(), cd.copy()
        od, oc = (dd, cc) if in_place else (np.full_like(d, np.nan), np.full_like(cd, np.nan))
        fast._d_nb(dd, n, cc, cn, dd, cc, aff, ch, at_j, tot, dys, dxs, kinv, 1.0, 0.9, PLANE_EPS,
                   MAX_DEPTH_RATIO, 1e-6, 0.5 if propagation == "blend" else 0.0, mean == "inverse", od, oc, rows, chunks)
        return od, oc

    ref = step(1, 1, False)
    for rows in (1, 2, fast.block_rows(w)):
        for chunks in (1, 2, 3, 7, 1000):
            for in_place in (False, True):
                od, oc = step(rows, chunks, in_place)
                assert np.array_equal(od, ref[0]) and np.array_equal(oc, ref[1]), (rows, chunks, in_place)


def test_numba_kernels_take_rays_with_unit_z():
    """The neighbour loops take every ray's z as 1 (``fast.unit_rz``): a K whose last row is not
    (0, 0, 1) goes to torch under ``auto`` and is refused, in words, by the numba backend."""
    image, K, d, n, conf, _ = _noisy_planes(24)
    t = lambda x: torch.as_tensor(x, dtype=torch.float32)  # noqa: E731
    dt, it, ct = t(d)[None, None], t(image).permute(2, 0, 1)[None], t(conf)[None, None]
    ks = t(K)[None]
    assert fast.pinhole(ks) and resolve_backend("auto", dt, K=ks) == "numba"
    odd = ks.clone()
    odd[0, 2, 0] = 1e-3  # a projective K no camera model writes
    assert not fast.pinhole(odd) and resolve_backend("auto", dt, K=odd) == "torch"
    assert not fast.pinhole(torch.zeros(1, 3, 3))  # singular: not ours to word
    with pytest.raises(ValueError, match=r"last row is \(0, 0, 1\)"):
        solve(dt, None, it, odd, ct, backend="numba", iterations=1)
    out = solve(dt, None, it, odd, ct, iterations=1)  # auto: the torch reference
    ref = solve(dt, None, it, odd, ct, iterations=1, backend="torch")
    assert torch.equal(out.depth, ref.depth)


@pytest.mark.parametrize("size", [(8, 10), (9, 7), (33, 64)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_downsample_row_loops_equal_the_pixel_loop_bit_for_bit(size, dtype):
    """Pooling without normals (the pyramid's case) runs its full 2x2 blocks in branch-free row
    loops; with normals every pixel goes through the general loop. Depth, confidence and image
    must come out bit for bit the same (odd sizes: the last row / column by the general loop)."""
    h, w = size
    g = torch.Generator().manual_seed(h * w)
    d = torch.rand(1, 1, h, w, generator=g, dtype=dtype) * 3
    cd = torch.rand(1, 1, h, w, generator=g, dtype=dtype)
    d[..., ::3, ::2] = 0.0  # holes: no weight there
    cd[d == 0] = 0.0
    cd[..., :2, :2] = 0.0  # a block without any weight
    img = torch.rand(1, 3, h, w, generator=g, dtype=dtype) * 255
    img[..., 0, 0] = -0.0
    K = torch.tensor([[[20.0, 0, w / 2], [0, 20.0, h / 2], [0, 0, 1]]], dtype=dtype)
    n = torch.nn.functional.normalize(torch.rand(1, 3, h, w, generator=g, dtype=dtype) - 0.5, dim=1)
    rows = fast.downsample_numba(d, None, cd, None, img, K)
    pixels = fast.downsample_numba(d, n, cd, cd.clone(), img, K)
    for a, b in zip((rows[0], rows[2], rows[4]), (pixels[0], pixels[2], pixels[4])):
        assert torch.equal(a, b) and torch.equal(torch.signbit(a), torch.signbit(b))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("bf16", [None, False])
def test_affinity_of_a_colour_guide_in_one_pass_equals_the_channel_passes(dtype, bf16):
    """A 3-channel guide's weights are made in one loop per row and neighbour; any other guide by
    channel passes. A fourth channel of zeros adds exactly +0 to every colour distance, so the
    channel passes over it must give the one-pass weights bit for bit (odd sizes, an offset wider
    than the image, NaN, inf and -0 pixels)."""
    g = np.random.default_rng(7)
    image = (g.random((3, 19, 26)) * 255).astype(dtype)
    image[0, 2, 3], image[1, 4, 5], image[2, 6, 6], image[1, 0, 0] = np.nan, np.inf, -0.0, 1e-30
    four = np.concatenate([image, np.zeros((1,) + image.shape[1:], dtype)])
    for offsets in ((1, 3, 5, 10), (2, 30)):
        one = fast.compact_affinity(image, offsets, 5.0, 50.0, dtype=dtype, bf16=bf16)
        passes = fast.compact_affinity(four, offsets, 5.0, 50.0, dtype=dtype, bf16=bf16)
        assert one.dtype == passes.dtype and np.array_equal(one.view(np.uint8), passes.view(np.uint8))
    assert np.count_nonzero(one) > 0


def test_a_weight_narrows_to_bfloat16_rounding_ties_to_even():
    """The affinity's per-weight rounding (``fast._narrow_weight``, both paths) is torch's bfloat16:
    ties (low 16 bits 0x8000) go to the even neighbour, which random weights almost never hit."""
    numba = pytest.importorskip("numba")

    @numba.njit
    def narrow(vals, out):
        for i in range(vals.shape[0]):
            out[i] = fast._narrow_weight(vals[i], out)

    bits = np.array([0x3F808000, 0x3F818000, 0x3F80_7FFF, 0x3F80_8001, 0x0000_8000, 0x7F7F_7FFF], np.uint32)
    rnd = np.random.default_rng(3).random(1000, np.float32)
    vals = np.concatenate([bits.view(np.float32), rnd, np.zeros(1, np.float32)])
    out = np.empty(vals.shape, np.uint16)
    narrow(vals, out)
    want = torch.from_numpy(vals).to(torch.bfloat16).view(torch.int16).numpy().view(np.uint16)
    assert np.array_equal(out, want)
    assert list(out[:2]) == [0x3F80, 0x3F82]
    f64 = np.empty(3, np.float64)
    narrow(np.array([0.1, 0.2, 0.3]), f64)  # float weights are stored as they are
    assert list(f64) == [0.1, 0.2, 0.3]
