"""Geometric consistency: agreement, free-space violations, occlusion and outside masking, rules."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from idnrefine.confidence.geometric import combine_evidence, geometric_confidence, source_evidence

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _t(a, dtype=torch.float64):
    a = np.asarray(a)
    t = torch.as_tensor(a, dtype=dtype)
    if a.ndim == 2 and a.shape in ((3, 3), (4, 4)):
        return t[None]
    return t[None, None] if a.ndim == 2 else t.permute(2, 0, 1)[None]


def _args(scene, target=0):
    v = scene.views[target]
    srcs = [s for i, s in enumerate(scene.views) if i != target]
    return (_t(v.depth), _t(v.K), _t(v.cam_from_world), [_t(s.depth) for s in srcs], [_t(s.K) for s in srcs],
            [_t(s.cam_from_world) for s in srcs])


def test_consistent_views_give_full_confidence(synthetic_plane_scene):
    d, K, T, sd, sK, sT = _args(synthetic_plane_scene())
    g = geometric_confidence(d, K, T, sd, sK, sT)
    seen = g.observed > 0
    assert seen.float().mean() > 0.8
    assert g.depth[seen].min() > 0.95
    # no evidence: neutral value (default 1)
    assert torch.all(g.depth[~seen] == 1.0)


@pytest.mark.parametrize("factor", [1.1, 0.9, 1.5, 0.6])
def test_shifted_depth_gets_zero(synthetic_plane_scene, factor):
    d, K, T, sd, sK, sT = _args(synthetic_plane_scene())
    g = geometric_confidence(d * factor, K, T, sd, sK, sT, unobserved=0.5)
    seen = g.observed > 0
    assert seen.float().mean() > 0.5
    assert g.depth[seen].max() == 0.0


def test_behind_surface_needs_free_space_check(synthetic_plane_scene):
    """A point behind the source's surface is excused as occluded, unless the source's own points
    lie on the target's ray in front of it (the splat test)."""
    d, K, T, sd, sK, sT = _args(synthetic_plane_scene())
    e = source_evidence(d * 1.2, K, T, sd[0], sK[0], sT[0], free_space=False)
    assert not e.observed.any()  # every pixel excused as occluded
    e = source_evidence(d * 1.2, K, T, sd[0], sK[0], sT[0], free_space=True)
    assert e.observed.float().mean() > 0.5 and e.depth[e.observed].max() == 0


