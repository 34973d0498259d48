"""The solve's one-pass input cleaning (``fast.clean_numba``) and output step (``fast.finish_numba``) equal
the torch forms bit for bit."""

from __future__ import annotations

import pytest
import torch

from idnrefine.solver import fast
from idnrefine.solver.pyramid import want_coarser
from idnrefine.solver.solve import CONF_EPS, _clean

pytestmark = pytest.mark.skipif(not fast.numba_available(), reason="numba not installed")

AWKWARD = [float("nan"), float("inf"), -float("inf"), -1.0, -0.0, 0.0, 1e-7, CONF_EPS, 0.5, 1.0, 3.0]


def _maps(dtype: torch.dtype, b: int = 2, h: int = 9, w: int = 37) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth and confidence mixing every awkward value with ordinary ones (every pairing occurs)."""
    g = torch.Generator().manual_seed(0)
    d = torch.rand(b, 1, h, w, generator=g, dtype=torch.float64) * 4 + 0.1
    c = torch.rand(b, 1, h, w, generator=g, dtype=torch.float64)
    vals = torch.tensor(AWKWARD, dtype=torch.float64)
    n = len(AWKWARD)
    idx = torch.arange(h * w).view(h, w)
    d[:, 0] = torch.where(idx % 3 == 0, vals[idx % n], d[:, 0])
    c[:, 0] = torch.where(idx % 2 == 0, vals[(idx // 2) % n], c[:, 0])
    return d.to(dtype), c.to(dtype)


def _same(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Equal including NaN and the sign of zero."""
    return bool(
        torch.equal(a.isnan(), b.isnan())
        and torch.equal(torch.signbit(a), torch.signbit(b))
        and torch.equal(torch.nan_to_num(a), torch.nan_to_num(b))
    )


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_clean_numba_matches_torch(dtype):
    d, c = _maps(dtype)
    d0, c0 = d.clone(), c.clone()
    ref_d, _, ref_c, _ = _clean(d, None, c, None)
    out = fast.clean_numba(d, c)
    assert out is not None
    assert _same(out[0], ref_d) and _same(out[1], ref_c)
    assert _same(d, d0) and _same(c, c0)  # inputs untouched
    assert out[0].data_ptr() != d.data_ptr() and out[1].data_ptr() != c.data_ptr()
    # and through _clean with normals given (the normal part stays torch, on the pass's mask)
    n = torch.nn.functional.normalize(torch.rand(d.shape[0], 3, *d.shape[-2:], dtype=dtype) - 0.5, dim=1)
    ref = _clean(d, n, c, None)
    got = _clean(d, n, c, None, fused=True)
    for r, o in zip(ref, got):
        assert r is not None and o is not None and _same(r, o)


def test_clean_numba_declines_what_it_does_not_take():
    d, c = _maps(torch.float32)
    assert fast.clean_numba(d, c.double()) is None  # two dtypes
    assert fast.clean_numba(d.half(), c.half()) is None  # not float32 / float64
    assert fast.clean_numba(d, c[..., :5]) is None  # two shapes
    strided = fast.clean_numba(d[..., ::2], c[..., ::2])  # not contiguous: copied first
    ref_d, _, ref_c, _ = _clean(d[..., ::2], None, c[..., ::2], None)
    assert strided is not None and _same(strided[0], ref_d) and _same(strided[1], ref_c)


def test_clean_keeps_the_gradient_path():
    d, c = _maps(torch.float64)
    c = c.nan_to_num(0.5, 0.5, 0.5).clamp(0, 1).requires_grad_()
    _, _, out_c, _ = _clean(d, None, c, None, fused=True)
    assert out_c.requires_grad  # the torch form, not the kernel
    out_c.sum().backward()
    assert c.grad is not None


def test_want_coarser_counts():
    reach = 2
    m = torch.zeros(1, 1, 8, 8, dtype=torch.bool)
    assert not want_coarser(m, reach)  # nothing measured: nothing to pool
    m[..., ::2, :] = True  # half the pixels, every hole 1 px from data
    assert not want_coarser(m, reach)
    m[..., 0, 0] = False  # one pixel under half
    assert want_coarser(m, reach)
    m = torch.ones(1, 1, 16, 16, dtype=torch.bool)
    assert not want_coarser(m, reach)
    m[..., 4:12, 4:12] = False  # 75 % covered, but the hole's centre is 4 px from data
    assert want_coarser(m, reach)
    assert not want_coarser(m, 4)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_finish_numba_matches_torch(dtype):
    """The output step, in place: 0 where depth is not > 0, confidences clamped (NaN, -0 kept)."""
    d, c = _maps(dtype)
    cn = torch.flip(c, (-1,)).contiguous()
    empty = ~(d > 0)
    want = (d.masked_fill(empty, 0.0), c.masked_fill(empty, 0.0).clamp_(0, 1), cn.masked_fill(empty, 0.0).clamp_(0, 1))
    ptrs = [t.data_ptr() for t in (d, c, cn)]
    assert fast.finish_numba(d, c, cn)
    for got, ref in zip((d, c, cn), want):
        assert _same(got, ref)
    assert [t.data_ptr() for t in (d, c, cn)] == ptrs
    assert bool(torch.signbit(c).any()) and bool(c.isnan().any())  # -0 and NaN confidences were kept


def test_finish_numba_declines_what_it_does_not_take():
    d, c = _maps(torch.float32)
    keep = d.clone()
    assert not fast.finish_numba(d, c, c.double())  # two dtypes
    assert not fast.finish_numba(d, c, c[..., :5])  # two shapes
    assert not fast.finish_numba(d[..., ::2], c[..., ::2], c[..., ::2])  # not contiguous: the torch form
    assert _same(d, keep)
