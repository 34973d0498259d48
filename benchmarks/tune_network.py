"""Tune ``NETWORK_CONSISTENCY`` on case (f) of ``benchmarks/realdata.py`` (issue 17), on the tuning split only.

Runs ``idnrefine.pipeline.run_refine`` (what ``idnrefine refine`` runs) on case (f)'s MVSNet-layout input with
each candidate :class:`~idnrefine.options.ConsistencyOptions` and scores idnrefine as ``realdata.py`` does
(1/4 maps brought to the image's pixels, against the sensor depth). Build case (f) first
(``python benchmarks/realdata.py --split tuning --cases f``)::

    python benchmarks/tune_network.py [--split tuning] [--cache DIR] [--json PATH]
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks import realdata as R  # noqa: E402
from idnrefine.options import COLMAP_CONSISTENCY, NETWORK_CONSISTENCY, ConsistencyOptions, RunOptions  # noqa: E402

#: the grid: relative tolerance, the k-th best source (of the 3 in pair.txt), the hybrid confidence cut
#: (``judge_normals`` is moot: network input carries no normals)
GRID = {"tau": (0.01, 0.02, 0.05), "k": (1, 2), "min_confidence": (0.0, 0.2, 0.4, 0.6)}


def candidates() -> list[ConsistencyOptions]:
    keys = list(GRID)
    out = [ConsistencyOptions(**dict(zip(keys, vals))) for vals in itertools.product(*GRID.values())]
    for extra in (COLMAP_CONSISTENCY, NETWORK_CONSISTENCY):
        if extra not in out:
            out.insert(0, extra)
    return out


def score(seq: R.Recording, refs: list[str], inputs: dict, out: Path) -> dict:
    """idnrefine's mean scores over the references (as ``realdata.score_network_view`` scores it)."""
    refined = R.read_refined(out, [R.net_name(n) for n in refs])
    rows = []
    for n in refs:
        r, size = refined[R.net_name(n)], seq.size()
        own = R.valid(R.upsample(inputs[n], size))
        rows.append(R.view_scores(R.upsample(r.depth, size), seq.gt(n), own, seq.K, normal=R.upsample(r.normal, size),
                                  conf=R.upsample(r.confidence, size)))
    return R.mean_scores(rows)


def main(argv: list[str] | None = None) -> list[dict]:
    from idnrefine.io.mvsnet import read_mvsnet
    from idnrefine.pipeline import run_refine

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", choices=("check", "tuning"), default="tuning")
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--cache", default=str(R.CACHE))
    ap.add_argument("--json", default=None)
    ap.add_argument("--only", default=None, help="tau,k,min_confidence[;...]: just these candidates")
    args = ap.parse_args(argv)
    seq = R.Recording.read(R.DATA)
    refs = R.pick_references(R.split_names(seq, args.split), args.views)
    ws = R.case_dir(Path(args.cache), args.split, args.views, 0) / "f" / "workspace"
    if not (ws / "build.json").is_file():
        sys.exit(f"case (f) is not built in {ws}: run benchmarks/realdata.py --split {args.split} --cases f first")
    scene = read_mvsnet(ws, frames=[R.net_name(n) for n in refs])
    inputs = {n: scene.view(R.net_name(n)).depth for n in refs}
    targets = tuple(f"{R.net_id(n):08d}" for n in refs)
    results = []
    print("| tau | k | min_confidence | Abs Rel | δ<1.25 | own px | filled | rejected |")
    print("|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        todo = candidates()
        if args.only:
            todo = [ConsistencyOptions(tau=float(t), k=int(k), min_confidence=float(mc))
                    for t, k, mc in (c.split(",") for c in args.only.split(";"))]
        for c in todo:
            out = Path(tmp) / "out"
            summary = run_refine(ws, out, RunOptions(device="cpu", images=targets, consistency=c, overwrite=True))
            s = score(seq, refs, inputs, out)
            row = {**dataclasses.asdict(c), **{k: s[k] for k in ("abs_rel", "delta1", "own_abs_rel", "filled_abs_rel")},
                   "rejected": summary.get("rejected")}
            results.append(row)
            print(f"| {c.tau} | {c.k} | {c.min_confidence} | {s['abs_rel']:.3f} | "
                  f"{s['delta1']:.3f} | {s['own_abs_rel']:.3f} | {s['filled_abs_rel']:.3f} | "
                  f"{summary.get('rejected', float('nan')):.2f} |", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return results


if __name__ == "__main__":
    main()
