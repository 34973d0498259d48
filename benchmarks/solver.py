"""Solver speed and memory: ms per iteration and peak memory, 640x480 and 2048x2048.

Usage: ``python benchmarks/solver.py [--device cpu|cuda] [--sizes 640x480,2048x2048]``

Each size runs in its own process so that peak memory (max RSS on CPU, the CUDA allocator's peak
on GPU) belongs to that solve alone. ms/iteration is the slope between a 1- and a 6-iteration
single-level solve (so affinity set-up is excluded); "full solve" is the default call (pyramid,
10 iterations per level) on 0.5 %-sparse input, the densification case.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _scene(h: int, w: int, device: str):
    import numpy as np
    import torch

    rng = np.random.default_rng(0)
    f = 0.8 * w
    K = torch.tensor([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]], dtype=torch.float32)
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    r = torch.stack([(u - K[0, 2]) / f, (v - K[1, 2]) / f, torch.ones_like(u)])
    n = torch.tensor([0.3, -0.2, -1.0])
    n = n / n.norm()
    depth = (-2.0 / (n[:, None, None] * r).sum(0))[None, None]
    normal = n.view(1, 3, 1, 1).expand(1, 3, h, w).contiguous()
    image = torch.tensor(rng.uniform(0, 255, (1, 3, h, w)), dtype=torch.float32)
    conf = torch.ones(1, 1, h, w)
    sparse = (torch.rand(1, 1, h, w, generator=torch.Generator().manual_seed(0)) < 0.005).float()
    to = lambda x: x.to(device)  # noqa: E731
    return to(depth), to(normal), to(image), to(K[None]), to(conf), to(sparse)


def child(h: int, w: int, device: str) -> dict:
    import torch

    from idnrefine.solver import solve

    torch.set_grad_enabled(False)
    depth, normal, image, K, conf, sparse = _scene(h, w, device)
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    def timed(**kw) -> float:
        sync()
        t = time.perf_counter()
        solve(depth, normal, image, K, conf, **kw)
        sync()
        return time.perf_counter() - t

    timed(iterations=1, levels=1)  # warm-up
    t1 = min(timed(iterations=1, levels=1) for _ in range(2))
    t6 = min(timed(iterations=6, levels=1) for _ in range(2))
    sync()
    t = time.perf_counter()
    res = solve(depth * sparse, None, image, K, sparse)
    sync()
    full = time.perf_counter() - t
    out = {"size": f"{w}x{h}", "device": device, "ms_per_iteration": 1000 * (t6 - t1) / 5,
           "full_sparse_solve_s": full, "levels": res.levels,
           "coverage": float((res.depth > 0).float().mean())}
    if device == "cuda":
        out["peak_mb"] = torch.cuda.max_memory_allocated() / 2**20
    else:
        out["peak_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 - base_rss
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda" if _cuda() else "cpu")
    ap.add_argument("--sizes", default="640x480,2048x2048")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        w, h = map(int, args.child.split("x"))
        print(json.dumps(child(h, w, args.device)))
        return
    rows = []
    for size in args.sizes.split(","):
        out = subprocess.run([sys.executable, __file__, "--child", size, "--device", args.device],
                             capture_output=True, text=True, check=True, cwd=ROOT)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    print("| size | device | ms / iteration | peak memory (MB) | full sparse solve (s) | levels |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['size']} | {r['device']} | {r['ms_per_iteration']:.1f} | {r['peak_mb']:.0f} | "
              f"{r['full_sparse_solve_s']:.2f} | {r['levels']} |")


def _cuda() -> bool:
    try:
        import torch

        return torch.cuda.is_available()
    except Exception:
        return False


if __name__ == "__main__":
    main()
