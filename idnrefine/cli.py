"""Command line: parses options, shows progress, words errors. The work lives in the library.

Each command calls one library function (``idnrefine.pipeline``, ``idnrefine.fusion`` ...) and
passes it a progress callback; nothing below this module prints.
"""

from __future__ import annotations

import dataclasses
import errno
import signal
import sys
import threading
import traceback
from collections.abc import Callable
from typing import Any

import click

from idnrefine import __version__
from idnrefine.errors import IdnError
from idnrefine.options import (
    COLMAP_INPUTS,
    DEPTH_SOURCES,
    DEVICES,
    FUSION_MAPS,
    LAYOUTS,
    MAP_FORMATS,
    PLAN_SOURCES,
    PREDICTORS,
    REFINE_LAYOUTS,
    FusionOptions,
    MvsOptions,
    RunOptions,
)

#: exit codes: 2 for errors worded for the user, 128 + the signal for an interrupted run (the shell's
#: convention for a process ended by that signal: 130 for Ctrl-C / SIGINT, 143 for SIGTERM)
EXIT_ERROR = 2


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread: unwinds like Ctrl-C (writes finish, temporaries go)."""

    signum = signal.SIGTERM


def _on_sigterm(signum: int, frame: object) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # a second SIGTERM ends the process at once
    raise _Terminated()


def _catch_sigterm(ctx: click.Context) -> None:
    """Make SIGTERM (kill, timeout, a batch system) exit like Ctrl-C, restored when the command ends.

    pycolmap installs glog's failure handler for SIGTERM when it is imported (a 35-line C stack
    dump, then death), and it would replace a handler set before it: so it is imported first, and
    ours replaces glog's. Only in the main thread (signals are delivered there) and only where
    SIGTERM still has its default or glog's handler, so an embedding program keeps its own.
    """
    if threading.current_thread() is not threading.main_thread():
        return
    # a SIGTERM while pycolmap loads would meet no handler or glog's (a C stack dump): it waits
    # blocked until ours is set, and is delivered to it when the mask is restored below
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
    try:
        try:
            # cv2 before pycolmap: the other order makes cv2's PNG encoder free() through the wrong
            # zlib and abort (seen in a fresh venv of opencv-python-headless 5.1 + pycolmap 4.2.1)
            import cv2  # noqa: F401
            import pycolmap  # noqa: F401
        except ImportError:  # pragma: no cover - a dependency; fine without it
            pass
        previous = signal.getsignal(signal.SIGTERM)
        if previous not in (signal.SIG_DFL, None):  # None: set outside Python (glog)
            return
        signal.signal(signal.SIGTERM, _on_sigterm)

        def restore() -> None:
            signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)

        ctx.call_on_close(restore)
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)


def os_error_of(exc: BaseException) -> OSError | None:
    """The OS error behind ``exc``: itself, or the first OSError among its explicit causes
    (``raise X from oserror``, e.g. a library wrapping one); None when there is none.

    Only ``__cause__`` is followed: an exception raised while merely handling an OS error is a bug.
    """
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        if isinstance(e, OSError):
            return e
        seen.add(id(e))
        e = e.__cause__
    return None


def describe_os_error(exc: OSError) -> str:
    """``PATH: STRERROR`` on one line; for "Not a directory", which part of the path is a file."""
    text = exc.strerror or str(exc) or type(exc).__name__
    if exc.filename is None:
        return text
    where = str(exc.filename) + (f" -> {exc.filename2}" if exc.filename2 is not None else "")
    if exc.errno == errno.ENOTDIR:
        from pathlib import Path

        for parent in Path(str(exc.filename)).parents:
            if parent.exists():
                if not parent.is_dir():
                    text += f" ({parent} is a file)"
                break
    return f"{where}: {text}"


class _Group(click.Group):
    """Turns :class:`IdnError` and OS errors into one line and exit code 2, interrupts into one line.

    An IdnError is worded for the user and printed as it is. An OS error (a read-only or full
    disk, a path through a file) is printed as ``PATH: STRERROR``, also where an exception wraps
    it as its cause: the IdnError a worker's failure is re-raised as here (``idnrefine.parallel``;
    the file named is the view's), a library's error. Anything else is a bug: its traceback shows.
    ``--debug`` shows every traceback.
    """

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except IdnError as exc:
            self._traceback(ctx)
            os_exc = os_error_of(exc.__cause__) if exc.__cause__ is not None else None
            click.echo(f"error: {describe_os_error(os_exc) if os_exc is not None else exc}", err=True)
            ctx.exit(EXIT_ERROR)
        except KeyboardInterrupt as exc:
            out = (ctx.obj or {}).get("output")
            where = f" in {out}" if out else ""
            click.echo(f"interrupted: finished outputs are kept{where}; rerun to resume", err=True)
            ctx.exit(128 + int(getattr(exc, "signum", signal.SIGINT)))
        except (click.exceptions.Exit, click.ClickException, click.exceptions.Abort):
            raise
        except Exception as exc:
            os_exc = os_error_of(exc)
            if os_exc is None:
                raise
            self._traceback(ctx)
            click.echo(f"error: {describe_os_error(os_exc)}", err=True)
            ctx.exit(EXIT_ERROR)

    @staticmethod
    def _traceback(ctx: click.Context) -> None:
        if ctx.obj and ctx.obj.get("debug"):
            traceback.print_exc()


def _note_output(out: str) -> None:
    """Remember the command's output folder, for the line an interrupt prints."""
    ctx = click.get_current_context()
    if isinstance(ctx.obj, dict):
        ctx.obj["output"] = out


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="idnrefine")
@click.option("--debug", is_flag=True, help="Show tracebacks for errors.")
@click.pass_context
def main(ctx: click.Context, debug: bool) -> None:
    """Complete, planar-consistent depth and normal maps from noisy multi-view stereo."""
    ctx.ensure_object(dict)
    ctx.obj["debug"] = debug
    _catch_sigterm(ctx)


