"""The per-view runner shared by ``idnrefine colmap``, ``idnrefine mvs`` and the Python API.

One run over views, whatever fills a view's input maps:

1. read the input (:class:`RunInput`): a COLMAP workspace (its dense maps or its SfM points) or,
   for ``mvs``, posed images;
2. choose the targets (``RunOptions.images`` / ``every``) and work at ``max_image_size``
   (:mod:`idnrefine.resample`);
3. ``mvs`` only, the **predictor stage**: plan depth ranges and matching views
   (:func:`idnrefine.mvs.plan_views`), predict every planned view (:class:`PredictJob`; cached in
   the output workspace, so a rerun reuses them);
4. per target (:class:`ViewJob`): hybrid confidence against its source views, the solver
   (:func:`idnrefine.refine.refine_view`), the result brought back to the input's size and written
   with its previews (:class:`~idnrefine.io.workspace.OutputWorkspace`);
5. ``summary.json`` for the whole workspace, merged with earlier runs (docs/formats.md).

Views finished earlier are skipped (resume). Steps 3 and 4 run serially, on local worker processes
(``workers``) or on a Dask cluster (``scheduler``), all through the same job functions. Nothing
here prints: long work reports through ``progress(stage, done, total)``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from idnrefine import __version__
from idnrefine.errors import IdnError
from idnrefine.options import (
    COLMAP_CONSISTENCY,
    MVS_CONSISTENCY,
    NETWORK_CONSISTENCY,
    ConsistencyOptions,
    MvsOptions,
    RunOptions,
    as_dict,
)
from idnrefine.records import RefineResult, Scene, View
from idnrefine.resample import downscale_view, upscale_result

Progress = Callable[[str, int, int], None]

#: 16-bit PNG depth copies must hold the deepest refined depth: we allow 10x the input's 99th
#: percentile (deeper pixels are stored as missing in the PNG copy only; the .bin map keeps them)
PNG_HEADROOM = 10.0


def _noop(stage: str, done: int, total: int) -> None:
    pass


# ------------------------------------------------------------------------------------- inputs


@dataclass(frozen=True)
class RunInput:
    """Where a run's views come from; small and picklable, so that workers read their own views.

    Attributes:
        command: ``colmap`` (a COLMAP workspace with its maps or points), ``mvs`` (posed images
            or a COLMAP model, depth from the predictor stage) or ``refine`` (any input with depth:
            a COLMAP workspace, MVSNet-family outputs or OpenMVS depth maps, by ``layout``).
        path: the input folder.
        input: ``colmap`` (and ``refine`` of a COLMAP workspace): ``dense``, ``sparse`` or ``auto``.
        layout: ``mvs``: the posed layout (``MvsOptions.layout``); ``refine``: ``auto``, ``colmap``,
            ``mvsnet`` or ``openmvs`` (``detect_layout``).
        frames: ``mvs`` only: read only these frames (``MvsOptions.frames``).
    """

    command: str
    path: str
    input: str = "auto"
    layout: str = "auto"
    frames: tuple[str, ...] | None = None


def detect_layout(path: str | Path) -> str:
    """What ``idnrefine refine`` was given: ``colmap``, ``mvsnet`` or ``openmvs``; IdnError otherwise."""
    from idnrefine.io.colmap import find_model
    from idnrefine.io.mvsnet import detect_mvsnet
    from idnrefine.io.openmvs import detect_openmvs

    p = Path(path)
    if not p.exists():
        raise IdnError("input not found", p)
    if p.is_file() and p.suffix.lower() == ".dmap":
        return "openmvs"
    if detect_mvsnet(p):
        return "mvsnet"
    if detect_openmvs(p):
        return "openmvs"
    try:
        find_model(p)
        return "colmap"
    except IdnError:
        pass
    raise IdnError(
        "not a COLMAP workspace, MVSNet-family output (cams/ + depth_est/) or folder of OpenMVS "
        ".dmap files; --layout forces one",
        p,
    )


def read_input(src: RunInput, names: Sequence[str] | None = None) -> Scene:
    """The input's views (for ``colmap``, only ``names`` when given)."""
    if src.command == "refine":
        layout = src.layout if src.layout != "auto" else detect_layout(src.path)
        if layout == "mvsnet":
            from idnrefine.io.mvsnet import read_mvsnet

            return read_mvsnet(src.path)
        if layout == "openmvs":
            from idnrefine.io.openmvs import read_openmvs

            return read_openmvs(src.path)
        src = dataclasses.replace(src, command="colmap")
    if src.command == "colmap":
        from idnrefine.io.colmap import read_colmap

        return read_colmap(src.path, input=src.input, images=None if names is None else list(names))
    from idnrefine.mvs.stage import read_mvs_input

    return read_mvs_input(src.path, src.frames, src.layout)


def input_pairs(scene: Scene) -> dict[str, list[str]] | None:
    """Source views the input itself names (best first), or None: MVSNet's ``pair.txt``
    (``Scene.meta["pairs"]``) or OpenMVS's neighbour view ids."""
    if scene.meta.get("pairs"):
        return dict(scene.meta["pairs"])
    ids = {v.meta.get("view_id"): v.name for v in scene.views}
    if not any(v.meta.get("neighbours") for v in scene.views):
        return None
    return {v.name: [ids[i] for i in v.meta.get("neighbours") or [] if i in ids] for v in scene.views}


