"""``fast._exp``: the kernels' vectorised exp polynomial against numpy's exp, float64 and float32."""

from __future__ import annotations

import numpy as np
import pytest

from idnrefine.solver import fast

pytestmark = pytest.mark.skipif(not fast.numba_available(), reason="numba not installed")


def _kernel_exp(x: np.ndarray) -> np.ndarray:
    from numba import njit

    @njit(cache=False)
    def run(x, out):
        for i in range(x.shape[0]):
            out[i] = fast._exp(x[i])

    out = np.empty_like(x)
    run(x, out)
    return out


@pytest.mark.parametrize(("dtype", "low", "ulp"), [(np.float64, -700.0, 2.0**-52), (np.float32, -86.0, 2.0**-23)])
def test_exp_within_two_ulp_and_zero_below_the_range(dtype, low, ulp):
    rng = np.random.default_rng(0)
    # the affinity's and the upsampling's exponents lie in [-cap - spatial, 0] (~[-22, 0])
    x = np.concatenate([-rng.random(20000) * 30, -rng.random(5000) * -low, [0.0, -1e-30, low]]).astype(dtype)
    got = _kernel_exp(x)
    ref = np.exp(x.astype(np.float64))
    assert got.dtype == dtype
    assert np.all(np.abs(got - ref) <= 2 * ulp * ref)
    assert got[x == 0][0] == 1.0
    far = np.array([-1e7, 2 * low - 100.0, -np.inf], dtype)
    assert np.all(_kernel_exp(far) == 0.0)
