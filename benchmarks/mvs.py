"""Benchmark of ``idnrefine mvs`` on the held-back quarter of hololens-000 against sensor depth.

For each predictor: the paper's depth metrics and completeness of (a) the predictor's initial depth
and (b) the solver's output fed the hybrid confidence, plus seconds per view on this machine.
Targets are evenly spaced frames of the LAST QUARTER of the sequence (never trained on, never used to
choose a setting); their source and consistency views are chosen by the selector among last-quarter
frames only. ``--split tuning`` evaluates the first three quarters instead (the frames settings are
chosen on; ``--frames 16`` there is the tuning set of docs/mvs.md).

    python benchmarks/mvs.py [--data ../shared/data/hololens-000] [--frames 15] [--sources 3]
                             [--weights PATH] [--threads 2] [--split held-back|tuning]
                             [--names 13,181,...] [--consistency-views 3] [--cut 0.4] [--tau 0.05]
                             [--near-margin 2] [--far-margin 1.25] [--range-percentile 2] [--range-verify-px 2]
                             [--range-views 2] [--coarse-planes 64]
                             [--predictors planesweep,patchmatch] [--pm-sources N] [--pm key=value,...] [--bar]
                             [--pm-backend numba,torch]
                             [--no-geometric | --geometric TAG [--geometric-targets-only]]

The last switches reproduce the experiments of docs/mvs.md (defaults: the shipped settings).

Prints a markdown table. Metrics: :func:`idnrefine.evaluation.metrics.depth_metrics` (pixel-weighted
mean over views via ``aggregate``); initial depth is evaluated where the predictor gives depth; the
"conf >= 0.5" row is the initial depth masked by the predictor's own confidence (for reference).
Seconds per view: "initial" is the prediction alone (every predicted view, consistency views included),
"+ solver" adds the hybrid confidence and the solver per target.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from idnrefine.evaluation.metrics import aggregate, depth_metrics  # noqa: E402
from idnrefine.io.posed import read_posed  # noqa: E402
from idnrefine.mvs import depth_range  # noqa: E402
from idnrefine.mvs.patchmatch import PatchMatchConfig, PatchMatchPredictor, PatchMatchStage  # noqa: E402
from idnrefine.mvs.planesweep import PlaneSweepConfig  # noqa: E402
from idnrefine.mvs.predictor import PlaneSweepPredictor, load_predictor  # noqa: E402
from idnrefine.mvs.stage import geometric_view, plan_views, predict_view, prediction_view  # noqa: E402
from idnrefine.options import MVS_CONSISTENCY, RUN_SOLVER, MvsOptions, RunOptions  # noqa: E402
from idnrefine.refine import refine_view  # noqa: E402

CONSISTENCY_VIEWS = min(RunOptions().num_source_views, MvsOptions().matching_views)
MIN_CONFIDENCE, MVS_TAU = MVS_CONSISTENCY.min_confidence, MVS_CONSISTENCY.tau

KEYS = ("abs_rel", "abs_diff", "sq_rel", "rmse", "rmse_log", "delta1", "delta2", "delta3", "completeness")


def held_back(n: int) -> list[int]:
    """Indices of the last quarter of a sequence of ``n`` frames."""
    return list(range(n - n // 4, n))


def tuning(n: int) -> list[int]:
    """Indices of the first three quarters (where settings are tuned; disjoint from :func:`held_back`)."""
    return list(range(0, n - n // 4))


def evaluate(predictor, scene, targets, num_sources: int, iterations: int,
             cache: Path | None = None, consistency_views: int = CONSISTENCY_VIEWS,
             cut: float = MIN_CONFIDENCE, tau: float = MVS_TAU,
             geometric: str = "", geometric_sources: bool = False) -> tuple[dict, dict, dict, float, float]:
    plan = plan_views(scene, targets, matching_views=num_sources, consistency_views=consistency_views)
    consistency = dataclasses.replace(MVS_CONSISTENCY, min_confidence=cut, tau=tau)
    solver = dataclasses.replace(RUN_SOLVER, iterations=iterations)
    by = {v.name: v for v in scene.views}
    initial, t_pred = {}, []
    for name in plan.sources:
        f = None if cache is None else cache / f"{Path(name).stem}.npz"
        if f is not None and f.is_file():
            with np.load(f) as z:
                initial[name] = {k: z[k] for k in z.files if k != "seconds"}
                t_pred.append(float(z["seconds"]))
            continue
        t0 = time.time()
        initial[name] = predict_view(by[name], [by[n] for n in plan.sources[name]], predictor,
                                     plan.ranges[name]["range"])
        t_pred.append(time.time() - t0)
        if f is not None:
            f.parent.mkdir(parents=True, exist_ok=True)
            np.savez(f, seconds=t_pred[-1], **initial[name])
    final = {v.name: initial[v.name] for v in targets}
    checked = initial  # the maps of the consistency views
    if geometric:  # the geometric pass: of every predicted view, or (not geometric_sources) the targets only
        t_geo = []
        passed = [by[n] for n in plan.sources] if geometric_sources else targets
        if geometric_sources:
            final, checked = {}, {}
        for v in passed:
            f = None if cache is None else cache / f"geometric-{geometric}" / f"{Path(v.name).stem}.npz"
            if f is not None and f.is_file():
                with np.load(f) as z:
                    final[v.name] = {k: z[k] for k in z.files if k != "seconds"}
                    t_geo.append(float(z["seconds"]))
                continue
            t0 = time.time()
            srcs = plan.sources[v.name]
            final[v.name] = geometric_view(v, [by[n] for n in srcs], predictor, plan.ranges[v.name]["range"],
                                           initial[v.name], [initial.get(n) for n in srcs])
            t_geo.append(time.time() - t0)
            if f is not None:
                f.parent.mkdir(parents=True, exist_ok=True)
                np.savez(f, seconds=t_geo[-1], **final[v.name])
        print(f"geometric pass: {np.mean(t_geo):.1f} s per view", flush=True)
        if geometric_sources:
            checked = final
    rows_a, rows_f, rows_b, t_ref = [], [], [], []
    for v in targets:
        t0 = time.time()
        nbs = [prediction_view(by[n], checked[n]) for n in plan.consistency[v.name]]
        r = refine_view(prediction_view(v, final[v.name]), nbs, consistency=consistency, solver=solver)
        t_ref.append(time.time() - t0)
        rows_a.append(depth_metrics(final[v.name]["depth"], v.gt_depth))
        # for reference: the initial depth where the predictor's own confidence is >= 0.5
        rows_f.append(depth_metrics(np.where(final[v.name]["confidence"] >= 0.5, final[v.name]["depth"], 0),
                                    v.gt_depth))
        rows_b.append(depth_metrics(r.depth, v.gt_depth))
    return aggregate(rows_a), aggregate(rows_f), aggregate(rows_b), float(np.mean(t_pred)), float(np.mean(t_ref))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "hololens-000"))
    ap.add_argument("--frames", type=int, default=15)
    ap.add_argument("--sources", type=int, default=MvsOptions().matching_views)
    ap.add_argument("--iterations", type=int, default=RUN_SOLVER.iterations)
    ap.add_argument("--weights", default=None, help="network checkpoint to compare (default: plane sweep only)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-planesweep", action="store_true", help="only the network of --weights")
    ap.add_argument("--predictors", default="planesweep,patchmatch",
                    help="comma-separated: planesweep, patchmatch (each with and without the solver)")
    ap.add_argument("--pm-sources", type=int, default=None,
                    help="source views of PatchMatch (default: --sources); consistency views stay the same")
    ap.add_argument("--pm-backend", default="numba",
                    help="PatchMatch's back ends, comma-separated: numba (the CPU kernels), torch (the CUDA "
                    "code path, here on the CPU)")
    ap.add_argument("--pm", default="", help="PatchMatchConfig overrides, e.g. 'range_widen=1.5,conf_sigma=0.3'; "
                    "stages as scale:iterations joined by '/', e.g. 'stages=0.5:4/1:1'")
    ap.add_argument("--bar", action="store_true",
                    help="the 12 reference frames of benchmarks/realdata.py for the split (the issue's bar)")
    ap.add_argument("--cache", default=None, help="keep initial predictions here (rerun the solver stage only)")
    ap.add_argument("--split", choices=("held-back", "tuning"), default="held-back",
                    help="held-back: the last quarter (the reported figure); tuning: the first three quarters")
    ap.add_argument("--names", default="", help="comma-separated frame numbers as targets instead of --frames")
    ap.add_argument("--consistency-views", type=int, default=CONSISTENCY_VIEWS)
    ap.add_argument("--geometric", default="shipped" if MvsOptions().geometric else "",
                    help="PatchMatch's geometric pass (as idnrefine mvs: every predicted view, targets checked "
                    "against their neighbours' passes), tagged by this name in --cache (its config from --pm's "
                    "geom_* keys)")
    ap.add_argument("--no-geometric", action="store_true", help="PatchMatch without its geometric pass")
    ap.add_argument("--geometric-targets-only", action="store_true",
                    help="the pass on the targets only, checked against their neighbours' photometric maps")
    ap.add_argument("--cut", type=float, default=MIN_CONFIDENCE, help="hybrid confidence cut")
    ap.add_argument("--tau", type=float, default=MVS_TAU, help="relative tolerance of the consistency check")
    ap.add_argument("--near-margin", type=float, default=depth_range.NEAR_MARGIN)
    ap.add_argument("--far-margin", type=float, default=depth_range.FAR_MARGIN)
    ap.add_argument("--range-percentile", type=float, default=depth_range.RANGE_PERCENTILE)
    ap.add_argument("--range-verify-px", type=float, default=depth_range.VERIFY_PX,
                    help="reprojection bound of the range's third-view check (0: every pair's points)")
    ap.add_argument("--range-views", type=int, default=depth_range.RANGE_VIEWS,
                    help="views the range is triangulated from")
    ap.add_argument("--coarse-planes", type=int, default=None, help="planes of the plane sweep's first stage")
    args = ap.parse_args()
    if args.no_geometric:
        args.geometric = ""
    torch.set_num_threads(args.threads)
    depth_range.NEAR_MARGIN, depth_range.FAR_MARGIN = args.near_margin, args.far_margin
    depth_range.RANGE_PERCENTILE = args.range_percentile
    depth_range.VERIFY_PX, depth_range.RANGE_VIEWS = args.range_verify_px, args.range_views

    full = read_posed(args.data)
    idx = (held_back if args.split == "held-back" else tuning)(len(full.views))
    scene = dataclasses.replace(full, views=[full.views[i] for i in idx])
    # evenly spaced targets, away from the quarter's ends so every target has neighbours both sides
    pick = np.linspace(2, len(scene.views) - 3, args.frames).round().astype(int)
    targets = [scene.views[i] for i in pick]
    if args.bar:
        # benchmarks/realdata.py's pick_references(frames, 12): 5 frames away from the split's ends
        pos = np.linspace(5, len(scene.views) - 6, 12).round().astype(int)
        targets = [scene.views[i] for i in dict.fromkeys(pos.tolist())]
    if args.names:
        want = {int(x) for x in args.names.split(",")}
        targets = [v for v in scene.views if Path(v.name).stem.isdigit() and int(Path(v.name).stem) in want]

    cfg = PlaneSweepConfig()
    if args.coarse_planes:
        cfg = dataclasses.replace(cfg, stages=(dataclasses.replace(cfg.stages[0], planes=args.coarse_planes),
                                               *cfg.stages[1:]))
    pm_cfg = PatchMatchConfig()
    if args.pm:
        kv = dict(x.split("=") for x in args.pm.split(","))
        def conv(k: str, v: str):
            if k in ("stages", "geom_stages"):
                return tuple(PatchMatchStage(float(a), int(b)) for a, b in (x.split(":") for x in v.split("/")))
            old = getattr(pm_cfg, k)
            return v in ("1", "true", "True") if isinstance(old, bool) else type(old)(v)

        pm_cfg = dataclasses.replace(pm_cfg, **{k: conv(k, v) for k, v in kv.items()})
    wanted = set(args.predictors.split(",")) - ({"planesweep"} if args.no_planesweep else set())
    predictors = []  # (label, predictor, sources)
    if "planesweep" in wanted:
        predictors.append(("plane sweep (built-in)", PlaneSweepPredictor(cfg), args.sources))
    if "patchmatch" in wanted:
        # with --geometric the photometric pass runs the schedule that leaves full size to the pass
        for be in args.pm_backend.split(","):
            predictors.append((f"patchmatch ({be})",
                               PatchMatchPredictor(pm_cfg, geometric=bool(args.geometric), backend=be),
                               args.pm_sources or args.sources))
    if args.weights:
        predictors.append((f"network ({Path(args.weights).name})", load_predictor(args.weights), args.sources))
    h, w = targets[0].height, targets[0].width
    print(f"hololens-000 {args.split} frames {scene.views[0].name}..{scene.views[-1].name}: "
          f"{len(targets)} targets at {w}x{h}, {args.threads} CPU threads\n")
    print("| predictor | sources | stage | " + " | ".join(KEYS) + " | s/view | s/MP | s/MP/source |")
    print("|" + "---|" * (len(KEYS) + 6))
    for label, pred, nsrc in predictors:
        tag = label.split()[0] + ("-torch" if label == "patchmatch (torch)" else "")
        tag += "-before-geom" if args.geometric and label.startswith("patchmatch") else ""
        cache = None if args.cache is None else Path(args.cache) / tag
        a, f, b, tp, tr = evaluate(pred, scene, targets, nsrc, args.iterations, cache,
                                   args.consistency_views, args.cut, args.tau,
                                   args.geometric if label.startswith("patchmatch") else "",
                                   not args.geometric_targets_only)
        mp = h * w / 1e6
        cost = f" | {tp / mp:.1f} | {tp / mp / nsrc:.2f} |"
        row = lambda m: " | ".join(f"{m[k]:.3f}" for k in KEYS)  # noqa: E731
        print(f"| {label} | {nsrc} | (a) initial | {row(a)} | {tp:.1f}{cost}", flush=True)
        print(f"| {label} | {nsrc} | initial, conf >= 0.5 | {row(f)} | | | |", flush=True)
        print(f"| {label} | {nsrc} | (b) + solver | {row(b)} | {tp + tr:.1f} | | |", flush=True)


if __name__ == "__main__":
    main()