def select_targets(scene: Scene, images: Sequence[str | int] | None, every: int) -> list[View]:
    """The target views: ``images`` by name, stem or index, else every ``every``-th view."""
    views = scene.views
    if not images:
        return views[:: max(1, int(every))]
    by_name = {v.name: v for v in views}
    by_stem: dict[str, View] = {}
    for v in views:
        by_stem.setdefault(Path(v.name).stem, v)
    out, seen = [], set()
    for t in images:
        key = str(t)
        hit: View | None = by_name.get(key) or by_stem.get(key)
        if hit is None and key.isdigit() and int(key) < len(views):
            hit = views[int(key)]
        if hit is None:
            raise IdnError(f"--images: view {key!r} is not in the input", scene.root)
        if hit.name not in seen:
            seen.add(hit.name)
            out.append(hit)
    return out


def png_depth_scale(depths: Sequence[np.ndarray | None]) -> float:
    """Depth scale of a workspace's PNG copies, from its input depths.

    COLMAP scenes have arbitrary units (sacre-coeur's sparse depths reach ~90), so a fixed 1000
    (millimetres) overflows 16 bits. We take the largest of 1000, 500, 200, 100, 50, ... for which
    ``PNG_HEADROOM`` x the 99th percentile of the input depth fits.
    """
    vals = [d[np.isfinite(d) & (d > 0)] for d in depths if d is not None]
    vals = [x for x in vals if x.size]
    if not vals:
        return 1000.0
    top = PNG_HEADROOM * float(np.percentile(np.concatenate(vals), 99))
    limit = 65535.0 / max(top, 1e-9)
    for e in range(3, -9, -1):
        for m in (1.0, 0.5, 0.2):
            if m * 10.0**e <= limit:
                return m * 10.0**e
    return 1e-9


# --------------------------------------------------------------------------------------- jobs


@dataclass(frozen=True)
class PredictJob:
    """One view of the ``mvs`` predictor stage (picklable; the worker reads its own views).

    Attributes:
        source: the input; out: the output workspace (the prediction is cached there).
        name: the view to predict; sources: its matching views.
        depth_range: ``(near, far)`` to sweep.
        options, mvs: the run's options (``max_image_size``, device; predictor and weights).
        geometric: the target's geometric pass (``MvsOptions.geometric``) from the predictions
            of it and its sources cached in ``out``, instead of its prediction.
    """

    source: RunInput
    out: str
    name: str
    sources: tuple[str, ...]
    depth_range: tuple[float, float]
    options: RunOptions
    mvs: MvsOptions
    geometric: bool = False


@dataclass(frozen=True)
class ViewJob:
    """One target's refinement (picklable and small: workers read their own inputs).

    Attributes:
        source: the input (``source.input`` already resolved, so that every worker reads alike).
        out: the output workspace (already initialised).
        name: the target; sources: the views its depth is checked against.
        depth_scale: depth scale of the PNG copies.
        options: the run's options.
        consistency: the hybrid confidence's options (the input's preset unless given).
        geometric: ``mvs``: the target and the views it is checked against start from their
            geometric passes instead of their predictions.
    """

    source: RunInput
    out: str
    name: str
    sources: tuple[str, ...]
    depth_scale: float
    options: RunOptions
    consistency: ConsistencyOptions
    geometric: bool = False


def _working(scene: Scene, name: str, max_image_size: int | None) -> View:
    return downscale_view(scene.view(name), max_image_size)


def predict_job(job: PredictJob, scene: Scene | None = None, predictor: Any = None) -> dict:
    """Predict one view (or run its geometric pass) and cache it in the output workspace; returns
    its stats."""
    from idnrefine.io.workspace import OutputWorkspace
    from idnrefine.mvs.predictor import load_predictor
    from idnrefine.mvs.stage import geometric_view, predict_view
    from idnrefine.tensors import resolve_device

    t0 = time.perf_counter()
    scene = scene or read_input(job.source)
    dev = resolve_device(job.options.device)
    predictor = predictor or load_predictor(job.mvs, device=dev)
    size = job.options.max_image_size
    ow = OutputWorkspace(job.out)
    target = _working(scene, job.name, size)
    sources = [_working(scene, s, size) for s in job.sources]
    if not job.geometric:
        ow.save_prediction(job.name, predict_view(target, sources, predictor, job.depth_range, device=dev))
        return {"seconds_predict": round(time.perf_counter() - t0, 4)}
    initial = ow.load_prediction(job.name)
    if initial is None:
        raise IdnError(f"view {job.name}: its mvs prediction is missing (rerun to predict it)", ow.root / "mvs")
    pred = geometric_view(
        target, sources, predictor, job.depth_range, initial, [ow.load_prediction(s) for s in job.sources], device=dev
    )
    ow.save_prediction(job.name, pred, kind="geometric")
    return {"seconds_geometric": round(time.perf_counter() - t0, 4)}


