"""End-to-end ``idnrefine colmap`` seconds per view on synthetic sparse COLMAP workspaces.

Usage::

    python benchmarks/colmap_views.py [--views 10,25,50] [--sizes 320x240,640x480,1280x960]
                                      [--size-views 10] [--workers 1,2] [--root /tmp/idn-views]
                                      [--device cpu|cuda]

The workspaces are the demo room (``idnrefine.demo``) rendered at the given size with the given
number of views and written as a COLMAP workspace; the CLI runs on its SfM points
(``--input sparse``: depth and confidence projected from the sparse model), on ``--device`` (CPU by
default; ``cuda`` for ``benchmarks/device_check.py``), so every second
of a real run is in the figure: process start, reading, confidence, solver, writing maps and
previews. Linearity: a least-squares line ``seconds = a + b * views`` (and per megapixel), with
the largest relative deviation of a point from it.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def workspace(root: Path, views: int, w: int, h: int) -> Path:
    """The demo scene as a COLMAP workspace (cached under ``root``)."""
    from idnrefine.demo.scene import write_demo

    folder = root / f"demo-{views}-{w}x{h}"
    ws = folder / "colmap"
    if not (ws / "sparse").is_dir():
        shutil.rmtree(folder, ignore_errors=True)
        write_demo(folder, seed=0, num_views=views, width=w, height=h, num_points=max(400, views * 40))
    return ws


def run(ws: Path, out: Path, workers: int, device: str = "cpu") -> dict:
    shutil.rmtree(out, ignore_errors=True)
    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE")
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "idnrefine.cli", "colmap", str(ws), "-o", str(out), "--input", "sparse",
                    "--device", device, "--workers", str(workers)], check=True, cwd=ROOT, env=env,
                   capture_output=True)
    wall = time.perf_counter() - t
    s = json.loads((out / "summary.json").read_text())
    per = s["per_view"].values()
    return {"wall_s": wall, "views": s["views"], "s_per_view": wall / s["views"],
            "confidence_s": sum(v["seconds_confidence"] for v in per) / s["views"],
            "solve_s": sum(v["seconds_solve"] for v in per) / s["views"],
            "refine_s": sum(v["seconds"] for v in per) / s["views"]}


def line(xs: list[float], ys: list[float]) -> tuple[float, float, float]:
    """Least squares ``y = a + b x``; returns a, b and the largest relative residual."""
    n = len(xs)
    mx, my = sum(xs) / n, sum(ys) / n
    b = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / max(sum((x - mx) ** 2 for x in xs), 1e-12)
    a = my - b * mx
    dev = max(abs(y - (a + b * x)) / y for x, y in zip(xs, ys))
    return a, b, dev


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", default="10,25,50")
    ap.add_argument("--view-size", default="640x480")
    ap.add_argument("--sizes", default="320x240,640x480,1280x960")
    ap.add_argument("--size-views", type=int, default=10)
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--root", default="/tmp/idnrefine-bench-views")
    ap.add_argument("--device", default="cpu", help="the CLI's --device (cpu, cuda)")
    args = ap.parse_args()
    root = Path(args.root)
    root.mkdir(parents=True, exist_ok=True)
    workers = [int(x) for x in args.workers.split(",")]
    vw, vh = map(int, args.view_size.split("x"))
    rows = []
    for nv in [int(x) for x in args.views.split(",")]:
        ws = workspace(root, nv, vw, vh)
        for wk in workers:
            rows.append(("views", nv, vw, vh, wk, run(ws, root / "out", wk, args.device)))
    for size in filter(None, args.sizes.split(",")):
        w, h = map(int, size.split("x"))
        ws = workspace(root, args.size_views, w, h)
        for wk in workers:
            rows.append(("pixels", args.size_views, w, h, wk, run(ws, root / "out", wk, args.device)))
    print(f"{os.cpu_count()} cores, --device {args.device}, --input sparse, RUN_SOLVER (10 iterations a level, "
          "3 at the finest)")
    print()
    print("| series | views | size | workers | wall (s) | s / view (wall) | confidence s/view | solve s/view | refine s/view |")
    print("|---|---|---|---|---|---|---|---|---|")
    for series, nv, w, h, wk, r in rows:
        print(f"| {series} | {nv} | {w}x{h} | {wk} | {r['wall_s']:.1f} | {r['s_per_view']:.2f} | "
              f"{r['confidence_s']:.2f} | {r['solve_s']:.2f} | {r['refine_s']:.2f} |")
    print()
    for wk in workers:
        v = [(nv, r["wall_s"]) for s, nv, _, _, k, r in rows if s == "views" and k == wk]
        p = [(w * h / 1e6, r["wall_s"] / nv) for s, nv, w, h, k, r in rows if s == "pixels" and k == wk]
        if len(v) > 1:
            a, b, dev = line([x for x, _ in v], [y for _, y in v])
            print(f"workers {wk}: wall = {a:.1f} s + {b:.2f} s x views (max deviation {100 * dev:.0f} %)")
        if len(p) > 1:
            a, b, dev = line([x for x, _ in p], [y for _, y in p])
            print(f"workers {wk}: s/view = {a:.2f} s + {b:.2f} s x megapixels (max deviation {100 * dev:.0f} %)")
            # the same without the process start (spread over only --size-views views above)
            q = [(w * h / 1e6, r["refine_s"]) for s, nv, w, h, k, r in rows if s == "pixels" and k == wk]
            a, b, dev = line([x for x, _ in q], [y for _, y in q])
            print(f"workers {wk}: refine s/view = {a:.2f} s + {b:.2f} s x megapixels (max deviation {100 * dev:.0f} %)")


if __name__ == "__main__":
    main()
