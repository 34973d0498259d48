"""Command line: parses options, shows progress, words errors. The work lives in the library.

Each command calls one library function (``idnrefine.pipeline``, ``idnrefine.fusion`` ...) and
passes it a progress callback; nothing below this module prints.
"""

from __future__ import annotations

import sys
import traceback

import click

from idnrefine import __version__
from idnrefine.errors import IdnError


class _Group(click.Group):
    """Turns :class:`IdnError` (and bad input in general) into one line and exit code 2."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except IdnError as exc:
            if ctx.obj and ctx.obj.get("debug"):
                traceback.print_exc()
            click.echo(f"error: {exc}", err=True)
            ctx.exit(2)
        except KeyboardInterrupt:
            click.echo("interrupted: finished outputs are kept; rerun to resume", err=True)
            ctx.exit(130)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="idnrefine")
@click.option("--debug", is_flag=True, help="Show tracebacks for errors.")
@click.pass_context
def main(ctx: click.Context, debug: bool) -> None:
    """Complete, planar-consistent depth and normal maps from noisy multi-view stereo."""
    ctx.ensure_object(dict)
    ctx.obj["debug"] = debug


# ---------------------------------------------------------------- colmap / fuse / eval / demo (pipeline owner)

def _passive_omp() -> None:
    """Let idle OpenMP threads sleep instead of spin. Must run before torch is imported.

    Measured on the 2-core dev machine with other jobs running: one demo view took 28 s with
    torch's default (spinning) threads and 1.7 s with ``OMP_WAIT_POLICY=PASSIVE`` (same result).
    """
    import os

    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def _progress_bar(unit: str = "view"):
    """A tqdm bar on stderr driven by ``progress(stage, done, total)``; hidden when not a TTY."""
    from tqdm import tqdm

    bar = tqdm(total=0, unit=unit, file=sys.stderr, disable=not sys.stderr.isatty(), leave=False)

    def progress(stage: str, done: int, total: int) -> None:
        if bar.total != total:
            bar.reset(total=total)
        bar.set_description(stage)
        bar.n = done
        bar.refresh()

    return bar, progress


def _formats(value: str) -> tuple[str, ...]:
    fmts = tuple(f.strip().lower() for f in value.split(",") if f.strip())
    bad = [f for f in fmts if f not in ("png", "exr", "npy", "pfm")]
    if bad:
        raise IdnError(f"--formats: unknown format(s) {', '.join(bad)} (choose from png, exr, npy, pfm)")
    return fmts


def _memory(value: str | None, workers: int) -> int | None:
    """``--max-memory``: bytes (suffixes K, M, G, T), or ``auto`` = available memory / workers."""
    if value is None:
        return None
    v = value.strip().upper()
    v = v[:-1] if len(v) > 1 and v.endswith("B") and not v[:-1].isdigit() else v  # 4GB -> 4G
    if v == "AUTO":
        import psutil

        return int(0.8 * psutil.virtual_memory().available / max(1, workers))
    mult = {"K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}
    try:
        num = float(v[:-1]) * mult[v[-1]] if v[-1] in mult else float(v.rstrip("B"))
    except ValueError:
        num = -1
    if num < 64 * 2**20:
        raise IdnError(f"--max-memory: expected bytes of at least 64M (e.g. 4G) or auto, got {value!r}")
    return int(num)


@main.command("colmap")
@click.argument("workspace", type=click.Path(path_type=str))
@click.option("-o", "--output", "out", required=True, type=click.Path(path_type=str), help="Output workspace.")
@click.option("--input", "input_", type=click.Choice(["auto", "dense", "sparse"]), default="auto", show_default=True,
              help="COLMAP dense maps, the SfM points, or dense where every image has a map.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
@click.option("--iterations", type=int, default=10, show_default=True, help="Solver iterations per pyramid level.")
@click.option("--max-image-size", type=int, default=None, help="Process at most this long side; write full size.")
@click.option("--images", "images", multiple=True, help="Only these images (repeatable).")
@click.option("--num-source-views", type=int, default=4, show_default=True)
@click.option("--formats", default="png", show_default=True, help="Extra map formats: exr,npy,png,pfm.")
@click.option("--overwrite", is_flag=True, help="Redo views already done (default: resume).")
@click.option("--workers", type=int, default=1, show_default=True, help="Views refined in parallel (processes).")
@click.option("--scheduler", default=None, metavar="tcp://HOST:PORT",
              help="Run the views on this Dask distributed scheduler (retried on worker failure).")
@click.option("--max-memory", default=None, metavar="BYTES|auto",
              help="Solver memory per worker, e.g. 4G; larger views are solved in tiles. "
                   "auto: the available memory shared by the workers.")
def colmap_cmd(workspace, out, input_, device, iterations, max_image_size, images, num_source_views, formats, overwrite,
               workers, scheduler, max_memory):
    """Refine the depth and normal maps of a COLMAP workspace."""
    _passive_omp()
    from idnrefine.pipeline import run_colmap

    bar, progress = _progress_bar()
    try:
        s = run_colmap(workspace, out, input=input_, device=device, iterations=iterations,
                       max_image_size=max_image_size, images=list(images) or None,
                       num_source_views=num_source_views, formats=_formats(formats), overwrite=overwrite,
                       progress=progress, workers=workers, scheduler=scheduler,
                       max_memory=_memory(max_memory, workers))
    finally:
        bar.close()
    click.echo(f"{s['views']} views ({len(s['processed'])} refined, {len(s['skipped'])} already done) -> {out}")
    if s.get("coverage_before") is not None:
        click.echo(f"coverage {100 * s['coverage_before']:.1f}% -> {100 * s['coverage_after']:.1f}%, "
                   f"mean confidence {s['mean_confidence']:.3f}, {s['seconds_per_view']:.2f} s/view "
                   f"(input {s['input']}, device {s['device']})")
    click.echo(f"summary: {out}/summary.json, previews: {out}/previews/")


@main.command("fuse")
@click.argument("workspace", type=click.Path(path_type=str))
@click.option("-o", "--output", "mesh", required=True, type=click.Path(path_type=str), help="Mesh (.ply).")
@click.option("--points", type=click.Path(path_type=str), default=None, help="Also write the point cloud (.ply).")
@click.option("--voxel-size", type=float, default=None, help="Default: 2 px footprints at the median depth.")
@click.option("--trunc-voxels", type=float, default=5.0, show_default=True, help="Truncation in voxels.")
@click.option("--max-depth", type=float, default=None, help="Default: 1.05 x the 99th depth percentile.")
@click.option("--min-confidence", type=float, default=0.0, show_default=True, help="Skip pixels below it.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
def fuse_cmd(workspace, mesh, points, voxel_size, trunc_voxels, max_depth, min_confidence, device):
    """TSDF-fuse an output workspace into a mesh."""
    _passive_omp()
    from pathlib import Path

    from idnrefine.fusion.tsdf import fuse_workspace

    bar, progress = _progress_bar()
    try:
        s = fuse_workspace(workspace, mesh, points_path=points, voxel_size=voxel_size, trunc_voxels=trunc_voxels,
                           max_depth=max_depth, min_confidence=min_confidence, device=device, progress=progress)
    finally:
        bar.close()
    lo, hi = s["bounds"]["min"], s["bounds"]["max"]
    click.echo(f"mesh {mesh}: {s['vertices']} vertices, {s['triangles']} triangles, voxel {s['voxel_size']:.4g}")
    click.echo("bounds " + " ".join(f"[{a:.3g}, {b:.3g}]" for a, b in zip(lo, hi)) + f"; summary {Path(mesh).with_suffix('.json')}")


@main.command("eval")
@click.argument("pred", type=click.Path(path_type=str))
@click.argument("gt", type=click.Path(path_type=str))
@click.option("--json", "json_path", type=click.Path(path_type=str), default=None, help="Default: PRED/eval.json.")
@click.option("--align", is_flag=True, help="Median scale alignment per view (up-to-scale predictions).")
def eval_cmd(pred, gt, json_path, align):
    """Depth and normal metrics of an output workspace against ground truth."""
    from idnrefine.evaluation.evaluate import evaluate_workspace, format_table

    r = evaluate_workspace(pred, gt, align=align, json_path=json_path)
    click.echo(format_table({"mean": r["mean"], **{k: v for k, v in r["views"].items()}}))
    click.echo(f"{r['matched']} views matched; json: {r['json']}")


@main.command("demo")
@click.option("-o", "--output", "out", default="idnrefine-demo", show_default=True, type=click.Path(path_type=str))
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
def demo_cmd(out, seed, device):
    """Build a small synthetic room with exact ground truth, refine, fuse and evaluate it."""
    _passive_omp()
    from idnrefine.demo.run import run_demo
    from idnrefine.evaluation.evaluate import format_table

    bar, progress = _progress_bar("step")
    try:
        s = run_demo(out, seed=seed, device=device, progress=progress)
    finally:
        bar.close()
    click.echo(format_table(s["eval"]))
    r = s["refine"]
    click.echo(f"coverage {100 * r['coverage_before']:.1f}% -> {100 * r['coverage_after']:.1f}%, "
               f"{r['seconds_per_view']:.2f} s/view; mesh {s['fusion']['vertices']} vertices")
    click.echo(f"input: {s['workspace']}  ground truth: {s['ground_truth']}")
    click.echo(f"refined: {s['refined']}  previews: {s['previews']}  mesh: {s['mesh']}  ({s['seconds']:.1f} s)")


# ---------------------------------------------------------------- mvs / train (mvs owner)

@main.command("mvs")
@click.argument("input_path", metavar="INPUT", type=click.Path(path_type=str))
@click.option("-o", "--output", "out", required=True, type=click.Path(path_type=str), help="Output workspace.")
@click.option("--num-source-views", type=int, default=3, show_default=True, help="Source views per target.")
@click.option("--depth-range", nargs=2, type=float, default=None, metavar="MIN MAX",
              help="Depth range to sweep [default: per view from sparse points, else triangulated "
                   "from the poses, else 2-100x the baseline].")
@click.option("--max-image-size", type=int, default=None, help="Work (and write) at most this long side.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
@click.option("--weights", default=None, help="Network checkpoint, or 'planesweep' [default: the shipped "
                                              "network if any, else the plane sweep].")
@click.option("--iterations", type=int, default=10, show_default=True, help="Solver iterations per pyramid level.")
@click.option("--targets", "targets", multiple=True, help="Only these target views (name, stem or index; repeatable).")
@click.option("--every", type=int, default=1, show_default=True, help="Every N-th view is a target.")
@click.option("--frames", "frames", multiple=True, help="Read only these frames of a posed folder (repeatable).")
@click.option("--layout", type=click.Choice(["auto", "colmap", "idn", "deepvideomvs", "scannet", "tum"]), default="auto",
              show_default=True, help="Input layout (auto-detected).")
@click.option("--formats", default="png", show_default=True, help="Extra map formats: exr,npy,png,pfm.")
@click.option("--overwrite", is_flag=True, help="Redo views already done (default: resume).")
def mvs_cmd(input_path, out, num_source_views, depth_range, max_image_size, device, weights, iterations,
            targets, every, frames, layout, formats, overwrite):
    """Dense depth, normals and confidence from posed images (no COLMAP dense, no CUDA needed)."""
    _passive_omp()
    from idnrefine.mvs.run import run_mvs
    from idnrefine.pipeline import resolve_device

    dev = resolve_device(device)
    bar, progress = _progress_bar()
    try:
        s = run_mvs(input_path, out, weights=weights, num_source_views=num_source_views,
                    depth_range=tuple(depth_range) if depth_range else None, max_image_size=max_image_size,
                    device=str(dev), iterations=iterations, targets=list(targets) or None, every=every,
                    frames=list(frames) or None, layout=layout, overwrite=overwrite, formats=_formats(formats),
                    progress=progress)
    finally:
        bar.close()
    click.echo(f"{len(s['targets'])} views ({len(s['written'])} written, {s['skipped_done']} already done) "
               f"with {s['predictor']} -> {out}")
    if s["seconds_predict_per_view"] is not None:
        click.echo(f"{s['seconds_predict_per_view']:.1f} s/view prediction, "
                   f"{s['seconds_refine_per_view'] or 0:.1f} s/view solver (device {s['device']})")
    click.echo(f"summary: {out}/summary.json, previews: {out}/previews/")


@main.command("train")
@click.argument("config", type=click.Path(path_type=str))
def train_cmd(config):
    """Train the mvs network from a JSON/YAML CONFIG (see idnrefine.mvs.train); resumes."""
    _passive_omp()
    from idnrefine.mvs.train import train

    def log(rec: dict) -> None:
        if rec["step"] % 10 == 0 or rec["step"] == 1:
            parts = " ".join(f"{k}={v:.4f}" for k, v in rec.items() if k not in ("step", "stage", "seconds"))
            click.echo(f"step {rec['step']} (stage {rec['stage']}, {rec['seconds']:.0f} s): {parts}", err=True)

    r = train(config, log=log)
    click.echo(f"{r['steps']} steps{' (time limit reached)' if r['stopped_early'] else ''}; "
               f"checkpoint: {r['checkpoint']}")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