def _predicted(view: View, pred: dict[str, np.ndarray] | None, out: str) -> View:
    from idnrefine.mvs.stage import prediction_view

    if pred is None:
        raise IdnError(
            f"view {view.name}: its mvs prediction is missing from the output workspace (rerun to predict it)",
            Path(out) / "mvs",
        )
    return prediction_view(view, pred)


def _raw_prediction(target: View, full: View) -> RefineResult:
    """The predictor's own maps at the image's size (brought up like a result), normals facing the
    camera: what ``mvs`` writes as COLMAP photometric maps."""
    from idnrefine import geometry
    from idnrefine.tensors import map_tensor, matrix_tensor

    n = geometry.face_camera(map_tensor(np.asarray(target.normal)), matrix_tensor(target.K))
    c = np.clip(np.nan_to_num(np.asarray(target.confidence, np.float32)), 0.0, 1.0)
    small = RefineResult(target.name, np.asarray(target.depth, np.float32), n[0].permute(1, 2, 0).numpy(), c, c, c, {})
    return upscale_result(small, target, full)


def compute_view(
    job: ViewJob,
    scene: Scene | None = None,
    predictions: dict[str, dict[str, np.ndarray]] | None = None,
    geometric: dict[str, dict[str, np.ndarray]] | None = None,
) -> tuple[dict, Callable[[], None]]:
    """Refine one target: its stats and a callable that writes it (atomically, the preview last).

    The serial runner writes one view in a background thread while it refines the next (the PNG
    encoders release the GIL); the callable holds the full-size maps until it has run. Without
    ``scene`` the job reads the target and its sources itself (only those views, for ``colmap``).
    """
    from idnrefine.io.workspace import OutputWorkspace, WorkspaceLayout
    from idnrefine.refine import refine_view

    o = job.options
    if scene is None:
        scene = read_input(job.source, [job.name, *job.sources])
    full = scene.view(job.name)
    target = _working(scene, job.name, o.max_image_size)
    sources = [_working(scene, s, o.max_image_size) for s in job.sources]
    input_depth = full.depth
    raw: RefineResult | None = None
    if job.source.command == "mvs":
        layout = WorkspaceLayout(job.out)

        kind = "geometric" if job.geometric else "initial"
        given = geometric if job.geometric else predictions

        def pred(name: str) -> dict[str, np.ndarray] | None:
            got = given.get(name) if given is not None else None
            return got if got is not None else layout.load_prediction(name, kind)

        target = _predicted(target, pred(job.name), job.out)
        sources = [_predicted(s, pred(s.name), job.out) for s in sources]
        d0 = np.asarray(target.depth)
        input_depth = cv2.resize(d0, (full.width, full.height), interpolation=cv2.INTER_NEAREST)
        raw = _raw_prediction(target, full)
    points = None
    if job.source.command == "colmap" and target.meta.get("input") == "dense" and job.consistency.points_tau > 0:
        from idnrefine.io.colmap import sparse_depth

        points = sparse_depth(target, scene)  # its sparse model checks a dense map (confidence.points)
    res: RefineResult = refine_view(
        target,
        sources,
        consistency=job.consistency,
        solver=o.solver,
        device=o.device,
        max_memory_bytes=o.max_memory,
        points=points,
    )
    up = upscale_result(res, target, full)
    stats = dict(res.stats)
    valid_in = np.isfinite(input_depth) & (input_depth > 0) if input_depth is not None else np.zeros(1, bool)
    stats.update(
        coverage_before=float(valid_in.mean()),
        coverage_after=float(np.mean(np.isfinite(up.depth) & (up.depth > 0))),
        mean_confidence=float(up.confidence.mean()),
        processed_size=[target.width, target.height],
        height=full.height,
        width=full.width,
        png_out_of_range=int(np.sum(up.depth > 65535.0 / job.depth_scale)),
    )

    def write() -> None:
        ow = OutputWorkspace(job.out, overwrite=o.overwrite, depth_scale=job.depth_scale)
        if raw is not None:  # before write_view: its preview marks the view done
            ow.write_raw(job.name, raw.depth, raw.normal, raw.confidence)
        ow.write_view(
            job.name, up.depth, up.normal, up.confidence, formats=o.formats, input_depth=input_depth, image=full.image
        )

    return stats, write


def process_view(job: ViewJob, scene: Scene | None = None) -> dict:
    """Refine one view and write its maps; return its stats (the workers' entry point)."""
    stats, write = compute_view(job, scene)
    write()
    return stats


def run_job(job: ViewJob | PredictJob, threads: int) -> dict:
    """A job in a worker process with ``threads`` threads (``idnrefine.parallel`` calls this)."""
    from idnrefine.parallel import apply_threads

    apply_threads(threads)
    return predict_job(job) if isinstance(job, PredictJob) else process_view(job)


