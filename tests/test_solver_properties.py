"""The properties of docs/solver.md, and the cases issue 2 lists, on analytic planar scenes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from idnrefine.demo.planes import corrupt, four_planes, intrinsics, plane_maps
from idnrefine.geometry import neighbour_offsets, shift
from idnrefine.solver import bilateral_affinity, solve


def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1, 1)))


def _t(x, dtype=torch.float32):
    """numpy (H,W) / (H,W,3) / (3,3) -> batched torch."""
    x = torch.as_tensor(np.asarray(x), dtype=dtype)
    if x.dim() == 2 and x.shape != (3, 3):
        return x[None, None]
    if x.dim() == 3:
        return x.permute(2, 0, 1)[None]
    return x[None]


@pytest.mark.parametrize("normal", [(0.0, 0.0, -1.0), (0.5, -0.3, -1.0)])
@pytest.mark.parametrize("iterations", [1, 10])
def test_exact_plane_is_fixed_point(normal, iterations):
    h, w = 60, 80
    K = intrinsics(h, w, 70.0)
    depth, n = plane_maps(K, h, w, normal, 2.0)
    image = np.full((h, w, 3), 128.0)
    res = solve(depth.astype(np.float32), n.astype(np.float32), image, K, np.ones((h, w), np.float32),
                iterations=iterations)
    # float32: depths carry ~1e-7 relative error, the 2x2 plane solve a few 1e-6 in the normal
    assert np.abs(res.depth - depth).max() / depth.min() < 1e-5
    assert np.abs(res.normal - n).max() < 1e-4
    assert np.all(res.confidence == 1.0)


def test_exact_plane_fixed_point_float64_is_exact():
    h, w = 40, 50
    K = intrinsics(h, w, 60.0)
    depth, n = plane_maps(K, h, w, (0.3, 0.2, -1.0), 3.0)
    res = solve(depth, n, np.full((h, w, 3), 50.0), K, np.ones((h, w)))
    assert res.depth.dtype == np.float64
    assert np.abs(res.depth - depth).max() / depth.min() < 1e-12
    assert np.abs(res.normal - n).max() < 1e-10


@pytest.mark.parametrize("anchor", ["current", "initial"])
def test_four_planes_95_percent_noise(anchor):
    """The paper's proof of concept: 95 % of depths and normals replaced by random values.

    Measured (seed 1, defaults): mean Abs Rel per region 0.61/0.32/0.33/0.45 -> 0.0006/0.0002/
    0.0002/0.0003 with anchor="current" (0.0045/0.0005/0.0007/0.0023 with "initial"); normal error
    of the corrupted pixels 59° -> 0.16° (1.6°). The paper-literal single-scale solver reaches
    only 0.16/0.02/0.05/0.09 (docs/solver.md measured 0.11 mean). Thresholds: each region's error
    under 3 % of its initial error and under 0.01 absolute, corrupted normals under 5°.
    """
    image, K, depth, normal, labels = four_planes(200)
    d, n, mask = corrupt(depth, normal, 0.95, seed=1)
    conf = np.where(mask, 0.05, 1.0).astype(np.float32)
    res = solve(d.astype(np.float32), n.astype(np.float32), image, K, conf, anchor=anchor)
    before = np.abs(d - depth) / depth
    after = np.abs(res.depth - depth) / depth
    for region in range(4):
        m = labels == region
        assert after[m].mean() < 0.03 * before[m].mean(), region
        assert after[m].mean() < 0.01, region
    assert _angle(n, normal)[mask].mean() > 45
    assert _angle(res.normal, normal)[mask].mean() < 5.0


def test_single_scale_option_is_the_paper_solver_and_helps_less():
    image, K, depth, normal, labels = four_planes(200)
    d, n, mask = corrupt(depth, normal, 0.95, seed=1)
    conf = np.where(mask, 0.05, 1.0).astype(np.float32)
    single = solve(d.astype(np.float32), n.astype(np.float32), image, K, conf, levels=1)
    assert single.levels == 1
    before = (np.abs(d - depth) / depth).mean()
    after = (np.abs(single.depth - depth) / depth).mean()
    assert after < 0.75 * before  # an improvement, far from the pyramid's (see the test above)


@pytest.mark.parametrize("seed", [0, 1])
def test_sparse_half_percent_is_densified_everywhere(seed):
    """0.5 % valid pixels scattered over four planes (320x240, ~380 points).

    Measured: coverage 100 %, mean Abs Rel 0.0002–0.0006, 95th percentile < 0.002 at 480x480;
    thresholds leave a margin of ~10x for other seeds and sizes: every pixel filled, mean Abs Rel
    < 0.01, 95th percentile < 0.03 (accurate far from the points, not just near them).
    """
    image, K, depth, _, labels = four_planes(320, f=320.0, seed=seed)
    image, depth, labels = image[40:280], depth[40:280], labels[40:280]
    K = K.copy()
    K[1, 2] -= 40
    rng = np.random.default_rng(seed)
    keep = rng.random(depth.shape) < 0.005
    sparse = np.where(keep, depth, 0).astype(np.float32)
    res = solve(sparse, None, image, K, keep.astype(np.float32))
    assert (res.depth > 0).all()
    err = np.abs(res.depth - depth) / depth
    assert err.mean() < 0.01
    assert np.percentile(err, 95) < 0.03
    far = np.ones_like(keep)
    # pixels more than 8 px from any point are as accurate as the rest
    from scipy.ndimage import distance_transform_edt

    far = distance_transform_edt(~keep) > 8
    assert err[far].mean() < 0.01
    assert ((res.confidence > 0) & (res.confidence <= 1)).all()


def test_confidence_is_higher_at_measurements_than_far_from_them():
    image, K, depth, _, _ = four_planes(200, f=200.0)
    rng = np.random.default_rng(3)
    keep = rng.random(depth.shape) < 0.02
    res = solve(np.where(keep, depth, 0).astype(np.float32), None, image, K, keep.astype(np.float32))
    assert res.confidence[keep].mean() > res.confidence[~keep].mean()


def _grad_inputs(h: int, w: int, seed: int):
    """Float64 maps near a slanted plane: depth, normal, image, K, two confidences."""
    torch.manual_seed(seed)
    K = torch.tensor(intrinsics(h, w, 10.0))[None]
    depth0, n0 = plane_maps(intrinsics(h, w, 10.0), h, w, (0.2, 0.1, -1.0), 2.0)
    depth = (torch.tensor(depth0) * (1 + 0.05 * torch.rand(h, w, dtype=torch.float64)))[None, None]
    normal = torch.tensor(n0).permute(2, 0, 1)[None] + 0.05 * torch.randn(1, 3, h, w, dtype=torch.float64)
    normal = normal / normal.norm(dim=1, keepdim=True)
    image = 120 + 8 * torch.rand(1, 3, h, w, dtype=torch.float64)  # contrast the affinity leaves > 0.1
    cd = 0.2 + 0.8 * torch.rand(1, 1, h, w, dtype=torch.float64)
    cn = 0.2 + 0.8 * torch.rand(1, 1, h, w, dtype=torch.float64)
    return depth, normal, image, K, cd, cn


@pytest.mark.parametrize(
    "variant",
    [dict(), dict(anchor="initial", propagation="blend", mean="inverse")],  # the paper's; the runner's
    ids=["paper", "runner"],
)
def test_gradcheck_whole_solve(variant):
    """The whole pyramid solve, by gradcheck's fast mode (a random projection ``v^T J u`` of the
    Jacobian against finite differences; the full Jacobian of 500 outputs took 100 s). The steps
    are checked entry by entry below."""
    depth, normal, image, K, cd, cn = _grad_inputs(9, 11, seed=0)
    args = [t.clone().requires_grad_(True) for t in (depth, normal, cd, cn)]

    def f(d, n, c1, c2):
        r = solve(d, n, image, K, c1, c2, iterations=2, offsets=(1, 3), levels=2, **variant)
        return r.depth, r.normal, r.confidence

    for _ in range(2):  # two random projections
        assert torch.autograd.gradcheck(f, args, eps=1e-6, atol=1e-5, rtol=1e-3, fast_mode=True)


#: the steps' checkerboard offsets in the gradchecks below (a 5x6 map holds both)
STEP_OFFSETS = (1, 2)


def _step_inputs(seed: int):
    """5x6 float64 maps for one step: ``(depth, K, affinity, rays, leaves)``, ``leaves`` the four
    differentiated inputs (depth, normal, conf_d, conf_n) as fresh leaf tensors."""
    from idnrefine.geometry import rays

    depth, normal, image, K, cd, cn = _grad_inputs(5, 6, seed=seed)
    aff = bilateral_affinity(image, STEP_OFFSETS, 3.0, 50.0)
    leaves = [t.clone().requires_grad_(True) for t in (depth, normal, cd, cn)]
    return depth, K, aff, rays(K, 5, 6), leaves


@pytest.mark.parametrize("propagation", ["plane", "blend"])
@pytest.mark.parametrize("mean", ["depth", "inverse"])
def test_gradcheck_d_step(propagation, mean):
    """The D-step's full Jacobian against finite differences (depth, normals, confidences, anchor)."""
    from idnrefine.solver.steps import d_step

    depth, K, aff, rays, args = _step_inputs(seed=1)

    def f(d, n, c1, c2):
        return d_step(d, n, c1, c2, depth, c1, rays, K, aff, STEP_OFFSETS, 0.5, propagation=propagation, mean=mean)

    assert torch.autograd.gradcheck(f, args, eps=1e-6, atol=1e-5, rtol=1e-3)


