"""The solver on your own numpy arrays: no files, no COLMAP.

    python examples/solve_numpy.py

Builds a slanted plane seen by a pinhole camera, knocks a hole into its depth and adds noise,
then lets the solver complete it and estimate the normals. Any depth source works the same way:
depth (H, W) with 0 = missing, an RGB guide image (H, W, 3), K (3, 3) and a confidence (H, W).
"""

from __future__ import annotations

import numpy as np

from idnrefine.solver import solve


def main() -> float:
    h, w = 120, 160
    K = np.array([[150.0, 0, (w - 1) / 2], [0, 150.0, (h - 1) / 2], [0, 0, 1]])
    # a plane n . P = -3 (camera frame; unit normal facing the camera)
    n = np.array([0.3, -0.2, -1.0])
    n /= np.linalg.norm(n)
    v, u = np.mgrid[0:h, 0:w]
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    truth = (-3.0 / (rays @ n)).astype(np.float32)

    rng = np.random.default_rng(0)
    depth = truth * (1 + rng.normal(0, 0.01, truth.shape)).astype(np.float32)  # 1 % noise
    depth[40:80, 50:110] = 0  # a hole, as on a white wall
    confidence = (depth > 0).astype(np.float32)
    image = np.full((h, w, 3), 128.0, np.float32)  # a texture-less guide

    # normal=None: the solver estimates normals by plane fitting; keyword options as in SolverOptions
    res = solve(depth, None, image, K, confidence, iterations=10)
    hole = depth == 0
    err = np.abs(res.depth - truth) / truth
    angle = np.degrees(np.arccos(np.clip(res.normal @ n, -1, 1)))
    print(
        f"hole filled: Abs Rel {err[hole].mean():.4f} (input noise 1 %); "
        f"median normal error {np.median(angle):.2f} deg; levels {res.levels}"
    )
    return float(err[hole].mean())


if __name__ == "__main__":
    main()