def _run_jobs(jobs: Sequence[Any], options: RunOptions, on_done: Callable[[str, dict], None]) -> None:
    from idnrefine import parallel

    if options.scheduler is not None:
        parallel.run_dask(jobs, options.scheduler, run_job, on_done=on_done)
    else:
        parallel.run_local(jobs, options.workers, run_job, on_done=on_done)


# ------------------------------------------------------------------------------ resume checks


def input_fingerprint(src: RunInput) -> str:
    """Content fingerprint of what every view of the input shares: the model or the pose files.

    COLMAP: the sparse model's files. Posed folders: every file in the folder and its first level of
    subfolders except images and depth maps (poses, intrinsics, camera lists); the images are
    fingerprinted per view (:func:`view_fingerprint`).
    """
    from idnrefine.io.workspace import file_fingerprint

    root = Path(src.path)
    if src.command in ("colmap", "refine") or src.layout == "colmap":
        from idnrefine.io.colmap import find_model

        try:
            model = find_model(root)
        except IdnError:
            model = None
        if model is not None:
            return file_fingerprint(*sorted(p for p in model.iterdir() if p.is_file()))
    skip = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".exr", ".npy", ".pfm", ".bin", ".dmap"}
    files = [
        p for p in sorted(root.glob("*")) + sorted(root.glob("*/*")) if p.is_file() and p.suffix.lower() not in skip
    ]
    return file_fingerprint(*files)


def view_fingerprint(view: View, src: RunInput) -> str:
    """Content fingerprint of one view's own inputs: its image and, for dense COLMAP input, its maps."""
    from idnrefine.io.workspace import file_fingerprint

    paths: list[Path | None] = [view.image_path]
    for key in ("depth_file", "confidence_file", "dmap"):  # network / OpenMVS maps
        if view.meta.get(key):
            paths.append(Path(src.path) / view.meta[key] if key == "dmap" else Path(view.meta[key]))
    map_type = view.meta.get("map_type")
    if src.command in ("colmap", "refine") and map_type:
        stereo = Path(src.path) / "stereo"
        paths += [
            stereo / "depth_maps" / f"{view.name}.{map_type}.bin",
            stereo / "normal_maps" / f"{view.name}.{map_type}.bin",
        ]
    return file_fingerprint(*paths) + f":{view.meta.get('input')}"


def _identity(
    src: RunInput, o: RunOptions, m: MvsOptions | None, consistency: ConsistencyOptions, predictor: str | None = None
) -> dict:
    """What a resumed run must share with the run that wrote the workspace (the manifest's core).

    ``predictor``: the name of the predictor ``mvs`` runs. ``auto`` resolves by version and device
    (the plane sweep before PatchMatch became the default, and on CUDA), so the resolved name is
    part of the identity: a resume must not mix one predictor's cached maps with another's."""
    from idnrefine.io.workspace import file_fingerprint

    shaping: dict[str, Any] = {
        # not --input: which maps a view was refined from is in its own fingerprint (view_fingerprint)
        "command": src.command,
        "max_image_size": o.max_image_size,
        "num_source_views": o.num_source_views,
        "solver": as_dict(o.solver),
        "consistency": as_dict(consistency),
    }
    if m is not None:
        mv = as_dict(m)
        mv["weights"] = None if m.weights is None else file_fingerprint(m.weights)
        mv["resolved"] = predictor
        shaping["mvs"] = mv
    return {
        "input": {"path": str(Path(src.path).resolve()), "fingerprint": input_fingerprint(src)},
        "options": json.loads(json.dumps(shaping)),
    }


def _differences(old: dict, new: dict, prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k), new.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k}")
    return out


def check_output(out: Path, ws: Path, identity: dict, overwrite: bool) -> dict:
    """The manifest to write, or IdnError when ``out`` holds another run's output (or foreign files).

    A workspace is resumed only when its manifest names the same input (path and content
    fingerprint) and the same result-shaping options; otherwise the run stops with one line that
    says how to go on. ``--overwrite`` starts the workspace afresh.
    """
    from idnrefine import __version__
    from idnrefine.io.workspace import WorkspaceLayout, is_workspace_like

    if ws.exists() and out.exists() and out.resolve() == ws.resolve():
        raise IdnError("output folder must differ from the input", out)
    if ws.is_dir() and (out.resolve() == ws.resolve() or ws.resolve() in out.resolve().parents):
        raise IdnError(f"output folder is inside the input {ws}; choose an -o outside it", out)
    if out.exists() and not out.is_dir():
        raise IdnError("output exists and is not a folder", out)
    fresh = {"tool": "idnrefine", "version": __version__, **identity, "views": {}}
    if overwrite:
        return fresh
    if not is_workspace_like(out):
        raise IdnError(
            "not empty and not an idnrefine output workspace (no manifest.json); choose another -o, "
            "or --overwrite to write into it anyway",
            out,
        )
    old = WorkspaceLayout(out).read_manifest()
    if old is None:
        return fresh
    diff = _differences({"input": old.get("input"), "options": old.get("options")}, identity)
    if diff:
        raise IdnError(
            f"holds the output of another input or other options ({', '.join(diff[:4])}"
            f"{', ...' if len(diff) > 4 else ''} differ); use --overwrite to replace it, or another -o",
            out,
        )
    return {**fresh, "views": dict(old.get("views") or {})}


