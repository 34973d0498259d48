"""Typed options: one frozen dataclass per stage, each option with one documented default.

Modelled on COLMAP's ``PatchMatchOptions`` / ``StereoFusionOptions``: the library takes these
objects whole, the CLI builds them from its flags (``idnrefine.cli``), and nothing else states a
default again. Every class is frozen and picklable (it travels to worker processes inside a job)
and has a ``check()`` that raises :class:`~idnrefine.errors.IdnError` naming the option as its
command-line flag, and returns the object so that ``opts = Opts(...).check()`` reads well.

Which stage reads which class:

* :class:`SolverOptions` -> ``idnrefine.solver`` (``solve``, ``solve_tiled``);
* :class:`ConsistencyOptions` -> ``idnrefine.refine`` (hybrid confidence before the solver);
* :class:`RunOptions` -> ``idnrefine.pipeline`` (the per-view runner of ``colmap`` and ``mvs``);
* :class:`MvsOptions` -> ``idnrefine.pipeline``'s predictor stage (``idnrefine.mvs``);
* :class:`FusionOptions` -> ``idnrefine.fusion`` (``idnrefine fuse``);
* :class:`TrainOptions` -> ``idnrefine.mvs.train``.

The plane sweep's own parameters are ``idnrefine.mvs.planesweep.PlaneSweepConfig`` and the
network's sizes ``idnrefine.mvs.network.NetworkConfig`` (measured there, beside their code).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, TypeVar

from idnrefine.errors import IdnError

T = TypeVar("T")

DEVICES = ("auto", "cpu", "cuda")
MAP_FORMATS = ("png", "exr", "npy", "pfm")
SOLVER_BACKENDS = ("auto", "torch", "numba", "triton")
CONSISTENCY_RULES = ("kth", "mean", "any")
COLMAP_INPUTS = ("auto", "dense", "sparse")
#: where the input depth comes from: a matcher (stereo, MVS, a network) or an active sensor
DEPTH_SOURCES = ("matcher", "sensor")
LAYOUTS = ("auto", "colmap", "idn", "deepvideomvs", "scannet", "tum")
#: what ``idnrefine refine`` reads: COLMAP workspaces, MVSNet-family outputs, OpenMVS depth maps
REFINE_LAYOUTS = ("auto", "colmap", "mvsnet", "openmvs")
PREDICTORS = ("auto", "planesweep", "patchmatch", "network")
#: what ``idnrefine mvs`` plans each view's depth range and matching views from (MvsOptions.plan_from)
PLAN_SOURCES = ("poses", "points")
FUSION_MAPS = ("refined", "raw")


def flag(name: str) -> str:
    """The command-line spelling of an option: ``max_image_size`` -> ``--max-image-size``."""
    return "--" + name.replace("_", "-")


def _bad(name: str, problem: str) -> IdnError:
    return IdnError(f"{flag(name)} {problem}")


def _at_least(name: str, value: float | None, low: float, *, integer: bool = True) -> None:
    if value is None:
        return
    if integer and (isinstance(value, bool) or not isinstance(value, int)):
        raise _bad(name, f"must be an integer, got {value!r}")
    if not isinstance(value, (int, float)) or not math.isfinite(value) or value < low:
        raise _bad(name, f"must be at least {low:g}, got {value!r}")


def _within(name: str, value: float, low: float, high: float) -> None:
    if not isinstance(value, (int, float)) or not math.isfinite(value) or not low <= value <= high:
        raise _bad(name, f"must lie in [{low:g}, {high:g}], got {value!r}")


def _one_of(name: str, value: Any, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise _bad(name, f"must be one of {', '.join(choices)}, got {value!r}")


def with_overrides(options: T | None, cls: type[T], overrides: dict[str, Any]) -> T:
    """``options`` (default ``cls()``) with keyword ``overrides`` applied; unknown names are a TypeError.

    Lets the library keep keyword calls (``solve(..., iterations=5)``) without restating defaults.
    """
    base = options if options is not None else cls()
    if not overrides:
        return base
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise TypeError(f"unknown {cls.__name__} option(s): {', '.join(unknown)}")
    return dataclasses.replace(base, **overrides)  # type: ignore[type-var]


def as_dict(options: Any) -> dict[str, Any]:
    """JSON-ready dict of an options object (tuples become lists)."""
    return dataclasses.asdict(options)


# --------------------------------------------------------------------------------------- solver


@dataclass(frozen=True)
class SolverOptions:
    """The depth-normal solver (``docs/solver.md``; the module doc of ``idnrefine.solver.solve``).

    Attributes:
        iterations: D-step/N-step pairs per pyramid level.
        offsets: checkerboard offsets in pixels (each up, down, left, right).
        alpha: weight of the data terms against the neighbours' planes.
        sigma_spatial: spatial scale of the affinity ``exp(-|dx|/sigma_s - min(|dI|^2/sigma_c, 20))``.
        sigma_color: colour scale of the affinity (RGB 0-255).
        levels: pyramid levels; None: halve until the trusted data is dense enough (``reach``);
            1 is the paper's single-scale solver.
        anchor: what the data term pulls towards: ``current`` (the reference code) or ``initial``
            (the paper's energy: the level's input with its input confidence).
        decay: factor on propagated confidence per step (filled confidence falls with the hops).
        prior_weight: confidence factor of the coarser level's solution used as prior.
        reach: holes must lie within ``reach`` x the largest offset of data at the coarsest level.
        backend: ``auto`` (fused kernels when no gradient is needed), ``torch``, ``numba``, ``triton``.
        propagation: how a neighbour's plane enters the D-step: ``plane`` (the paper: ``d_{j→i}``
            weighted by ``c_d,j c_n,j w_ij``) or ``blend`` (weighted by ``c_d,j w_ij``, its slope
            scaled by ``min(1, c_n,j / full_slope_confidence)``: an unsure normal lends its depth
            flat; docs/solver.md).
        full_slope_confidence: with ``blend``, the normal confidence from which a neighbour lends
            its plane's whole slope.
        mean: what the D-step's weighted mean averages: ``depth`` (the paper) or ``inverse``
            depth (a weighted harmonic mean: inverse depth is affine in the image along a plane;
            docs/solver.md).
        fine_iterations: iterations of the finest level of a pyramid (it starts from the coarser
            level's solution); None: ``iterations``. A one-level solve ignores it.
    """

    iterations: int = 10
    offsets: tuple[int, ...] = (1, 3, 5, 10)
    alpha: float = 1.0
    sigma_spatial: float = 5.0
    sigma_color: float = 50.0
    levels: int | None = None
    anchor: str = "current"
    decay: float = 0.9
    prior_weight: float = 0.5
    reach: int = 1
    backend: str = "auto"
    propagation: str = "plane"
    full_slope_confidence: float = 1.0
    mean: str = "depth"
    fine_iterations: int | None = None

    def check(self) -> SolverOptions:
        _at_least("iterations", self.iterations, 1)
        if not self.offsets or any(isinstance(o, bool) or not isinstance(o, int) or o < 1 for o in self.offsets):
            raise _bad("offsets", f"must be positive integers, got {self.offsets!r}")
        _at_least("alpha", self.alpha, 0.0, integer=False)
        _at_least("sigma_spatial", self.sigma_spatial, 1e-6, integer=False)
        _at_least("sigma_color", self.sigma_color, 1e-6, integer=False)
        _at_least("levels", self.levels, 1)
        _one_of("anchor", self.anchor, ("current", "initial"))
        _within("decay", self.decay, 0.0, 1.0)
        _within("prior_weight", self.prior_weight, 0.0, 1.0)
        _at_least("reach", self.reach, 0)
        _one_of("backend", self.backend, SOLVER_BACKENDS)
        _one_of("propagation", self.propagation, ("plane", "blend"))
        _within("full_slope_confidence", self.full_slope_confidence, 1e-6, 1.0)
        _one_of("mean", self.mean, ("depth", "inverse"))
        _at_least("fine_iterations", self.fine_iterations, 1)
        return self


#: the solver settings of the per-view runner, measured on the demo scene (``tests/test_cli_demo.py``):
#: ``anchor="initial"`` (the paper's energy): the "current" anchor lets noisy normals drag grazing
#: surfaces away step by step (Abs Rel on well-measured pixels 0.0032 -> 0.0083; "initial": 0.0024).
#: (``reach=1``, one more pyramid level for big holes, was measured here first and is now the
#: solver's own default: with 2 the 40 px hole on the demo's white wall filled with wrong planes.)
#: ``propagation="blend"`` was chosen on real data (benchmarks/realdata.py, tuning split, Abs Rel
#: plane -> blend: SGBM filtered 0.129 -> 0.117, speckled 0.156 -> 0.137, SfM points 0.111 -> 0.103,
#: network-style 0.145 -> 0.129; ``full_slope_confidence`` 0.5: 0.122 / 0.142 / 0.102 / 0.131, 0.25
#: worse again). It costs the synthetic demo, whose plane-fit normals are right but not fully
#: trusted: Abs Rel 0.0020 -> 0.0043 (0.5: 0.0029), still half the input's 0.0083.
#: ``mean="inverse"`` (the D-step averages inverse depth, the plane's own mean) likewise, tuning split,
#: Abs Rel depth -> inverse: SGBM filtered 0.117 -> 0.115, speckled 0.137 -> 0.136, SfM points
#: 0.103 -> 0.098, mvs 0.196 -> 0.186, network-style 0.129 -> 0.126; the demo unchanged (0.0043).
#: ``fine_iterations=3``: a pyramid's finest level starts from the coarser solution and barely moves
#: (benchmarks/realdata.py, tuning split, cases a, b, d: Abs Rel and delta1 the same to 3 decimals
#: for 1, 2, 3, 5 and 10 iterations there; median normal error 40.1 / 41.6 / 43.0 degrees with 10,
#: 40.4 / 41.7 / 43.2 with 3, 40.7 / 41.9 / 43.7 with 1), and it was 0.15 s of a 640x480 view's
#: 0.34 s solve (benchmarks/README.md, "The finest level's iterations").
RUN_SOLVER = SolverOptions(anchor="initial", propagation="blend", mean="inverse", fine_iterations=3)


# ---------------------------------------------------------------------------------- consistency


@dataclass(frozen=True)
class ConsistencyOptions:
    """The hybrid confidence fed to the solver: the input's own confidence times the geometric check.

    The two presets, :data:`COLMAP_CONSISTENCY` (the default) and :data:`MVS_CONSISTENCY`, carry
    the measured reasons for their values.

    Attributes:
        tau: relative depth tolerance of the multi-view check.
        rule: how the sources' votes combine: ``kth`` (the ``k``-th best agreement), ``mean``, ``any``.
        k: see ``rule``.
        unobserved: geometric factor of a pixel that no source view can judge (0: no evidence is
            no trust; :data:`COLMAP_CONSISTENCY` has the measurement).
        min_confidence: hybrid depth confidence below this becomes 0 and the pixel's depth is
            dropped (the solver fills it from confident neighbours); 0 keeps everything.
        judge_normals: also check normal directions against the sources' normals; False judges
            by depth only and gives the normals the depth confidence.
        min_angle_deg: smallest triangulation angle for a source view to be selected.
        adaptive_tau: widen ``tau`` per view to the views' own disagreement (a multiple of their
            median relative disagreement, at most 10 %; ``confidence.geometric.estimate_tau``).
        spread_tau: the output confidence is the solver's times ``exp(-σ / spread_tau)``, ``σ`` the
            spread of the refined log depth over a window (``confidence.spread``); 0: the solver's
            alone. The depth is not changed.
        spread_window: that window's side as a fraction of the long image side.
        texture_sigma: the input's confidence is multiplied by the image's local texture,
            ``v / (v + texture_sigma^2)`` with ``v`` the grey variance over the window below
            (``confidence.texture``): depth matched on a texture-less patch is a guess. Dense
            maps only (sparse SfM points keep theirs). 0: off.
        texture_window: that window's side in pixels (odd).
        normal_window: the output normals are averaged, weighted by the output confidence and
            guided by the grey image, over a box of this fraction of the long image side, and
            each pixel keeps its own normal in proportion to the solver's normal confidence
            (``confidence.normal_filter``); 0: the solver's normals as they are.
        normal_eps: that guided filter's regulariser (grey levels in [0, 1]).
        points_tau: dense input with SfM points (a COLMAP workspace's sparse model): its pixels
            more than this relative depth off the points densified by the solver are dropped, and
            the points join the input where it has no depth or trusts its own less
            (``confidence.points``); 0: the points are not used.
    """

    tau: float = 0.02
    rule: str = "kth"
    k: int = 2
    unobserved: float = 0.0
    min_confidence: float = 0.0
    judge_normals: bool = True
    min_angle_deg: float = 1.0
    adaptive_tau: bool = False
    spread_tau: float = 0.05
    spread_window: float = 0.04
    texture_sigma: float = 4.0
    texture_window: int = 7
    normal_window: float = 0.027
    normal_eps: float = 1e-2
    points_tau: float = 0.3

    def check(self) -> ConsistencyOptions:
        _at_least("tau", self.tau, 1e-9, integer=False)
        _one_of("rule", self.rule, CONSISTENCY_RULES)
        _at_least("k", self.k, 1)
        _within("unobserved", self.unobserved, 0.0, 1.0)
        _within("min_confidence", self.min_confidence, 0.0, 1.0)
        _within("min_angle_deg", self.min_angle_deg, 0.0, 90.0)
        _at_least("spread_tau", self.spread_tau, 0.0, integer=False)
        _within("spread_window", self.spread_window, 1e-3, 1.0)
        _at_least("texture_sigma", self.texture_sigma, 0.0, integer=False)
        _at_least("texture_window", self.texture_window, 1)
        if self.texture_window % 2 == 0:
            raise _bad("texture_window", f"must be odd, got {self.texture_window!r}")
        _within("normal_window", self.normal_window, 0.0, 1.0)
        _at_least("normal_eps", self.normal_eps, 1e-9, integer=False)
        _at_least("points_tau", self.points_tau, 0.0, integer=False)
        return self


#: COLMAP (and network) input: 2 % tolerance, the second-best source must agree, and a pixel that no
#: source can judge gets confidence 0 (``unobserved=0``): evidence is agreement, not the absence of
#: contradiction. A wrong far depth projects where no source has depth, so "nobody contradicts it"
#: kept exactly the outliers. Chosen on hololens-000's tuning split (benchmarks/realdata.py,
#: idnrefine Abs Rel / delta1, unobserved 1 -> 0): SGBM filtered 0.236 / 0.714 -> 0.129 / 0.834
#: (own pixels 0.103 -> 0.084, filled 0.458 -> 0.234), SGBM speckled 0.225 / 0.722 -> 0.156 / 0.801;
#: check split, SGBM filtered 1.126 / 0.451 -> 0.569 / 0.495. The demo scene's filtered maps lose a
#: little (Abs Rel 0.0018 -> 0.0020). Sparse input skips the geometric term: unaffected.
#: ``adaptive_tau`` was tried on the same frames and did not pay (0.236 -> 0.226 alone, 0.129 ->
#: 0.142 with ``unobserved=0``).
COLMAP_CONSISTENCY = ConsistencyOptions()

#: MVS predictions (``idnrefine mvs``), chosen on hololens-000's tuning frames (docs/mvs.md):
#:
#: * ``tau=0.05``: plane-sweep depth on real video is good to a few percent (median 3-4 %), so 2 %
#:   would distrust correct depth.
#: * ``k=1``: a pixel passes if one consistency view agrees.
#: * ``unobserved=0``: the consistency views are the target's own source views, chosen to overlap
#:   it, so "nobody sees this point" is evidence against it: such pixels (3-7 %) had a mean Abs Rel
#:   of 1.3-1.8 and were trusted at 1.0; with 0 the solver's Abs Rel falls 0.121 -> 0.081.
#: * ``min_confidence=0.4``: plane-sweep outliers on texture-less surfaces are often consistent
#:   across neighbours (they drift alike), so a soft low confidence lets them spread: keeping
#:   rejected pixels at 0.01 instead of 0 gives Abs Rel 0.25 after the solver, against 0.08. The cut
#:   is flat between 0.3 and 0.5 (0.2: 0.083, 0.3: 0.081, 0.4: 0.080, 0.5: 0.082).
#: * ``judge_normals=False``: the neighbours' normals are fitted and noisy.
MVS_CONSISTENCY = ConsistencyOptions(tau=0.05, k=1, min_confidence=0.4, judge_normals=False)

#: network (MVSNet-family) and OpenMVS depth: the input confidence is the network's probability
#: (or OpenMVS's normalised confidence) times this geometric check: judged as our own MVS prediction
#: is (:data:`MVS_CONSISTENCY`'s tau, k and cut; network input has no normals, so judge_normals is
#: moot). Chosen on hololens-000's tuning split, case (f) of ``benchmarks/realdata.py`` (the plane
#: sweep's depth and confidence in the MVSNet layout at 1/4 resolution, 3 ``pair.txt`` sources;
#: ``benchmarks/tune_network.py``), idnrefine Abs Rel / delta1 at 100 % completeness, after the mvs
#: stage planned from the poses (``MvsOptions.plan_from``, which changed this input):
#: tau 0.01 / cut 0.8 (the previous preset, chosen on the previous input, where it was a sharp
#: optimum) 0.091 / 0.894; tau 0.02 / 0.8 0.081; 0.05 / 0.8 0.073; 0.05 / 0.6 0.063; **0.05 / 0.4
#: 0.062 / 0.946**; 0.05 / 0.5 0.062; 0.1 / 0.5 0.061 / 0.949; 0.1 / 0.6 0.063; k 2 (0.05 / 0.8)
#: 0.083. The optimum is now broad (tau 0.05-0.1, cut 0.4-0.6 within 0.002), so the MVS values are
#: taken rather than the best cell. The field's filter at its standard ratio (probability > 0.8, 1 %,
#: >= 1 of 3 sources), nearest-filled: 0.074 / 0.930 on the same input.
NETWORK_CONSISTENCY = ConsistencyOptions(tau=0.05, k=1, min_confidence=0.4)


# ------------------------------------------------------------------------------------ the runner


@dataclass(frozen=True)
class RunOptions:
    """The per-view runner shared by ``idnrefine colmap`` and ``idnrefine mvs``.

    Attributes:
        device: ``auto`` (CUDA when torch sees one), ``cpu`` or ``cuda``.
        max_image_size: work at most this long side (None: the input's size); results are
            always written at the input's size (``idnrefine.resample``).
        images: only these target views (name, stem or index); None: every ``every``-th view.
        every: every N-th view is a target (when ``images`` is None).
        num_source_views: views each target's depth is checked against (the geometric
            consistency). For ``mvs`` they are the first of its matching views.
        formats: map copies in ``maps/`` besides the COLMAP ``.bin`` maps.
        overwrite: redo views already done (default: resume).
        workers: views computed in parallel by this many local processes.
        scheduler: a Dask distributed scheduler address (``tcp://HOST:PORT``) to run the views on.
        max_memory: solver bytes per worker on CPU; larger views are solved in tiles (None: whole).
        input_layout: ``refine`` only: also write the refined maps in the input's own layout
            (``OUT/mvsnet/`` for MVSNet-family input, ``OUT/openmvs/*.dmap`` for OpenMVS input).
        depth_from: ``matcher`` (stereo, MVS, a network: depth on texture-less patches is a guess
            and is trusted less, ``ConsistencyOptions.texture_sigma``) or ``sensor`` (RGB-D, LiDAR,
            time of flight: the image's texture says nothing of the depth; the texture factor is off).
        solver: the solver's options (:data:`RUN_SOLVER`).
        consistency: the hybrid confidence's options; None: the input's preset
            (:data:`COLMAP_CONSISTENCY`, or :data:`MVS_CONSISTENCY` for predictions).
    """

    device: str = "auto"
    max_image_size: int | None = None
    images: tuple[str, ...] | None = None
    every: int = 1
    num_source_views: int = 4
    formats: tuple[str, ...] = ("png",)
    overwrite: bool = False
    workers: int = 1
    scheduler: str | None = None
    max_memory: int | None = None
    input_layout: bool = False
    depth_from: str = "matcher"
    solver: SolverOptions = field(default_factory=lambda: RUN_SOLVER)
    consistency: ConsistencyOptions | None = None

    def check(self) -> RunOptions:
        _one_of("device", self.device, DEVICES)
        _at_least("max_image_size", self.max_image_size, 16)
        _at_least("every", self.every, 1)
        _at_least("num_source_views", self.num_source_views, 1)
        bad = [f for f in self.formats if f not in MAP_FORMATS]
        if bad:
            raise _bad("formats", f"has unknown format(s) {', '.join(bad)} (choose from {', '.join(MAP_FORMATS)})")
        _at_least("workers", self.workers, 1)
        _one_of("depth_from", self.depth_from, DEPTH_SOURCES)
        if self.scheduler is not None and not str(self.scheduler).strip():
            raise _bad("scheduler", "must be an address such as tcp://HOST:PORT")
        if self.max_memory is not None and self.max_memory < 64 * 2**20:
            raise _bad("max_memory", f"must be at least 64M bytes, got {self.max_memory}")
        self.solver.check()
        if self.consistency is not None:
            self.consistency.check()
        return self


@dataclass(frozen=True)
class MvsOptions:
    """The predictor stage of ``idnrefine mvs`` (initial depth, normal, confidence from the images).

    Attributes:
        predictor: ``auto`` (the shipped network if any, else PatchMatch), ``patchmatch``
            (:mod:`idnrefine.mvs.patchmatch`, CPU), ``planesweep`` (:mod:`idnrefine.mvs.planesweep`,
            torch: CPU or CUDA; half PatchMatch's time) or ``network`` (needs ``weights`` or a
            shipped checkpoint). PatchMatch is the default since it measured better after the
            solver on the tuning frames of both benchmarks (docs/mvs.md): a posed folder 0.058 /
            0.957 against 0.067 / 0.936 Abs Rel / delta1, a COLMAP workspace 0.060 / 0.954
            against 0.068 / 0.934; 5.2-6.4 s per 640x480 view (1.4-1.7x the sweep's time).
        weights: a network checkpoint (implies ``network``).
        matching_views: source images each target is matched against (the first
            ``RunOptions.num_source_views`` of them, 4, also check the target's depth). 5,
            chosen on the tuning frames (PatchMatch with its geometric pass and the
            coverage-aware choice of views, after the solver, Abs Rel / delta1; docs/mvs.md): a
            posed folder 0.051 / 0.965 with 4, **0.046 / 0.971 with 5**, 0.049 / 0.966 with 6;
            the COLMAP workspace (``benchmarks/realdata.py`` case (c)) 0.052 / 0.963 with 4,
            0.047 / 0.969 with 5. A 640x480 view's prediction and pass: 1.24x the time of 4
            (6.5 against 5.2 s on 2 cores). (Seventh session, before the pass: 3 views 0.058 /
            0.957, 4 views 0.054 / 0.957.)
        depth_range: ``(near, far)`` to sweep; None: per view, triangulated from the poses (or,
            with ``plan_from="points"``, from the sparse points first), else 2-100x the baseline
            (``idnrefine.mvs.depth_range``).
        plan_from: ``poses`` (default): every view's depth range is triangulated from SIFT matches
            with its nearest similar views under the known poses, and its matching views are
            chosen by frustum overlap and baseline, and for covering the view's frustum
            (``mvs.views.select_sources``), whatever the input;
            ``points``: a COLMAP model's sparse points give the range (2nd-98th percentile of the
            view's points) and pick the matching views by shared points with a triangulation
            angle, as COLMAP's ``patch_match_stereo`` does. Measured on hololens-000's tuning
            split as a COLMAP workspace with SfM points (``benchmarks/realdata.py`` case (c),
            ``idnrefine mvs`` after the solver, Abs Rel / delta1): ``points`` 0.178 / 0.885,
            ``poses`` 0.068 / 0.935. The SfM points of a view miss its near surfaces (range
            near end 1.39 m where triangulation gives 0.83 m: 0.469 -> 0.146 on that view), and
            the views sharing the most points at >= 1 degree are a video's farther frames, on
            one side (0.905 -> 0.085 on another view). Posed folders have no points: the same.
        geometric: PatchMatch's geometric pass (COLMAP's ``geom_consistency``; other predictors
            have none): once every planned view is predicted, each target is refined again with
            each source's cost plus the reprojection error through that source's prediction
            (``mvs.patchmatch.PatchMatchConfig.geom_*``), and the targets are checked against
            their neighbours' passes. On the 12 tuning frames of the posed folder (Abs Rel /
            delta1 after the solver): 0.054 / 0.958 without, 0.049 / 0.966 with; the pass costs
            ~0.4x a view's prediction (docs/mvs.md).
        layout: input layout (``auto`` detects it).
        frames: read only these frames of a posed folder (sources come only from these).
    """

    predictor: str = "auto"
    weights: str | None = None
    matching_views: int = 5
    geometric: bool = True
    depth_range: tuple[float, float] | None = None
    plan_from: str = "poses"
    layout: str = "auto"
    frames: tuple[str, ...] | None = None

    def check(self) -> MvsOptions:
        _one_of("predictor", self.predictor, PREDICTORS)
        _one_of("plan_from", self.plan_from, PLAN_SOURCES)
        if self.weights is not None and self.predictor in ("planesweep", "patchmatch"):
            raise _bad("weights", f"is for the network predictor, not --predictor {self.predictor}")
        _at_least("matching_views", self.matching_views, 1)
        if not isinstance(self.geometric, bool):
            raise _bad("geometric", f"must be true or false, got {self.geometric!r}")
        if self.depth_range is not None:
            lo, hi = self.depth_range
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
                raise _bad("depth_range", f"must satisfy 0 < MIN < MAX, got {lo:g} {hi:g}")
        _one_of("layout", self.layout, LAYOUTS)
        return self


# ---------------------------------------------------------------------------------------- fusion


@dataclass(frozen=True)
class FusionOptions:
    """TSDF fusion of an output workspace (``idnrefine fuse``; ``idnrefine.fusion.tsdf``).

    Attributes:
        voxel_size: voxel edge in scene units; None: ``voxel_pixels`` pixel footprints at the
            median depth (at least the scene's extent / 2048).
        trunc_voxels: truncation distance in voxels.
        max_depth: ignore depth beyond this; None: 1.05 x the 99th percentile of the depth.
        min_confidence: skip pixels whose confidence is below this.
        voxel_pixels: pixel footprints per voxel of the automatic voxel size.
        device: ``auto`` (CUDA where the open3d build has it), ``cpu`` or ``cuda``.
        maps: ``refined`` (the workspace's refined maps) or ``raw`` (an ``idnrefine mvs`` run's
            predictions before refinement, its ``.photometric.bin`` maps), to compare the two.
    """

    voxel_size: float | None = None
    trunc_voxels: float = 5.0
    max_depth: float | None = None
    min_confidence: float = 0.0
    voxel_pixels: float = 2.0
    device: str = "auto"
    maps: str = "refined"

    def check(self) -> FusionOptions:
        if self.voxel_size is not None:
            _at_least("voxel_size", self.voxel_size, 1e-12, integer=False)
        _at_least("trunc_voxels", self.trunc_voxels, 1.0, integer=False)
        if self.max_depth is not None:
            _at_least("max_depth", self.max_depth, 1e-12, integer=False)
        _within("min_confidence", self.min_confidence, 0.0, 1.0)
        _at_least("voxel_pixels", self.voxel_pixels, 1e-6, integer=False)
        _one_of("device", self.device, DEVICES)
        _one_of("maps", self.maps, FUSION_MAPS)
        return self


# -------------------------------------------------------------------------------------- training


@dataclass(frozen=True)
class TrainData:
    """Training data of ``idnrefine train``.

    Attributes:
        synthetic: draw synthetic textured planar scenes.
        posed: a posed-image folder with ground-truth depth to train on too (or None).
        size: ``(W, H)`` training crops of posed frames.
        num_sources: source views per sample.
        synthetic_size: ``(W, H)`` of synthetic samples.
    """

    synthetic: bool = True
    posed: str | None = None
    size: tuple[int, int] = (256, 176)
    num_sources: int = 2
    synthetic_size: tuple[int, int] = (256, 192)


@dataclass(frozen=True)
class LossWeights:
    """The paper's loss weights (stage 1: ``w_d``, ``w_n``, ``w_c``; stage 2 adds the solver's)."""

    # the paper's names: lambda weighs the depth against the normal confidence target
    lambda_: float = 0.7
    w_d: float = 1.0
    w_n: float = 3.0
    w_c: float = 0.2
    w_d2: float = 1.0
    w_n2: float = 3.0
    gamma: float = 5.0


@dataclass(frozen=True)
class TrainOptions:
    """``idnrefine train CONFIG`` (JSON or YAML with these keys; nested ``data`` and ``weights``).

    Attributes:
        output: run folder (checkpoints, history, plots).
        network: ``small``, ``full`` or a mapping of ``NetworkConfig`` fields.
        data: :class:`TrainData`.
        stage1_steps: steps of stage 1 (network alone).
        stage2_steps: steps of stage 2 (network + solver).
        batch_size, lr, device, seed: as usual.
        checkpoint_every: steps between checkpoints.
        max_minutes: stop (with a checkpoint) after this long.
        solver_iterations: solver iterations inside stage 2.
        weights: :class:`LossWeights`.
    """

    output: str = "runs/mvs"
    network: Any = "small"
    data: TrainData = field(default_factory=TrainData)
    stage1_steps: int = 300
    stage2_steps: int = 50
    batch_size: int = 2
    lr: float = 1e-3
    device: str = "cpu"
    seed: int = 0
    checkpoint_every: int = 25
    max_minutes: float = 20.0
    solver_iterations: int = 5
    weights: LossWeights = field(default_factory=LossWeights)

    def check(self) -> TrainOptions:
        _at_least("stage1_steps", self.stage1_steps, 0)
        _at_least("stage2_steps", self.stage2_steps, 0)
        _at_least("batch_size", self.batch_size, 1)
        _at_least("lr", self.lr, 1e-12, integer=False)
        _one_of("device", self.device, ("cpu", "cuda"))
        _at_least("checkpoint_every", self.checkpoint_every, 1)
        _at_least("max_minutes", self.max_minutes, 0.0, integer=False)
        _at_least("solver_iterations", self.solver_iterations, 1)
        _at_least("num_sources", self.data.num_sources, 1)
        return self