def test_gradcheck_n_step():
    """The N-step's closed-form plane fit, full Jacobian (depth, normals, confidences)."""
    from idnrefine.solver.steps import n_step

    _, K, aff, rays, args = _step_inputs(seed=2)

    def f(d, n, c1, c2):
        return n_step(d, n, c1, n, c2, rays, K, aff, STEP_OFFSETS, 0.5)

    assert torch.autograd.gradcheck(f, args, eps=1e-6, atol=1e-5, rtol=1e-3)


def test_batch_of_two_with_different_K_equals_single_solves():
    h, w = 48, 64
    Ks, ds, ns, ims = [], [], [], []
    for i, (f, normal) in enumerate([(60.0, (0.2, 0.0, -1.0)), (90.0, (0.0, 0.4, -1.0))]):
        K = intrinsics(h, w, f)
        K[0, 2] += 3 * i
        d, n = plane_maps(K, h, w, normal, 2.0 + i)
        d, n, _ = corrupt(d, n, 0.3, seed=i)
        Ks.append(K), ds.append(d), ns.append(n), ims.append(np.full((h, w, 3), 100.0 + 50 * i))
    conf = np.full((h, w), 0.7, np.float32)
    batch = solve(torch.stack([_t(d)[0] for d in ds]), torch.stack([_t(n)[0] for n in ns]),
                  torch.stack([_t(im)[0] for im in ims]), torch.stack([_t(K)[0] for K in Ks]),
                  torch.stack([_t(conf)[0]] * 2))
    for i in range(2):
        single = solve(ds[i].astype(np.float32), ns[i].astype(np.float32), ims[i], Ks[i], conf)
        np.testing.assert_allclose(batch.depth[i, 0].numpy(), single.depth, rtol=1e-5)
        np.testing.assert_allclose(batch.normal[i].permute(1, 2, 0).numpy(), single.normal, atol=1e-5)