# ---------------------------------------------------------------------------------------- run


def _mean(rows: Sequence[dict], key: str) -> float | None:
    vals = [r[key] for r in rows if isinstance(r.get(key), (int, float)) and math.isfinite(r[key])]
    return float(np.mean(vals)) if vals else None


def run_views(
    src: RunInput,
    out: str | Path,
    options: RunOptions | None = None,
    mvs: MvsOptions | None = None,
    *,
    progress: Progress | None = None,
    predictor: Any = None,
) -> dict:
    """Refine the target views of ``src`` into the output workspace ``out`` (module doc).

    Everything is checked before anything is written: the options, the input (every view's maps,
    a view that cannot be used is named), and the output (a workspace of another input or other
    options is refused, a second concurrent run too). A resumed run redoes views whose inputs
    changed since they were written.

    Args:
        src: the input (:class:`RunInput`).
        out: the output workspace (created; a valid COLMAP dense workspace plus previews).
        options: :class:`~idnrefine.options.RunOptions`.
        mvs: :class:`~idnrefine.options.MvsOptions` (``mvs`` runs only).
        progress: ``progress(stage, done, total)``; stages ``read``, ``select``, ``predict``
            (``mvs``), ``refine`` and ``view`` (done = views finished).
        predictor: ``mvs`` only: a ready predictor object (serial prediction), instead of the one
            ``mvs`` names.
    Returns:
        the summary also written to ``OUT/summary.json`` (docs/formats.md).
    """
    from idnrefine.io.workspace import OutputWorkspace
    from idnrefine.tensors import resolve_device

    t0 = time.perf_counter()
    o = (options or RunOptions()).check()
    is_mvs = src.command == "mvs"
    m = (mvs or MvsOptions()).check() if is_mvs else None
    ws, out = Path(src.path), Path(out)
    if not ws.exists():
        raise IdnError("input not found", ws)
    dev = resolve_device(o.device)
    say = progress or _noop

    say("read", 0, 1)
    scene = read_input(src)
    say("read", 1, 1)
    if is_mvs and len(scene.views) < 2:
        raise IdnError("multi-view stereo needs at least two posed images", ws)
    targets = [v.name for v in select_targets(scene, o.images, o.every)]
    predictor_obj = predictor
    resolved = None  # the predictor mvs runs, by name (its identity below, and the summary's)
    if is_mvs:
        from idnrefine.mvs.predictor import load_predictor, predictor_name

        assert m is not None
        if predictor is None:
            predictor_obj = load_predictor(m, device=dev)  # a bad checkpoint fails before anything is written
        resolved = getattr(predictor_obj, "name", None) or predictor_name(m)
    network = scene.meta.get("layout") in ("mvsnet", "openmvs")
    consistency = o.consistency or (
        MVS_CONSISTENCY if is_mvs else NETWORK_CONSISTENCY if network else COLMAP_CONSISTENCY
    )
    if o.depth_from == "sensor":  # an active sensor's depth does not depend on the image's texture
        consistency = dataclasses.replace(consistency, texture_sigma=0.0)

    # a view without any usable depth cannot be refined: named, skipped; a run refining nothing fails
    unusable: dict[str, str] = {}
    if not is_mvs:
        for n in targets:
            d = scene.view(n).depth
            if d is None or not np.any(np.isfinite(d) & (d > 0)):
                why = scene.view(n).meta.get("fallback")
                unusable[n] = f"{why}, and no SfM point projects into it" if why else "no valid depth and no SfM point"
        if unusable and len(unusable) == len(targets):
            first = next(iter(unusable))
            raise IdnError(
                f"no view has usable depth ({first}: {unusable[first]}"
                f"{f'; and {len(unusable) - 1} more' if len(unusable) > 1 else ''})",
                ws,
            )
        targets = [n for n in targets if n not in unusable]

    identity = _identity(src, o, m, consistency, resolved)
    manifest = check_output(out, ws, identity, o.overwrite)
    fingerprints = {n: view_fingerprint(scene.view(n), src) for n in targets}
    ow = OutputWorkspace(out, overwrite=o.overwrite)
    with ow.lock():
        summary = _run_locked(
            src,
            ow,
            scene,
            targets,
            fingerprints,
            manifest,
            o,
            m,
            consistency,
            dev,
            say,
            predictor,
            predictor_obj,
            progress,
        )
        if o.input_layout:
            summary["input_layout"] = write_input_layout(scene, ow.root, targets)
        if summary["sparse_points"] == 0 and (summary["refined"] or summary["already_done"]):
            # neither SfM points nor input depth (a posed folder for mvs), and COLMAP's stereo_fusion
            # picks each image's neighbours by the points they share: make them from the refined maps
            # (on every run: writing sparse/ at the start replaced the last run's)
            summary["sparse_points"] = ow.add_points_from_maps()
    summary["unusable"] = unusable
    summary["seconds"] = round(time.perf_counter() - t0, 3)
    ow.write_summary(summary)
    return summary


