"""Tune the texture factor (``ConsistencyOptions.texture_sigma`` / ``texture_window``) on the tuning split.

Runs the per-view runner through the pipeline API (what ``idnrefine colmap`` / ``refine`` run) on the cached
cases (a) SGBM filtered, (d) SGBM speckled and (f) network-style of ``benchmarks/realdata.py`` ((b), SfM
points, takes ``--cases a,d,b,f``: the runner does not apply the factor to sparse input, so it is flat),
each input kind with its own preset changed only in the texture factor, and scores idnrefine as
``realdata.py`` does (Abs Rel / δ<1.25 at 100 % completeness against the sensor; own = the input's
pixels; half = error of the most confident half over the other half's). Build the cases first
(``python benchmarks/realdata.py --split tuning --cases a,b,d,f``)::

    python benchmarks/tune_texture.py [--split tuning] [--cases a,d,f] [--only 0,7;4,7] [--cache DIR]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks import realdata as R  # noqa: E402
from benchmarks.tune_network import score as score_network  # noqa: E402
from idnrefine.options import COLMAP_CONSISTENCY, NETWORK_CONSISTENCY, RunOptions  # noqa: E402

#: (sigma, window) pairs; sigma 0 is the factor off
GRID = ((0.0, 7), (2.0, 7), (4.0, 5), (4.0, 7), (4.0, 11), (8.0, 7))


def score_case(case: str, base: Path, seq: R.Recording, refs: list[str], sigma: float, window: int, out: Path) -> dict:
    from idnrefine.io.mvsnet import read_mvsnet
    from idnrefine.pipeline import run_colmap, run_refine

    if case == "f":  # scored as tune_network scores it (1/4 maps brought to the image's pixels)
        c = dataclasses.replace(NETWORK_CONSISTENCY, texture_sigma=sigma, texture_window=window)
        ws = base / "f" / "workspace"
        targets = tuple(f"{R.net_id(n):08d}" for n in refs)
        run_refine(ws, out, RunOptions(device="cpu", images=targets, consistency=c, overwrite=True))
        scene = read_mvsnet(ws, frames=[R.net_name(n) for n in refs])
        return score_network(seq, refs, {n: scene.view(R.net_name(n)).depth for n in refs}, out)
    c = dataclasses.replace(COLMAP_CONSISTENCY, texture_sigma=sigma, texture_window=window)
    args = json.loads((base / case / "out.run.json").read_text())["args"]
    ws = Path(args[1])  # the workspace and the views the cached run refined
    views = [args[i + 1] for i, x in enumerate(args) if x == "--images"]
    run_colmap(ws, out, RunOptions(device="cpu", images=tuple(views), consistency=c, overwrite=True))
    inputs = {v.name: v.depth for v in R._read_colmap(ws, views)}
    refined = R.read_refined(out, views)
    rows = [R.view_scores(refined[n].depth, seq.gt(n), R.valid(inputs[n]), seq.K, normal=refined[n].normal,
                          conf=refined[n].confidence) for n in views]
    return R.mean_scores(rows)


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", choices=("check", "tuning"), default="tuning")
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--cases", default="a,d,f")
    ap.add_argument("--cache", default=str(R.CACHE))
    ap.add_argument("--json", default=None)
    ap.add_argument("--only", default=None, help="sigma,window[;...]: just these")
    args = ap.parse_args(argv)
    seq = R.Recording.read(R.DATA)
    refs = R.pick_references(R.split_names(seq, args.split), args.views)
    base = R.case_dir(Path(args.cache), args.split, args.views, 0)
    cases = args.cases.split(",")
    for case in cases:
        if not (base / case / "out.run.json").is_file():
            sys.exit(f"case ({case}) is not built in {base}: run benchmarks/realdata.py --split {args.split} first")
    grid = GRID if not args.only else tuple((float(s), int(w)) for s, w in (x.split(",") for x in args.only.split(";")))
    print("| sigma | window | " + " | ".join(f"({c}) Abs Rel / δ1 / own / half" for c in cases) + " |")
    print("|---|---|" + "---|" * len(cases))
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for sigma, window in grid:
            row: dict = {"texture_sigma": sigma, "texture_window": window}
            cells = []
            for case in cases:
                s = score_case(case, base, seq, refs, sigma, window, Path(tmp) / f"{case}-{sigma}-{window}")
                row[case] = {k: s[k] for k in ("abs_rel", "delta1", "own_abs_rel", "half_ratio")}
                cells.append(f"{s['abs_rel']:.4f} / {s['delta1']:.3f} / {s['own_abs_rel']:.3f} / {s['half_ratio']:.2f}")
            results.append(row)
            print(f"| {sigma:g} | {window} | " + " | ".join(cells) + " |", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return results


if __name__ == "__main__":
    main()