def test_scale_equivariance():
    image, K, depth, normal, _ = four_planes(100, f=100.0)
    d, n, mask = corrupt(depth, normal, 0.5, seed=2)
    conf = np.where(mask, 0.1, 1.0)
    a = solve(d, n, image, K, conf)
    b = solve(d * 37.5, n, image, K, conf)
    np.testing.assert_allclose(b.depth, 37.5 * a.depth, rtol=1e-9)
    np.testing.assert_allclose(b.normal, a.normal, atol=1e-9)
    np.testing.assert_allclose(b.confidence, a.confidence, atol=1e-9)


def test_all_zero_confidence_changes_nothing():
    image, K, depth, normal, _ = four_planes(60, f=60.0)
    d, n, _ = corrupt(depth, normal, 0.5, seed=4)
    res = solve(d.astype(np.float32), n.astype(np.float32), image, K, np.zeros(d.shape, np.float32))
    np.testing.assert_array_equal(res.depth, d.astype(np.float32))
    np.testing.assert_allclose(res.normal, n, atol=1e-6)
    assert (res.confidence == 0).all()


def test_nan_inf_negative_inputs_are_missing_data():
    image, K, depth, normal, _ = four_planes(80, f=80.0)
    d = depth.astype(np.float32).copy()
    n = normal.astype(np.float32).copy()
    c = np.ones_like(d)
    d[10:20, 10:20] = np.nan
    d[30:35, 50:60] = np.inf
    d[60:65, 5:15] = -1.0
    d[0, :] = 0.0
    n[40:45, 40:45] = np.nan
    c[70:75, 70:75] = np.nan
    image = image.copy()
    image[5, 5] = np.nan  # a bad guide pixel must not poison its neighbours either
    res = solve(d, n, np.nan_to_num(image), K, c)
    assert np.isfinite(res.depth).all() and np.isfinite(res.normal).all() and np.isfinite(res.confidence).all()
    assert (res.depth > 0).all()
    holes = ~np.isfinite(d) | (d <= 0)
    assert (np.abs(res.depth - depth) / depth)[holes].mean() < 0.01


@pytest.mark.parametrize("shape", [(1, 1), (1, 7), (7, 300), (3, 5), (33, 2)])
def test_odd_sizes(shape):
    h, w = shape
    K = intrinsics(h, w, 50.0)
    depth, normal = plane_maps(K, h, w, (0.1, 0.2, -1.0), 2.0)
    d = depth.astype(np.float32).copy()
    d.ravel()[::3] = 0
    res = solve(d, None, np.full((h, w, 3), 90.0), K, (d > 0).astype(np.float32))
    assert res.depth.shape == (h, w) and res.normal.shape == (h, w, 3) and res.confidence.shape == (h, w)
    assert np.isfinite(res.depth).all() and np.isfinite(res.normal).all()
    if h * w > 1:
        assert (res.depth > 0).all()
        assert (np.abs(res.depth - depth) / depth).max() < 0.05


