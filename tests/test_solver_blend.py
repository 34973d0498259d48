"""``propagation="blend"``: an unsure normal lends its depth flat, a trusted one its whole plane."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from idnrefine.errors import IdnError
from idnrefine.options import RUN_SOLVER, SolverOptions
from idnrefine.solver import fast
from idnrefine.solver.solve import _solve_level

LEVEL = dict(offsets=(1, 3), alpha=1.0, sigma_spatial=5.0, sigma_color=50.0, decay=0.9, anchor="initial")
BACKENDS = ["torch"] + (["numba"] if fast.numba_available() else [])


def _wall_with_hole(tilt_conf: float):
    """A fronto-parallel wall at depth 2 (flat grey image) with a 10 px hole in the middle, every
    normal tilted 40° (wrong) at confidence ``tilt_conf``. Returns the level's tensors."""
    h = w = 32
    K = torch.tensor([[[32.0, 0, 16], [0, 32.0, 16], [0, 0, 1]]], dtype=torch.float64)
    depth = torch.full((1, 1, h, w), 2.0, dtype=torch.float64)
    depth[..., 11:21, 11:21] = 0
    a = np.deg2rad(40)
    normal = torch.tensor([np.sin(a), 0.0, -np.cos(a)], dtype=torch.float64).view(1, 3, 1, 1).expand(1, 3, h, w)
    cd = (depth > 0).double()
    cn = cd * tilt_conf
    image = torch.full((1, 3, h, w), 128.0, dtype=torch.float64)
    return depth, normal.clone(), cd, cn, image, K


def _hole_error(propagation: str, tilt_conf: float, backend: str, full_slope: float = 1.0) -> float:
    d, n, cd, cn, image, K = _wall_with_hole(tilt_conf)
    # one iteration: the depth read back is the D-step's (the N-step that follows changes normals only)
    out = _solve_level(d, n, cd, cn, image, K, iterations=1, backend=backend, propagation=propagation,
                       full_slope=full_slope, **LEVEL)[0]
    ring = out[..., 11:21, 11:21][..., [0, -1], :]  # the hole's first and last rows: reached in one step
    assert bool((ring > 0).all())
    return float((ring - 2.0).abs().max() / 2.0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_unsure_tilted_normals_extrapolate_with_plane_but_not_with_blend(backend):
    plane = _hole_error("plane", 0.05, backend)
    blend = _hole_error("blend", 0.05, backend)
    assert plane > 0.02  # the paper's rule extrapolates the wrong 40° slope into the hole
    assert blend < 0.2 * plane  # blend lends 5 % of it


@pytest.mark.parametrize("backend", BACKENDS)
def test_trusted_normals_propagate_the_same_plane_either_way(backend):
    assert _hole_error("blend", 1.0, backend) == pytest.approx(_hole_error("plane", 1.0, backend), rel=1e-9)
    # a full-slope confidence below the normals' confidence lends the whole slope too
    assert _hole_error("blend", 0.5, backend, full_slope=0.5) == pytest.approx(
        _hole_error("plane", 0.5, backend), rel=1e-6
    )


def test_options_are_checked():
    with pytest.raises(IdnError, match="propagation"):
        SolverOptions(propagation="flat").check()
    with pytest.raises(IdnError, match="full-slope-confidence|full_slope_confidence"):
        SolverOptions(full_slope_confidence=0.0).check()
    assert RUN_SOLVER.check().propagation == "blend"