# ---------------------------------------------------------------- colmap / fuse / eval / demo (pipeline owner)


def _passive_omp() -> None:
    """Let idle OpenMP threads sleep instead of spin. Must run before torch is imported.

    Measured on the 2-core dev machine with other jobs running: one demo view took 28 s with
    torch's default (spinning) threads and 1.7 s with ``OMP_WAIT_POLICY=PASSIVE`` (same result).
    """
    import os

    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


#: printed before the solver first runs when numba's kernels are not in its on-disk cache: the
#: compilation is ~30 s of silence otherwise (no progress bar when stderr is not a terminal)
COMPILE_NOTICE = "compiling the solver's kernels (first run after install, about 30 s)..."
#: the same for ``mvs``'s PatchMatch kernels (~20 s), alone or with the solver's
PATCHMATCH_COMPILE_NOTICE = "compiling PatchMatch's kernels (first run after install, about 20 s)..."
BOTH_COMPILE_NOTICE = "compiling PatchMatch's and the solver's kernels (first run after install, about 50 s)..."
#: the progress stages after which the solver's kernels run (the pipeline's ``progress`` stages)
_SOLVER_STAGES = ("predict", "refine", "view")


def _compile_notice(device: str, mvs: MvsOptions | None = None) -> str | None:
    """The notice for the numba kernels this run will compile (CPU runs without a warm cache), or
    None: the solver's, and with ``mvs`` selecting PatchMatch its kernels too."""
    from idnrefine.solver import fast
    from idnrefine.tensors import resolve_device

    if resolve_device(device).type != "cpu":
        return None
    solver = not fast.kernels_cached()
    patchmatch = False
    if mvs is not None:
        from idnrefine.mvs.predictor import predictor_name

        if predictor_name(mvs) == "patchmatch":
            from idnrefine.mvs import patchmatch as pm

            patchmatch = not pm.kernels_cached()
    if solver and patchmatch:
        return BOTH_COMPILE_NOTICE
    return COMPILE_NOTICE if solver else PATCHMATCH_COMPILE_NOTICE if patchmatch else None


def _progress_bar(unit: str = "view", *, device: str | None = None, mvs: MvsOptions | None = None):
    """A tqdm bar on stderr driven by ``progress(stage, done, total)``; hidden when not a TTY.

    With ``device``, the first solver stage with work left says :func:`_compile_notice` first
    where the kernels are not cached (errors found before that still come as one line alone).
    """
    from tqdm import tqdm

    bar = tqdm(total=0, unit=unit, file=sys.stderr, disable=not sys.stderr.isatty(), leave=False)
    notice = [device] if device is not None else []

    def progress(stage: str, done: int, total: int) -> None:
        if notice and stage in _SOLVER_STAGES and done < total:
            text = _compile_notice(notice.pop(), mvs)
            if text is not None:
                tqdm.write(text, file=sys.stderr)
        if bar.total != total:
            bar.reset(total=total)
        bar.set_description(stage)
        bar.n = done
        bar.refresh()

    return bar, progress


