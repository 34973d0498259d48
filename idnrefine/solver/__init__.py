"""The confidence-based iterative depth-normal solver (docs/solver.md); knows no files."""

from idnrefine.solver.affinity import bilateral_affinity
from idnrefine.solver.solve import SolveResult, solve, solve_torch
from idnrefine.solver.steps import d_step, n_step, propagate

__all__ = ["solve", "solve_torch", "SolveResult", "bilateral_affinity", "d_step", "n_step", "propagate"]