def test_border_pixels_are_filled_from_inside_without_wrap_around():
    h, w = 40, 60
    K = intrinsics(h, w, 50.0)
    depth, normal = plane_maps(K, h, w, (0.4, 0.0, -1.0), 2.0)
    d = depth.astype(np.float32).copy()
    d[:, :3] = 0   # left border missing
    d[:, -1] = 10 * depth[:, -1]  # a far-off right column; wrap-around would drag the left border
    conf = (d > 0).astype(np.float32)
    image = np.full((h, w, 3), 120.0)
    res = solve(d, normal.astype(np.float32), image, K, conf, levels=1)
    assert np.abs(res.depth[:, :3] - depth[:, :3]).max() / depth.min() < 1e-3


def test_shift_has_no_wrap_around():
    x = torch.arange(12.0).view(1, 1, 3, 4)
    y = shift(x, 0, 1)
    assert y[0, 0, 0].tolist() == [1, 2, 3, 0]
    y = shift(x, -1, 0)
    assert y[0, 0, :, 0].tolist() == [0, 0, 4]
    assert (shift(x, 0, 10) == 0).all()


def test_affinity_is_edge_aware_and_never_denormal():
    image = torch.zeros(1, 3, 8, 8)
    image[..., 4:] = 255.0
    aff = bilateral_affinity(image, (1, 3))
    k = neighbour_offsets((1, 3)).index((0, 1))
    assert aff[0, k, 0, 2] == pytest.approx(np.exp(-1 / 5.0), rel=1e-6)
    across = aff[0, k, 0, 3]
    assert 0 < across < 1e-8 and across > torch.finfo(torch.float32).tiny
    assert (aff[0, k, :, -1] == 0).all()  # neighbours outside the image do not exist


def test_numpy_and_torch_entry_points_agree():
    image, K, depth, normal, _ = four_planes(64, f=64.0)
    d, n, mask = corrupt(depth, normal, 0.4, seed=5)
    conf = np.where(mask, 0.1, 0.9).astype(np.float32)
    a = solve(d.astype(np.float32), n.astype(np.float32), image, K, conf)
    b = solve(_t(d), _t(n), _t(image), _t(K), _t(conf))
    assert isinstance(a.depth, np.ndarray) and isinstance(b.depth, torch.Tensor)
    np.testing.assert_allclose(a.depth, b.depth[0, 0].numpy(), rtol=1e-6)


def test_bad_arguments_raise():
    with pytest.raises(ValueError):
        solve(torch.ones(1, 2, 4, 4), None, torch.zeros(1, 3, 4, 4), torch.eye(3)[None], torch.ones(1, 1, 4, 4))
    with pytest.raises(ValueError):
        solve(np.ones((4, 4)), None, np.zeros((4, 4, 3)), np.eye(3), np.ones((4, 4)), anchor="middle")


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cpu_and_cuda_agree():
    image, K, depth, normal, _ = four_planes(128, f=128.0)
    rng = np.random.default_rng(0)
    keep = rng.random(depth.shape) < 0.02
    args = (_t(np.where(keep, depth, 0)), None, _t(image), _t(K), _t(keep.astype(np.float32)))
    cpu = solve(*args)
    gpu = solve(*[None if a is None else a.cuda() for a in args])
    np.testing.assert_allclose(gpu.depth.cpu().numpy(), cpu.depth.numpy(), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(gpu.normal.cpu().numpy(), cpu.normal.numpy(), atol=1e-3)


def test_facing_normal_with_positive_nz_is_a_fixed_point():
    """A ceiling seen by a camera pitched down: the facing normal has n_z > 0.

    The slope parameterisation n ∝ (a, b, -1) cannot express it; the N-step must return the same
    plane turned to face the camera, not a clipped wrong plane.
    """
    h, w = 30, 40
    K = intrinsics(h, w, 40.0)
    K[1, 2] = h + 20.0  # every ray points up: ṽ < -0.5
    n = np.array([0.0, 1.0, 0.2])
    n /= np.linalg.norm(n)
    depth, normal = plane_maps(K, h, w, n, 1.5)
    assert (depth > 0).all()
    res = solve(depth.astype(np.float32), normal.astype(np.float32), np.full((h, w, 3), 80.0), K,
                np.ones((h, w), np.float32))
    assert np.abs(res.depth - depth).max() / depth.min() < 1e-4
    assert _angle(res.normal, normal).max() < 0.1
    est = solve(depth.astype(np.float32), None, np.full((h, w, 3), 80.0), K, np.ones((h, w), np.float32))
    assert np.median(_angle(est.normal, normal)) < 1.0