def _formats(value: str) -> tuple[str, ...]:
    return tuple(f.strip().lower() for f in value.split(",") if f.strip())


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
    except (ValueError, IndexError):
        num = -1
    if num < 64 * 2**20:
        raise IdnError(f"--max-memory: expected bytes of at least 64M (e.g. 4G) or auto, got {value!r}")
    return int(num)


# ---------------------------------------------------------------- options shared by the commands
# Every default below is read from the options objects (idnrefine.options): none is written here.

_RUN = RunOptions()
_MVS = MvsOptions()
_FUSE = FusionOptions()


def _compose(*decorators: Callable) -> Callable:
    def apply(f: Callable) -> Callable:
        for d in reversed(decorators):
            f = d(f)
        return f

    return apply


device_option = click.option(
    "--device",
    type=click.Choice(list(DEVICES)),
    default=_RUN.device,
    show_default=True,
    help="auto: CUDA when torch sees one, else CPU.",
)

#: the options of the per-view runner, shared by ``colmap`` and ``mvs`` (same names, defaults, meanings)
run_options = _compose(
    click.option("-o", "--output", "out", required=True, type=click.Path(path_type=str), help="Output workspace."),
    device_option,
    click.option(
        "--iterations",
        type=int,
        default=_RUN.solver.iterations,
        show_default=True,
        help="Solver iterations per pyramid level.",
    ),
    click.option(
        "--fine-iterations",
        type=int,
        default=_RUN.solver.fine_iterations,
        show_default=True,
        help="Solver iterations at the finest level of a pyramid, which starts from the coarser "
        "level's solution (sparse or holed input).",
    ),
    click.option(
        "--max-image-size",
        type=int,
        default=_RUN.max_image_size,
        help="Work at most this long side; results are written at the input's size.",
    ),
    click.option(
        "--images",
        "--targets",
        "images",
        multiple=True,
        help="Only these target views: name, stem or index (repeatable).",
    ),
    click.option(
        "--every",
        type=int,
        default=_RUN.every,
        show_default=True,
        help="Every N-th view is a target (without --images).",
    ),
    click.option(
        "--num-source-views",
        type=int,
        default=_RUN.num_source_views,
        show_default=True,
        help="Views each target's depth is checked against (geometric consistency).",
    ),
    click.option(
        "--formats",
        default=",".join(_RUN.formats),
        show_default=True,
        help="Map copies in maps/ besides COLMAP .bin: any of " + ",".join(MAP_FORMATS) + ".",
    ),
    click.option("--overwrite", is_flag=True, help="Redo views already done (default: resume)."),
    click.option(
        "--workers",
        type=int,
        default=_RUN.workers,
        show_default=True,
        help="Views computed in parallel (local processes).",
    ),
    click.option(
        "--scheduler",
        default=_RUN.scheduler,
        metavar="tcp://HOST:PORT",
        help="Run the views on this Dask distributed scheduler (retried on worker failure).",
    ),
    click.option(
        "--max-memory",
        default=None,
        metavar="BYTES|auto",
        help="Solver memory per worker, e.g. 4G; larger views are solved in tiles. "
        "auto: the available memory shared by the workers.",
    ),
    click.option(
        "--depth-from",
        type=click.Choice(list(DEPTH_SOURCES)),
        default=_RUN.depth_from,
        show_default=True,
        help="matcher: stereo/MVS/network depth, trusted less on texture-less patches; "
        "sensor: RGB-D/LiDAR depth, whatever the texture.",
    ),
)