def _predict_jobs(
    jobs: Sequence[PredictJob],
    stage: str,
    o: RunOptions,
    say: Progress,
    scene: Scene,
    predictor: Any,
    predictor_obj: Any,
) -> list[float]:
    """Run ``mvs`` prediction (or geometric-pass) jobs, in workers or here; their seconds."""
    key = "seconds_geometric" if stage == "geometric" else "seconds_predict"
    seconds: list[float] = []
    say(stage, 0, len(jobs))
    if jobs and predictor is None and (o.workers > 1 or o.scheduler is not None):  # each worker loads its own
        done: list[str] = []

        def finished(name: str, stats: dict) -> None:
            done.append(name)
            seconds.append(stats[key])
            say(stage, len(done), len(jobs))

        _run_jobs(jobs, o, finished)
    else:
        for i, j in enumerate(jobs):
            say(stage, i, len(jobs))
            seconds.append(predict_job(j, scene, predictor_obj)[key])
    say(stage, len(jobs), len(jobs))
    return seconds


def _cached_after(
    have: dict[str, dict[str, np.ndarray] | None], redone: Sequence[str], ow: Any, kind: str
) -> dict[str, dict[str, np.ndarray]]:
    """The predictions of ``kind`` once ``redone`` were computed: those read back, the rest as
    read before (each file is read once)."""
    new = set(redone)
    got = {n: ow.load_prediction(n, kind) if n in new else p for n, p in have.items()}
    return {n: p for n, p in got.items() if p is not None}


