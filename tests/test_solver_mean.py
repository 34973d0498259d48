"""``mean="inverse"``: the D-step averages inverse depths (a weighted harmonic mean)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from idnrefine.errors import IdnError
from idnrefine.options import RUN_SOLVER, SolverOptions
from idnrefine.solver import fast
from idnrefine.solver.solve import _solve_level

LEVEL = dict(offsets=(1,), alpha=1.0, sigma_spatial=5.0, sigma_color=50.0, decay=0.9, anchor="initial",
             propagation="blend")
BACKENDS = ["torch"] + (["numba"] if fast.numba_available() else [])


def _two_walls_and_a_gap():
    """One empty column between a wall at depth 1 (left) and one at 3 (right), fronto-parallel
    normals, flat image: the gap's pixel has one neighbour on each wall, with equal weights."""
    h, w = 8, 9
    K = torch.tensor([[[50.0, 0, 4], [0, 50.0, 4], [0, 0, 1]]], dtype=torch.float64)
    depth = torch.ones((1, 1, h, w), dtype=torch.float64)
    depth[..., 5:] = 3.0
    depth[..., 4] = 0.0
    normal = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64).view(1, 3, 1, 1).expand(1, 3, h, w).clone()
    cd = (depth > 0).double()
    image = torch.full((1, 3, h, w), 128.0, dtype=torch.float64)
    return depth, normal, cd, cd.clone(), image, K


def _gap_after_one_step(mean: str, backend: str) -> torch.Tensor:
    d, n, cd, cn, image, K = _two_walls_and_a_gap()
    out = _solve_level(d, n, cd, cn, image, K, iterations=1, backend=backend, mean=mean, **LEVEL)[0]
    return out[0, 0, 2:-2, 4]  # rows whose vertical neighbours are gap pixels too (no depth: no vote)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_gap_between_two_depths_takes_their_harmonic_mean(backend):
    # the flat normals' planes propagate each wall's own depth; the weights are equal
    np.testing.assert_allclose(_gap_after_one_step("depth", backend), 2.0, rtol=1e-5)  # (1 + 3) / 2
    np.testing.assert_allclose(_gap_after_one_step("inverse", backend), 1.5, rtol=1e-5)  # 2 / (1 + 1/3)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_slanted_plane_is_filled_exactly_either_way(backend):
    """Inverse depth is affine along a plane: with its true normals, a hole in a slanted plane is
    filled onto the plane by both means (they differ only where depths disagree)."""
    h = w = 24
    K = np.array([[30.0, 0, 12], [0, 30.0, 12], [0, 0, 1]])
    nrm = np.array([0.4, -0.2, -1.0]) / np.linalg.norm([0.4, -0.2, -1.0])
    x, y = np.meshgrid(np.arange(w), np.arange(h))
    rays = np.stack([x, y, np.ones_like(x)], -1) @ np.linalg.inv(K).T
    gt = -2.0 / (rays @ nrm)  # the plane n . X = 2 ... seen in front of the camera
    depth = gt.copy()
    depth[9:15, 9:15] = 0
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a)).double()  # noqa: E731
    d = t(depth)[None, None]
    n = t(np.broadcast_to(nrm, (h, w, 3))).permute(2, 0, 1)[None].contiguous()
    cd = (d > 0).double()
    image = torch.full((1, 3, h, w), 128.0, dtype=torch.float64)
    for mean in ("depth", "inverse"):
        # one D-step: every pixel it reaches is a weighted mean of exact plane propagations
        out = _solve_level(d, n, cd, cd.clone(), image, t(K)[None], iterations=1, backend=backend, mean=mean,
                           **dict(LEVEL, offsets=(1, 3)))[0]
        hole, truth = out[0, 0, 9:15, 9:15].numpy(), gt[9:15, 9:15]
        reached = hole > 0
        assert reached.sum() >= 20
        np.testing.assert_allclose(hole[reached], truth[reached], rtol=1e-9)


def test_option_is_checked_and_the_runner_uses_inverse():
    with pytest.raises(IdnError, match="mean"):
        SolverOptions(mean="median").check()
    assert RUN_SOLVER.mean == "inverse" and SolverOptions().mean == "depth"
