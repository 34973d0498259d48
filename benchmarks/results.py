"""The README's results table: every figure measured by this script, nothing typed in by hand.

Usage: ``python benchmarks/results.py [--data ../shared/data] [--out results.md]``

Rows:
1. the paper's proof of concept (four planes, 95 % of depths and normals random);
2. densification of 0.5 % sparse points on four planes;
3. the TUM RGB-D frame with 30 % of the valid depth hidden in blobs, against nearest-neighbour
   filling (only where ``--data`` holds ``tum-frame``);
4. the demo scene (``idnrefine demo``): noisy dense maps with holes, refined with the hybrid
   confidence, against the scene's exact depth.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from idnrefine.demo.planes import corrupt, four_planes  # noqa: E402
from idnrefine.solver import solve  # noqa: E402


def _absrel(pred, gt, mask=None):
    m = np.ones(gt.shape, bool) if mask is None else mask
    return float(np.mean(np.abs(pred[m] - gt[m]) / gt[m]))


def _angle(a, b):
    return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1, 1)))


def four_planes_noise() -> list[str]:
    image, K, depth, normal, labels = four_planes(200)
    d, n, mask = corrupt(depth, normal, 0.95, seed=1)
    conf = np.where(mask, 0.05, 1.0).astype(np.float32)
    rows = []
    for name, kw in [("paper (single scale)", dict(levels=1)), ("idnrefine default", {})]:
        t = time.perf_counter()
        r = solve(d.astype(np.float32), n.astype(np.float32), image, K, conf, **kw)
        dt = time.perf_counter() - t
        rows.append(f"| four planes, 95 % noise: {name} | {_absrel(d, depth):.3f} → {_absrel(r.depth, depth):.4f} "
                    f"| 100 % → {100 * (r.depth > 0).mean():.0f} % | {_angle(n, normal)[mask].mean():.1f}° → "
                    f"{_angle(r.normal, normal)[mask].mean():.2f}° | {dt:.2f} s |")
    return rows


def sparse_points() -> list[str]:
    image, K, depth, normal, _ = four_planes(480, f=480.0)
    keep = np.random.default_rng(0).random(depth.shape) < 0.005
    t = time.perf_counter()
    r = solve(np.where(keep, depth, 0).astype(np.float32), None, image, K, keep.astype(np.float32))
    dt = time.perf_counter() - t
    return [f"| four planes 480x480, 0.5 % sparse points, no normals | — → {_absrel(r.depth, depth):.4f} | "
            f"{100 * keep.mean():.1f} % → {100 * (r.depth > 0).mean():.0f} % | — → {_angle(r.normal, normal).mean():.2f}° "
            f"| {dt:.2f} s |"]


def tum(data: Path) -> list[str]:
    import cv2

    frame = data / "tum-frame"
    if not frame.is_dir():
        return [f"| TUM frame: skipped ({frame} absent) | | | | |"]
    sys.path.insert(0, str(ROOT / "tests"))
    from test_solver_realdata import K_TUM, hide_blobs, nearest_fill

    image = cv2.cvtColor(cv2.imread(str(frame / "color.png")), cv2.COLOR_BGR2RGB).astype(np.float32)
    depth = cv2.imread(str(frame / "depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 5000.0
    rows = []
    for seed in (0, 1, 2, 3):
        hide = hide_blobs(depth > 0, 0.3, seed)
        given = np.where(hide, 0, depth).astype(np.float32)
        t = time.perf_counter()
        r = solve(given, None, image, K_TUM, (given > 0).astype(np.float32))
        dt = time.perf_counter() - t
        nn = nearest_fill(given)
        rows.append(f"| TUM frame, 30 % hidden in blobs (seed {seed}): nearest neighbour → idnrefine, Abs Rel on "
                    f"hidden pixels | {_absrel(nn, depth, hide):.4f} → {_absrel(r.depth, depth, hide):.4f} | "
                    f"{100 * (given > 0).mean():.0f} % → {100 * (r.depth > 0).mean():.0f} % | — | {dt:.2f} s |")
    return rows


def demo() -> list[str]:
    from idnrefine.demo import run_demo

    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        s = run_demo(Path(tmp) / "demo", device="cpu")
        dt = time.perf_counter() - t
    e = s["eval"]
    return [f"| demo scene (5 views 320x240, noisy COLMAP-style dense maps with holes) | "
            f"{e['input']['abs_rel']:.4f} → {e['refined']['abs_rel']:.4f} | "
            f"{100 * e['input']['completeness']:.1f} % → {100 * e['refined']['completeness']:.1f} % | "
            f"{e['input']['normal_mean']:.1f}° → {e['refined']['normal_mean']:.1f}° | {dt:.1f} s (whole demo) |"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    lines = ["| case | Abs Rel (before → after) | coverage | normal error | time (CPU) |",
             "|---|---|---|---|---|"]
    lines += four_planes_noise() + sparse_points() + tum(args.data) + demo()
    text = "\n".join(lines)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