def _run_options(
    device: str,
    iterations: int,
    fine_iterations: int | None,
    max_image_size: int | None,
    images: tuple[str, ...],
    every: int,
    num_source_views: int,
    formats: str,
    overwrite: bool,
    workers: int,
    scheduler: str | None,
    max_memory: str | None,
    depth_from: str,
) -> RunOptions:
    if workers < 1:  # before --max-memory auto divides by it
        raise IdnError(f"--workers must be at least 1, got {workers}")
    return RunOptions(
        device=device,
        max_image_size=max_image_size,
        images=tuple(images) or None,
        every=every,
        num_source_views=num_source_views,
        formats=_formats(formats),
        overwrite=overwrite,
        workers=workers,
        scheduler=scheduler,
        max_memory=_memory(max_memory, workers),
        depth_from=depth_from,
        solver=dataclasses.replace(_RUN.solver, iterations=iterations, fine_iterations=fine_iterations),
    ).check()


def _listed(d: dict, what: str, limit: int = 4) -> list[str]:
    names = list(d)
    lines = [f"note: {n}: {d[n]}{what}" for n in names[:limit]]
    if len(names) > limit:
        lines.append(f"note: and {len(names) - limit} more views{what} (summary.json lists them)")
    return lines


def _run_summary(s: dict, out: str) -> None:
    for line in (
        _listed(s.get("fallback") or {}, ": refined from its SfM points instead")
        + _listed(s.get("unusable") or {}, ": skipped")
        + _listed({n: "its input changed since it was written" for n in s.get("redone_changed") or []}, ": redone")
    ):
        click.echo(line, err=True)
    bad = s.get("implausible") or {}
    if bad:
        click.echo(
            f"note: dropped {sum(bad.values())} implausible depths (far outside the scene's range) in {len(bad)} views",
            err=True,
        )
    click.echo(
        f"{len(s['targets'])} views ({len(s['refined'])} refined, {len(s['already_done'])} already done)"
        + (f" with {s['predictor']}" if s.get("predictor") else "")
        + f" -> {out}"
    )
    if s.get("coverage_before") is not None:
        per_view = s.get("seconds_per_view")
        predict = s.get("seconds_predict_per_view")
        geometric = s.get("seconds_geometric_per_view")
        timing = (
            (f", {predict:.1f} s/view prediction" if predict else "")
            + (f", {geometric:.1f} s/view geometric pass" if geometric else "")
            + (f", {per_view:.2f} s/view refinement" if per_view else "")
        )
        click.echo(
            f"coverage {100 * s['coverage_before']:.1f}% -> {100 * s['coverage_after']:.1f}%, "
            f"mean confidence {s['mean_confidence']:.3f}{timing} (input {s['input']['kind']}, "
            f"device {s['device']})"
        )
    for line in s.get("advice") or []:
        click.echo(f"note: {line}", err=True)
    click.echo(f"summary: {out}/summary.json, previews: {out}/previews/")


@main.command("colmap")
@click.argument("workspace", type=click.Path(path_type=str))
@click.option(
    "--input",
    "input_",
    type=click.Choice(list(COLMAP_INPUTS)),
    default="auto",
    show_default=True,
    help="COLMAP dense maps, the SfM points, or dense where every image has a map.",
)
@run_options
def colmap_cmd(workspace: str, out: str, input_: str, **run: Any) -> None:
    """Refine the depth and normal maps of a COLMAP workspace."""
    _note_output(out)
    _passive_omp()
    from idnrefine.pipeline import run_colmap

    options = _run_options(**run)
    bar, progress = _progress_bar(device=options.device)
    try:
        s = run_colmap(workspace, out, options, input=input_, progress=progress)
    finally:
        bar.close()
    _run_summary(s, out)


@main.command("refine")
@click.argument("input_path", metavar="INPUT", type=click.Path(path_type=str))
@click.option(
    "--layout",
    type=click.Choice(list(REFINE_LAYOUTS)),
    default="auto",
    show_default=True,
    help="COLMAP workspace, MVSNet-family output (cams/, depth_est/, confidence/, pair.txt) or "
    "OpenMVS .dmap files (auto-detected).",
)
@click.option(
    "--input",
    "input_",
    type=click.Choice(list(COLMAP_INPUTS)),
    default="auto",
    show_default=True,
    help="For a COLMAP workspace: its dense maps, its SfM points, or dense where a view has a map.",
)
@click.option(
    "--input-layout",
    is_flag=True,
    default=_RUN.input_layout,
    help="Also write the refined maps in the input's own layout (OUT/mvsnet/ or OUT/openmvs/).",
)
@run_options
def refine_cmd(input_path: str, out: str, layout: str, input_: str, input_layout: bool, **run: Any) -> None:
    """Refine the depth maps of a COLMAP workspace, a deep-MVS network's output or OpenMVS."""
    _note_output(out)
    _passive_omp()
    from idnrefine.pipeline import run_refine

    options = dataclasses.replace(_run_options(**run), input_layout=input_layout)
    bar, progress = _progress_bar(device=options.device)
    try:
        s = run_refine(input_path, out, options, layout=layout, colmap_input=input_, progress=progress)
    finally:
        bar.close()
    _run_summary(s, out)
    if s.get("input_layout"):
        click.echo(f"input layout: {s['input_layout']}")