def _run_locked(
    src: RunInput,
    ow: Any,
    scene: Scene,
    targets: list[str],
    fingerprints: dict[str, str],
    manifest: dict,
    o: RunOptions,
    m: MvsOptions | None,
    consistency: ConsistencyOptions,
    dev: Any,
    say: Progress,
    predictor: Any,
    predictor_obj: Any,
    progress: Progress | None,
) -> dict:
    """:func:`run_views` once the workspace is checked and locked."""
    is_mvs = m is not None
    out = ow.root
    done_before = manifest["views"]
    # done: all files present and written from the same input; changed inputs are redone
    changed = [n for n in targets if ow.is_done(n) and done_before.get(n) != fingerprints[n]]
    todo = [n for n in targets if o.overwrite or not ow.is_done(n) or n in changed]
    skipped = [n for n in targets if n not in set(todo)]
    ow.overwrite = o.overwrite or bool(changed)
    per_view_extra: dict[str, dict] = {}
    predictions: dict[str, dict[str, np.ndarray]] = {}
    geometric: dict[str, dict[str, np.ndarray]] = {}
    seconds_predict: list[float] = []
    seconds_geometric: list[float] = []
    geometric_on = False
    ow.write_manifest(manifest)

    say("select", 0, 1)
    if is_mvs:
        assert m is not None
        from idnrefine.mvs.stage import plan_views

        work = dataclasses.replace(scene, views=[downscale_view(v, o.max_image_size) for v in scene.views])
        by_name = {v.name: v for v in work.views}
        plan = plan_views(
            work,
            [by_name[n] for n in todo],
            matching_views=m.matching_views,
            consistency_views=o.num_source_views,
            depth_range=m.depth_range,
            plan_from=m.plan_from,
            progress=progress,
        )
        sources = plan.consistency
        for n in todo:
            per_view_extra[n] = {
                "matching_views": plan.sources[n],
                "consistency_views": plan.consistency[n],
                **plan.ranges[n],
            }
    else:
        from idnrefine.confidence.views import select_source_views

        sources = select_source_views(
            scene, num=o.num_source_views, min_angle_deg=consistency.min_angle_deg, names=todo
        )
        # the input's own pairing where it has one (MVSNet's pair.txt, OpenMVS's neighbour views)
        for n, given in (input_pairs(scene) or {}).items():
            if n in sources and given:
                sources[n] = list(given)[: o.num_source_views]
    say("select", 1, 1)

    predictor_name = None
    if is_mvs:
        assert m is not None
        from idnrefine.mvs.stage import supports_geometric

        def cached(kind: str) -> dict[str, dict[str, np.ndarray] | None]:
            return {n: None if o.overwrite else ow.load_prediction(n, kind) for n in plan.sources}

        def ranged(n: str) -> tuple[float, float]:
            lo, hi = plan.ranges[n]["range"]
            return (float(lo), float(hi))

        have = cached("initial")
        need = [n for n, got in have.items() if got is None]
        pjobs = [PredictJob(src, str(out), n, tuple(plan.sources[n]), ranged(n), o, m) for n in need]
        seconds_predict += _predict_jobs(pjobs, "predict", o, say, scene, predictor, predictor_obj)
        predictions.update(_cached_after(have, need, ow, "initial"))
        predictor_name = manifest["options"]["mvs"]["resolved"]  # run_views resolved it for the identity
        geometric_on = m.geometric and supports_geometric(predictor_name)
        if geometric_on:
            # every predicted view gets the pass (a target is checked against its neighbours'
            # passes); one whose own or a source's prediction is new in this run is redone
            fresh = set(need)
            have = cached("geometric")
            redo = [n for n, srcs in plan.sources.items() if have[n] is None or n in fresh or fresh & set(srcs)]
            gjobs = [PredictJob(src, str(out), n, tuple(plan.sources[n]), ranged(n), o, m, True) for n in redo]
            seconds_geometric += _predict_jobs(gjobs, "geometric", o, say, scene, predictor, predictor_obj)
            geometric.update(_cached_after(have, redo, ow, "geometric"))

    # the PNG scale: the workspace's own on resume, else from this run's (plausible) input depths
    depth_scale = None if o.overwrite else ow.read_depth_scale()
    if depth_scale is None:
        depth_scale = png_depth_scale(
            [
                predictions[n]["depth"] if is_mvs else scene.view(n).depth
                for n in targets
                if not is_mvs or n in predictions
            ]
        )
    ow.depth_scale = depth_scale
    points = ow.init_from_scene(
        scene if not is_mvs else dataclasses.replace(scene, views=[scene.view(n) for n in targets])
    )

    previous = None if o.overwrite else ow.read_summary()
    per_view: dict[str, dict] = dict((previous or {}).get("per_view") or {})
    refined: list[str] = []
    n_targets = len(targets)
    jobs = [
        ViewJob(src, str(out), n, tuple(sources.get(n, [])), depth_scale, o, consistency, geometric_on) for n in todo
    ]
    say("view", len(skipped), n_targets)

    def finished(name: str, stats: dict) -> None:
        per_view[name] = {**per_view_extra.get(name, {}), **stats}
        refined.append(name)
        # after its files: a view counts as done from this input only once they are all written
        manifest["views"][name] = fingerprints[name]
        ow.write_manifest(manifest)
        say("view", len(skipped) + len(refined), n_targets)

    if o.scheduler is None and o.workers == 1:
        from concurrent.futures import Future, ThreadPoolExecutor

        # one view is written in the background while the next is refined; at most one write is in
        # flight (memory stays bounded) and a view counts as finished once its files are written
        def settle(pending: tuple[Future, str, dict] | None) -> None:
            if pending is not None:
                future, name, stats = pending
                future.result()
                finished(name, stats)

        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="idnrefine-write") as writer:
            pending = None
            try:
                for job in jobs:
                    say("refine", len(skipped) + len(refined), n_targets)
                    stats, write = compute_view(job, scene, predictions if is_mvs else None, geometric)
                    settle(pending)
                    pending = (writer.submit(write), job.name, stats)
                settle(pending)
                pending = None
            except BaseException:
                # interrupted (Ctrl-C, SIGTERM) or failed: the write in flight still completes (it
                # is atomic); record its view so that a rerun skips it instead of redoing it
                if pending is not None:
                    try:
                        settle(pending)
                    except Exception:  # the original error wins
                        pass
                raise
    elif jobs:
        _run_jobs(jobs, o, finished)
        refined.sort(key=targets.index)

    rows = list(per_view.values())
    fallback = {n: r for n, r in (scene.meta.get("fallback") or {}).items() if n in set(targets)}
    advice = []
    if not is_mvs and scene.meta.get("input") == "sparse" and scene.meta.get("layout") in (None, "colmap"):
        # densifying SfM points fills from 0.1-1 % of the pixels; matching the images does better
        # (docs/pipeline.md, "Sparse-only workspaces", has the measurement)
        why = (
            "was densified from its SfM points (--input sparse)"
            if src.input == "sparse"
            else "has no dense maps, only SfM points"
        )
        advice.append(
            f"{src.path} {why}: `idnrefine mvs {src.path} -o OUT` matches its images instead, which "
            'measured better on such input (docs/pipeline.md, "Sparse-only workspaces")'
        )
    return {
        "command": src.command,
        "version": __version__,
        "input": {
            "path": str(src.path),
            "kind": "mvs" if is_mvs else scene.meta.get("input"),
            "map_type": scene.meta.get("map_type"),
            "layout": scene.meta.get("layout"),
        },
        "output": str(out),
        "device": str(dev),
        "predictor": predictor_name,
        "options": {"run": as_dict(o), "mvs": None if m is None else as_dict(m), "consistency": as_dict(consistency)},
        "png_depth_scale": depth_scale,
        "views": len(per_view),
        "targets": targets,
        "refined": refined,
        "already_done": skipped,
        "redone_changed": changed,
        "fallback": fallback,
        "implausible": {n: c for n, c in (scene.meta.get("implausible") or {}).items() if n in set(targets)},
        "coverage_before": _mean(rows, "coverage_before"),
        "coverage_after": _mean(rows, "coverage_after"),
        "mean_confidence": _mean(rows, "mean_confidence"),
        "rejected": _mean(rows, "rejected"),
        "seconds_per_view": _mean([per_view[n] for n in refined], "seconds"),
        "seconds_predict_per_view": float(np.mean(seconds_predict)) if seconds_predict else None,
        "seconds_geometric_per_view": float(np.mean(seconds_geometric)) if seconds_geometric else None,
        "geometric": geometric_on,
        "sparse_points": points,
        "per_view": per_view,
        "advice": advice,
    }


