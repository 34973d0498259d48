"""The Triton kernels (``solver.fast_triton``) reproduce the torch reference level.

On CUDA they run compiled (skipped without a GPU); without one, a small case runs under Triton's
CPU interpreter (skipped where triton is not installed, e.g. CPU builds of torch).
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from idnrefine.solver import fast_triton

HAVE_TRITON = fast_triton.HAVE_TRITON or os.environ.get("TRITON_INTERPRET") == "1"
ROOT = Path(__file__).resolve().parents[1]

#: (anchor, propagation, mean) the Triton level is checked on against torch, here and by
#: ``benchmarks/device_check.py``; TOL bounds the differences (``test_fast_level._close``)
OPTION_SETS = [("current", "plane", "depth"), ("initial", "plane", "depth"), ("initial", "blend", "depth"),
               ("initial", "blend", "inverse")]  # fmt: skip
TOL = 1e-4


def auto_backend_case(size: int = 128) -> tuple:
    """``solve()``'s numpy arguments for four planes ``size`` px wide with 2 % of the depth kept."""
    import numpy as np

    from idnrefine.demo.planes import four_planes

    image, K, depth, _, _ = four_planes(size, f=float(size))
    keep = np.random.default_rng(0).random(depth.shape) < 0.02
    return np.where(keep, depth, 0).astype(np.float32), None, image, K, keep.astype(np.float32)


@pytest.mark.cuda
@pytest.mark.skipif(not (torch.cuda.is_available() and fast_triton.HAVE_TRITON), reason="needs CUDA and triton")
@pytest.mark.parametrize("scene", ["noisy_planes", "sparse", "realish"])
@pytest.mark.parametrize("anchor,propagation,mean", OPTION_SETS)
def test_triton_level_matches_torch_on_cuda(scene, anchor, propagation, mean):
    sys.path.insert(0, str(Path(__file__).parent))
    import test_fast_level as T

    from idnrefine.solver.solve import _solve_level

    d, n, cd, cn, image, K = (x.cuda() for x in T._batch([T.SCENES[scene]()], torch.float32))
    kw = dict(T.LEVEL, iterations=4, anchor=anchor, propagation=propagation, full_slope=0.5, mean=mean)
    ref = _solve_level(d, n, cd, cn, image, K, backend="torch", **kw)
    out = _solve_level(d, n, cd, cn, image, K, backend="triton", **kw)
    T._close(ref, out, TOL, TOL, TOL)


@pytest.mark.cuda
@pytest.mark.skipif(not (torch.cuda.is_available() and fast_triton.HAVE_TRITON), reason="needs CUDA and triton")
def test_auto_backend_on_cuda_is_triton_and_matches():
    import numpy as np

    from idnrefine.solver import solve

    args = auto_backend_case()
    ref = solve(*args, device="cuda", backend="torch")
    out = solve(*args, device="cuda")
    np.testing.assert_allclose(out.depth, ref.depth, rtol=TOL)


@pytest.mark.skipif(not fast_triton.HAVE_TRITON, reason="triton not installed")
def test_triton_kernels_under_the_cpu_interpreter():
    code = textwrap.dedent("""
        import sys
        sys.path.insert(0, "tests")
        import torch
        import test_fast_level as T
        from idnrefine.solver.solve import _solve_level
        worst = 0.0
        for make in (lambda: T._noisy_planes(24), T._realish):
            d, n, cd, cn, image, K = T._batch([make()], torch.float32)
            d, n, cd, cn, image = (x[..., :24, :28].contiguous() for x in (d, n, cd, cn, image))
            for anchor, mean in (("current", "depth"), ("initial", "depth"), ("initial", "inverse")):
                kw = dict(T.LEVEL, iterations=2, anchor=anchor, mean=mean)
                ref = _solve_level(d, n, cd, cn, image, K, backend="torch", **kw)
                out = _solve_level(d, n, cd, cn, image, K, backend="triton", **kw)
                T._close(ref, out, 1e-4, 1e-4, 1e-4)
                assert (out[0] != d).any()
        print("ok")
    """)
    env = dict(os.environ, TRITON_INTERPRET="1", OMP_WAIT_POLICY="PASSIVE")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), r.stderr[-3000:]