@main.command("fuse")
@click.argument("workspace", type=click.Path(path_type=str))
@click.option("-o", "--output", "mesh", required=True, type=click.Path(path_type=str), help="Mesh (.ply).")
@click.option("--points", type=click.Path(path_type=str), default=None, help="Also write the point cloud (.ply).")
@click.option(
    "--voxel-size",
    type=float,
    default=_FUSE.voxel_size,
    help=f"Default: {_FUSE.voxel_pixels:g} px footprints at the median depth.",
)
@click.option("--trunc-voxels", type=float, default=_FUSE.trunc_voxels, show_default=True, help="Truncation in voxels.")
@click.option("--max-depth", type=float, default=_FUSE.max_depth, help="Default: 1.05 x the 99th depth percentile.")
@click.option(
    "--min-confidence", type=float, default=_FUSE.min_confidence, show_default=True, help="Skip pixels below it."
)
@click.option(
    "--maps",
    type=click.Choice(FUSION_MAPS),
    default=_FUSE.maps,
    show_default=True,
    help="refined, or raw: an mvs run's predictions before refinement (its .photometric.bin maps).",
)
@device_option
def fuse_cmd(
    workspace: str,
    mesh: str,
    points: str | None,
    voxel_size: float | None,
    trunc_voxels: float,
    max_depth: float | None,
    min_confidence: float,
    maps: str,
    device: str,
) -> None:
    """TSDF-fuse an output workspace into a mesh."""
    _passive_omp()
    from pathlib import Path

    from idnrefine.fusion.tsdf import fuse_workspace

    bar, progress = _progress_bar()
    try:
        options = FusionOptions(
            voxel_size=voxel_size,
            trunc_voxels=trunc_voxels,
            max_depth=max_depth,
            min_confidence=min_confidence,
            device=device,
            maps=maps,
        ).check()
        s = fuse_workspace(workspace, mesh, options, points_path=points, progress=progress)
    finally:
        bar.close()
    lo, hi = s["bounds"]["min"], s["bounds"]["max"]
    click.echo(f"mesh {mesh}: {s['vertices']} vertices, {s['triangles']} triangles, voxel {s['voxel_size']:.4g}")
    click.echo(
        "bounds "
        + " ".join(f"[{a:.3g}, {b:.3g}]" for a, b in zip(lo, hi))
        + f"; summary {Path(mesh).with_suffix('.json')}"
    )


@main.command("eval")
@click.argument("pred", type=click.Path(path_type=str))
@click.argument("gt", type=click.Path(path_type=str))
@click.option(
    "--json",
    "json_path",
    type=click.Path(path_type=str),
    default=None,
    help="Write the metrics here. Default: PRED/eval.json when PRED is an output workspace of "
    "idnrefine colmap/refine/mvs, else none (PRED may be someone's input).",
)
@click.option("--align", is_flag=True, help="Median scale alignment per view (up-to-scale predictions).")
def eval_cmd(pred, gt, json_path, align):
    """Depth and normal metrics of an output workspace against ground truth."""
    from idnrefine.evaluation.evaluate import evaluate_workspace, format_table

    r = evaluate_workspace(pred, gt, align=align, json_path=json_path)
    click.echo(format_table({"mean": r["mean"], **{k: v for k, v in r["views"].items()}}))
    if r["json"] is not None:
        click.echo(f"{r['matched']} views matched; json: {r['json']}")
    else:
        click.echo(
            f"{r['matched']} views matched; no json written ({pred} is not an output workspace of "
            "idnrefine colmap/refine/mvs; use --json PATH)"
        )