def write_input_layout(scene: Scene, out: Path, targets: Sequence[str]) -> str | None:
    """The refined maps of ``targets`` also in the input's own layout, for the user's own fusion.

    MVSNet-family input -> ``OUT/mvsnet/`` (``images/``, ``cams/``, ``pair.txt``, ``depth_est/``,
    ``confidence/``: CasMVSNet's / PatchmatchNet's fusion read it unchanged); OpenMVS input ->
    ``OUT/openmvs/depthNNNN.dmap`` (in the format each input file had). Returns the folder, or None
    for a layout without a writer of its own (COLMAP: the workspace itself is that layout).
    """
    from idnrefine.io.workspace import read_output_workspace

    layout = scene.meta.get("layout")
    if layout not in ("mvsnet", "openmvs") or not targets:
        return None
    refined = {v.name: v for v in read_output_workspace(out, images=list(targets)).views}
    views = [scene.view(n) for n in targets]
    if layout == "mvsnet":
        from idnrefine.io.mvsnet import write_mvsnet

        root = out / "mvsnet"
        write_mvsnet(
            views,
            root,
            depth={n: d for n in targets if (d := refined[n].depth) is not None},
            confidence={n: c for n in targets if (c := refined[n].confidence) is not None},
            pairs=scene.meta.get("pairs"),
        )
        return str(root)
    from idnrefine.io.openmvs import write_dmap

    root = out / "openmvs"
    for v in views:
        r = refined[v.name]
        write_dmap(root / v.meta["dmap"], v, r.depth, r.normal, r.confidence)
    return str(root)


def run_refine(
    input: str | Path,
    out: str | Path,
    options: RunOptions | None = None,
    *,
    layout: str = "auto",
    colmap_input: str = "auto",
    progress: Progress | None = None,
) -> dict:
    """``idnrefine refine``: refine whatever depth the input holds (its layout detected).

    Args:
        input: a COLMAP workspace, an MVSNet-family output folder (``cams/``, ``depth_est/``,
            ``confidence/``, ``pair.txt``) or a folder of OpenMVS ``.dmap`` files.
        out: output workspace (a COLMAP dense workspace; ``RunOptions.input_layout`` adds the
            input's own layout).
        options: :class:`~idnrefine.options.RunOptions`.
        layout: ``auto`` (detect), ``colmap``, ``mvsnet`` or ``openmvs``.
        colmap_input: for a COLMAP workspace: ``auto``, ``dense`` or ``sparse`` (``--input``).
        progress: ``progress(stage, done, total)``.
    Returns:
        the summary (:func:`run_views`).
    """
    from idnrefine.options import REFINE_LAYOUTS

    if layout not in REFINE_LAYOUTS:
        raise IdnError(f"--layout must be one of {', '.join(REFINE_LAYOUTS)}, got {layout!r}")
    return run_views(RunInput("refine", str(input), input=colmap_input, layout=layout), out, options, progress=progress)


def run_colmap(
    workspace: str | Path,
    out: str | Path,
    options: RunOptions | None = None,
    *,
    input: str = "auto",
    progress: Progress | None = None,
) -> dict:
    """``idnrefine colmap``: refine the depth and normal maps of a COLMAP workspace.

    Args:
        workspace: COLMAP workspace (``images/`` + ``sparse/``, optionally ``stereo/``).
        out: output workspace.
        options: :class:`~idnrefine.options.RunOptions`.
        input: ``dense`` (COLMAP's maps), ``sparse`` (the SfM points) or ``auto`` (dense where every
            image has a map; ``idnrefine.io.colmap.read_colmap``).
        progress: ``progress(stage, done, total)``.
    Returns:
        the summary (:func:`run_views`).
    """
    from idnrefine.options import COLMAP_INPUTS

    if input not in COLMAP_INPUTS:
        raise IdnError(f"--input must be one of {', '.join(COLMAP_INPUTS)}, got {input!r}")
    return run_views(RunInput("colmap", str(workspace), input=input), out, options, progress=progress)


def run_mvs(
    input: str | Path,
    out: str | Path,
    options: RunOptions | None = None,
    mvs: MvsOptions | None = None,
    *,
    progress: Progress | None = None,
    predictor: Any = None,
) -> dict:
    """``idnrefine mvs``: dense depth, normals and confidence from posed images, refined by the solver.

    Args:
        input: posed-image folder (any layout of :func:`idnrefine.io.posed.read_posed`) or a COLMAP
            workspace / sparse model.
        out: output workspace.
        options: :class:`~idnrefine.options.RunOptions`.
        mvs: :class:`~idnrefine.options.MvsOptions` (predictor, matching views, depth range, layout).
        progress: ``progress(stage, done, total)``.
        predictor: a ready predictor object instead of the one ``mvs`` names.
    Returns:
        the summary (:func:`run_views`).
    """
    m = mvs or MvsOptions()
    src = RunInput("mvs", str(input), layout=m.layout, frames=m.frames)
    return run_views(src, out, options, m, progress=progress, predictor=predictor)