def test_occluded_and_outside_pixels_are_masked(synthetic_plane_scene):
    scene = synthetic_plane_scene()
    d, K, T, sd, sK, sT = _args(scene)
    src = sd[0].clone()
    # the source sees something much closer in its left half: the target's points there are hidden
    src[..., :, : src.shape[-1] // 2] *= 0.5
    e = source_evidence(d, K, T, src, sK[0], sT[0], free_space=False)
    uv_hidden = ~e.observed & (d > 0)
    assert uv_hidden.float().mean() > 0.2
    assert torch.all(e.depth[uv_hidden] == 0)
    # a source with no depth in a region gives no evidence there; an empty source none at all
    e = source_evidence(d, K, T, torch.zeros_like(src), sK[0], sT[0])
    assert not e.observed.any()
    # a source looking the other way: everything is outside / behind it
    T_back = sT[0].clone()  # turned 180 degrees about its y axis
    T_back[:, :3, :] = torch.diag(torch.tensor([-1.0, 1.0, -1.0], dtype=T_back.dtype)) @ T_back[:, :3, :]
    e = source_evidence(d, K, T, sd[0], sK[0], T_back)
    assert not e.observed.any()
    g = geometric_confidence(d, K, T, [sd[0]], [sK[0]], [T_back], unobserved=0.3)
    assert torch.allclose(g.depth, torch.full_like(g.depth, 0.3))


def test_missing_target_depth_has_zero_confidence(synthetic_plane_scene):
    d, K, T, sd, sK, sT = _args(synthetic_plane_scene())
    d[..., :10, :] = 0
    g = geometric_confidence(d, K, T, sd, sK, sT)
    assert torch.all(g.depth[..., :10, :] == 0)


def test_rules_strict_vs_robust():
    ev = torch.tensor([1.0, 0.9, 0.0]).view(1, 3, 1, 1)
    obs = torch.ones_like(ev, dtype=torch.bool)
    assert combine_evidence(ev, obs, rule="min")[0].item() == 0.0
    assert combine_evidence(ev, obs, rule="kth", k=2)[0].item() == pytest.approx(0.9)
    assert combine_evidence(ev, obs, rule="kth", k=1)[0].item() == pytest.approx(1.0)
    assert combine_evidence(ev, obs, rule="mean")[0].item() == pytest.approx(1.9 / 3)
    # unobserved views do not count; fewer than k observing: their minimum
    obs2 = torch.tensor([True, False, False]).view(1, 3, 1, 1)
    assert combine_evidence(ev, obs2, rule="kth", k=2)[0].item() == pytest.approx(1.0)
    assert combine_evidence(ev, obs2, rule="min")[0].item() == pytest.approx(1.0)
    conf, n = combine_evidence(ev, torch.zeros_like(obs), rule="kth", unobserved=0.25)
    assert conf.item() == pytest.approx(0.25) and n.item() == 0
    with pytest.raises(ValueError):
        combine_evidence(ev, obs, rule="median")


def test_agreement_is_linear_in_relative_error(synthetic_plane_scene):
    d, K, T, sd, sK, sT = _args(synthetic_plane_scene())
    e = source_evidence(d * 1.005, K, T, sd[0], sK[0], sT[0], tau=0.02, free_space=False)
    # the point is 0.5 % farther; in the source its depth differs by about that much
    assert e.depth[e.observed].mean().item() == pytest.approx(0.75, abs=0.08)


def test_normal_agreement(synthetic_plane_scene):
    scene = synthetic_plane_scene()
    v = scene.views[0]
    s = scene.views[1]
    d, K, T = _t(v.depth), _t(v.K), _t(v.cam_from_world)
    n = _t(v.normal)
    e = source_evidence(d, K, T, _t(s.depth), _t(s.K), _t(s.cam_from_world), normal=n, src_normal=_t(s.normal))
    assert e.normal[e.observed].min() > 0.9 and e.normal[e.observed].mean() > 0.98
    tilted = torch.nn.functional.normalize(n + torch.tensor([0.6, 0.0, 0.0], dtype=n.dtype).view(1, 3, 1, 1), dim=1)
    e = source_evidence(d, K, T, _t(s.depth), _t(s.K), _t(s.cam_from_world), normal=tilted, src_normal=_t(s.normal))
    assert e.normal[e.observed].max() < 0.3


def test_float32_batched_and_shapes(synthetic_plane_scene):
    scene = synthetic_plane_scene()
    d, K, T, sd, sK, sT = _args(scene)
    cat = lambda x: torch.cat([x, x], 0).float()  # noqa: E731
    g = geometric_confidence(cat(d), cat(K), cat(T), [cat(x) for x in sd], [cat(x) for x in sK], [cat(x) for x in sT])
    assert g.depth.shape == (2, 1, 48, 64) and g.depth.dtype == torch.float32
    assert torch.equal(g.depth[0], g.depth[1])


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu(synthetic_plane_scene):
    d, K, T, sd, sK, sT = _args(synthetic_plane_scene())
    d = d * (1 + 0.01 * torch.randn_like(d))
    cpu = geometric_confidence(d.float(), K.float(), T.float(), [x.float() for x in sd], [x.float() for x in sK],
                               [x.float() for x in sT])
    c = lambda x: x.float().cuda()  # noqa: E731
    gpu = geometric_confidence(c(d), c(K), c(T), [c(x) for x in sd], [c(x) for x in sK], [c(x) for x in sT])
    assert (gpu.depth.cpu() - cpu.depth).abs().max() < 1e-3