@main.command("demo")
@click.option("-o", "--output", "out", default="idnrefine-demo", show_default=True, type=click.Path(path_type=str))
@click.option("--seed", type=int, default=0, show_default=True)
@device_option
def demo_cmd(out, seed, device):
    """Build a small synthetic room with exact ground truth, refine, fuse and evaluate it."""
    _note_output(out)
    _passive_omp()
    from idnrefine.demo.run import run_demo
    from idnrefine.evaluation.evaluate import format_table

    bar, progress = _progress_bar("step", device=device)
    try:
        s = run_demo(out, seed=seed, device=device, progress=progress)
    finally:
        bar.close()
    click.echo(format_table(s["eval"]))
    r = s["refine"]
    click.echo(
        f"coverage {100 * r['coverage_before']:.1f}% -> {100 * r['coverage_after']:.1f}%, "
        f"{r['seconds_per_view']:.2f} s/view; mesh {s['fusion']['vertices']} vertices"
    )
    click.echo(f"input: {s['workspace']}  ground truth: {s['ground_truth']}")
    click.echo(f"refined: {s['refined']}  previews: {s['previews']}  mesh: {s['mesh']}  ({s['seconds']:.1f} s)")


# ---------------------------------------------------------------- mvs / train (mvs owner)


@main.command("mvs")
@click.argument("input_path", metavar="INPUT", type=click.Path(path_type=str))
@click.option(
    "--predictor",
    type=click.Choice(list(PREDICTORS)),
    default=_MVS.predictor,
    show_default=True,
    help="auto: the shipped network if any, else patchmatch (PatchMatch stereo, CPU); planesweep: "
    "the plane sweep (torch, CPU or CUDA; about half the time).",
)
@click.option("--weights", default=_MVS.weights, help="Network checkpoint (implies the network predictor).")
@click.option(
    "--matching-views",
    type=int,
    default=_MVS.matching_views,
    show_default=True,
    help="Source images each target is matched against.",
)
@click.option(
    "--geometric/--no-geometric",
    default=_MVS.geometric,
    show_default=True,
    help="PatchMatch's geometric pass: refine every planned view once more against its sources' depth maps.",
)
@click.option(
    "--depth-range",
    nargs=2,
    type=float,
    default=_MVS.depth_range,
    metavar="MIN MAX",
    help="Depth range to sweep [default: per view triangulated from the poses (with --plan-from "
    "points: from the sparse points first), else 2-100x the baseline].",
)
@click.option(
    "--plan-from",
    type=click.Choice(list(PLAN_SOURCES)),
    default=_MVS.plan_from,
    show_default=True,
    help="What each view's depth range and matching views come from: the poses (SIFT triangulation, "
    "frustum overlap) or a COLMAP model's sparse points (COLMAP's rule; measured worse on video).",
)
@click.option(
    "--layout",
    type=click.Choice(list(LAYOUTS)),
    default=_MVS.layout,
    show_default=True,
    help="Input layout (auto-detected).",
)
@click.option("--frames", "frames", multiple=True, help="Read only these frames of a posed folder (repeatable).")
@run_options
def mvs_cmd(
    input_path: str,
    out: str,
    predictor: str,
    weights: str | None,
    matching_views: int,
    geometric: bool,
    depth_range: tuple[float, float] | None,
    plan_from: str,
    layout: str,
    frames: tuple[str, ...],
    **run: Any,
) -> None:
    """Dense depth, normals and confidence from posed images (no COLMAP dense, no CUDA needed)."""
    _note_output(out)
    _passive_omp()
    from idnrefine.pipeline import run_mvs

    options = _run_options(**run)
    mvs = MvsOptions(
        predictor=predictor,
        weights=weights,
        matching_views=matching_views,
        geometric=geometric,
        depth_range=(depth_range[0], depth_range[1]) if depth_range else None,
        plan_from=plan_from,
        layout=layout,
        frames=tuple(frames) or None,
    ).check()
    bar, progress = _progress_bar(device=options.device, mvs=mvs)
    try:
        s = run_mvs(input_path, out, options, mvs, progress=progress)
    finally:
        bar.close()
    _run_summary(s, out)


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
    click.echo(
        f"{r['steps']} steps{' (time limit reached)' if r['stopped_early'] else ''}; checkpoint: {r['checkpoint']}"
    )


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
