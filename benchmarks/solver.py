"""Solver speed and memory: the fused kernels against a stacked-neighbour PyTorch baseline.

Usage::

    python benchmarks/solver.py [--device cpu|cuda] [--sizes 640x480,2048x2048] [--impls fast,stacked,torch]
    python benchmarks/solver.py --large [--large-size 6000x4000] [--max-memory 4e9]
    python benchmarks/solver.py --whole [--whole-cases 640x480:dense,2048x2048:dense,2048x2048:sparse] [--repeat 3]
    python benchmarks/solver.py --weights [--sizes 2048x2048]
    python benchmarks/solver.py --fit [--fit-cases 2048x2048:0.005,1024x1024:0.02,...]
    python benchmarks/solver.py --arith [--sizes 2048x2048]

Each (size, implementation) runs in its own process so that peak memory (max RSS minus the
process's RSS once inputs exist and the kernels are loaded, on CPU; the CUDA allocator's peak on
GPU) belongs to that solve alone. ms/iteration is the slope between a 1- and a (1+k)-iteration
single-level solve (k = 3, 12 for the fast kernels; best of 2, 3 runs), so one-off set-up
(affinity, copies) is excluded; "peak" is that of the
(1+k)-iteration solve, set-up included. Implementations:

* ``fast``: ``solve(..., levels=1)`` with ``backend="auto"`` (numba on CPU, Triton on CUDA);
* ``stacked``: ``benchmarks/baseline_stacked.py``, the authors' style (16 shifted copies stacked);
* ``torch``: the differentiable reference (``backend="torch"``, a loop over neighbours).

The bandwidth floor of an iteration is the bytes a fused iteration must move (every map read
once and written once per step) divided by this machine's copy bandwidth (a large numpy copy).
``--whole`` (issue 16): the whole default ``solve()`` (pyramid, plane-fit normals, upsampling),
normals estimated, per stage: time and resident memory (``/proc/self/status`` VmRSS at the
stage's start and its VmHWM peak, reset per stage through ``/proc/self/clear_refs``), over the
process's baseline (inputs built, numba warmed on a 64x64 solve); a fresh process per case, best of
``--repeat`` fresh processes for time; timings as a ratio to the copy floor of the output maps
measured in the same process; beside it the same solve once more in that process (best of the
fresh processes: the first solve also first-touches its maps' fresh pages, as a `colmap` run's
first view does and its later views do not). Plus the first call in a fresh process (cache warm, no warm-up), with
scipy importable and hidden (numba imports it for its BLAS check; here it is only a test extra).
``--weights`` times a numba level (5 iterations, ``RUN_SOLVER``'s rules) with bfloat16 against float32
affinity weights (``fast.BF16_AFFINITY``), alternating in one process, and states the pair ratios.
``--fit`` times the plane fit of a level with a share of its pixels with depth (sparse points), pixel
by pixel (``fast._fit_at_kernel``) against the span kernel (``fast._n_kernel``, fit mode), alternated
in one process on the same affinity, and checks that both give the same bytes.
``--arith`` (issue 16's "kernel <= 2x the bandwidth floor") times a level's D- and N-step kernels on
their arguments in a one-iteration solve, alternated in one process with their neighbour loops alone
(``fast._d_sums``, ``fast._fit_pair``) repeated over one block's rows held in cache, and sets both
against the copy floor and against what the loops' instructions (counted in their compiled loop)
need at the core's documented peak rates and at the share of those rates a loop of independent
multiplications gets on this machine.
``--large`` solves one 24-megapixel view with ``solver.tiling.solve_tiled`` under a memory cap.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _scene(h: int, w: int, device: str, seed: int = 0):
    """A slanted plane with 2 % noise on depth and normals, a random-texture image, and 0.5 % sparse."""
    import numpy as np
    import torch

    rng = np.random.default_rng(seed)
    f = 0.8 * w
    K = torch.tensor([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]], dtype=torch.float32)
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    r = torch.stack([(u - K[0, 2]) / f, (v - K[1, 2]) / f, torch.ones_like(u)])
    n = torch.tensor([0.3, -0.2, -1.0])
    n = n / n.norm()
    depth = (-2.0 / (n[:, None, None] * r).sum(0))[None, None]
    g = torch.Generator().manual_seed(seed)
    depth = depth * (1 + 0.02 * torch.randn(depth.shape, generator=g))
    normal = n.view(1, 3, 1, 1) + 0.02 * torch.randn(1, 3, h, w, generator=g)
    normal = normal / normal.norm(dim=1, keepdim=True)
    image = torch.tensor(rng.uniform(0, 255, (1, 3, h, w)), dtype=torch.float32)
    conf = torch.rand(1, 1, h, w, generator=g) * 0.5 + 0.5
    sparse = (torch.rand(1, 1, h, w, generator=g) < 0.005).float()
    to = lambda x: x.to(device)  # noqa: E731
    return to(depth), to(normal), to(image), to(K[None]), to(conf), to(sparse)


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def child(h: int, w: int, device: str, impl: str, extra: int, full: bool) -> dict:
    import torch

    from idnrefine.solver import solve

    torch.set_grad_enabled(False)
    depth, normal, image, K, conf, sparse = _scene(h, w, device)
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    if impl == "stacked":
        from benchmarks.baseline_stacked import stacked_level

        def run(it: int):
            return stacked_level(depth, normal, conf, conf, image, K, iterations=it)
    else:
        backend = "auto" if impl == "fast" else "torch"

        def run(it: int):
            return solve(depth, normal, image, K, conf, iterations=it, levels=1, backend=backend)
    # load / compile the kernels on a small crop, so that their code is in the baseline RSS
    small = [x[..., :32, :32] for x in (depth, normal, image, conf)]
    solve(small[0], small[1], small[2], K, small[3], iterations=1, levels=1,
          backend="auto" if impl == "fast" else "torch")
    sync()
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated() / 2**20
    else:
        base = _rss_mb()

    def timed(it: int) -> float:
        sync()
        t = time.perf_counter()
        out = run(it)
        sync()
        del out
        return time.perf_counter() - t

    if impl == "fast":
        extra *= 4  # its iterations are short next to the per-solve set-up: a longer slope, more repeats
    t1 = timed(1)
    tk = timed(1 + extra)
    peak = (torch.cuda.max_memory_allocated() / 2**20 if device == "cuda" else _rss_mb()) - base
    for _ in range(2 if impl == "fast" else 1):
        t1 = min(t1, timed(1))
        tk = min(tk, timed(1 + extra))
    out = {"size": f"{w}x{h}", "device": device, "impl": impl, "ms_per_iteration": 1000 * (tk - t1) / extra,
           "peak_mb": peak, "solve_1_s": t1}
    if full and impl == "fast":
        t = time.perf_counter()
        res = solve(depth * sparse, None, image, K, sparse)
        sync()
        out.update(full_sparse_solve_s=time.perf_counter() - t, levels=res.levels,
                   coverage=float((res.depth > 0).float().mean()))
    return out


def child_large(h: int, w: int, max_memory: float) -> dict:
    """One ``h x w`` view through ``solve_tiled`` under ``max_memory`` bytes (CPU)."""
    import numpy as np
    import torch

    from idnrefine.solver.tiling import solve_tiled

    torch.set_grad_enabled(False)
    base_rss = _rss_mb()
    depth, normal, image, K, conf, sparse = _scene(h, w, "cpu")
    # numpy float32 inputs as a caller would hold them (the torch scene is freed)
    d = depth[0, 0].numpy().copy()
    n = normal[0].permute(1, 2, 0).numpy().copy()
    img = image[0].permute(1, 2, 0).numpy().copy()
    c = conf[0, 0].numpy().copy()
    k = K[0].numpy().astype(np.float64)
    del depth, normal, image, conf, sparse
    inputs_mb = (d.nbytes + n.nbytes + img.nbytes + c.nbytes) / 2**20
    t = time.perf_counter()
    res = solve_tiled(d, n, img, k, c, iterations=10, max_memory_bytes=max_memory)
    secs = time.perf_counter() - t
    return {"size": f"{w}x{h}", "megapixels": h * w / 1e6, "seconds": secs, "peak_rss_mb": _rss_mb(),
            "peak_rss_above_start_mb": _rss_mb() - base_rss, "inputs_mb": inputs_mb,
            "max_memory_mb": max_memory / 2**20, "levels": res.levels,
            "filled": float((res.depth > 0).mean())}


def _status_mb(key: str) -> float:
    """``VmRSS`` / ``VmHWM`` of this process in MB (resident memory: sees numpy's and torch's buffers)."""
    for line in open("/proc/self/status"):
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024
    raise KeyError(key)


def _trim() -> None:
    """Returns freed heap pages to the OS (glibc ``malloc_trim``), so that building the inputs does
    not leave slack in the baseline that the solve would reuse unseen."""
    import ctypes

    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except OSError:  # not glibc: the baseline may then hide some reuse
        pass


def _mapped_mb(part: str) -> float:
    """Resident MB of this process's mappings of files whose path contains ``part`` (``/proc/self/smaps``)."""
    total, inside = 0, False
    for line in open("/proc/self/smaps"):
        head = line.split()
        if head and "-" in head[0] and len(head) >= 5 and not line.startswith(("Rss", "Pss", "Size")):
            inside = len(head) >= 6 and part in head[5]
        elif inside and line.startswith("Rss:"):
            total += int(head[1])
    return total / 1024


def _reset_peak() -> None:
    """VmHWM := VmRSS (Linux >= 4.0), so that the next peak is that of the next stage alone."""
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")


#: the stages of ``solve_torch`` the ``--whole`` table splits the solve into (module, function, label)
WHOLE_STAGES = [
    ("idnrefine.solver.solve", "_clean", "clean inputs"),
    ("idnrefine.solver.solve", "_initial_normals", "affinity + plane-fit normals"),
    ("idnrefine.solver.solve", "want_coarser", "pyramid: want coarser?"),
    ("idnrefine.solver.fast", "downsample_numba", "pyramid: downsample"),
    ("idnrefine.solver.solve", "take_prior", "upsample prior + take"),
    ("idnrefine.solver.solve", "_solve_level", "solve level (10 iterations)"),
]


class _Meter:
    """Wraps the stage functions: per stage (label x level size) calls, seconds, RSS at entry and
    peak RSS during it, both over ``base``; ``peak`` is the whole run's."""

    def __init__(self, base: float) -> None:
        self.base = base
        self.rows: dict[str, dict] = {}
        self.peak = 0.0
        self.patched: list = []

    def _size(self, args: tuple) -> str:
        import torch

        for a in args:
            if isinstance(a, torch.Tensor) and a.dim() == 4:
                return f"{a.shape[-1]}x{a.shape[-2]}"
        return "?"

    def wrap(self) -> None:
        import importlib

        for mod_name, attr, label in WHOLE_STAGES:
            mod = importlib.import_module(mod_name)
            fn = getattr(mod, attr, None)
            if fn is None:
                continue
            self.patched.append((mod, attr, fn))
            setattr(mod, attr, self._wrapped(fn, label))

    def _wrapped(self, fn, label: str):
        def run(*a, **k):
            self.peak = max(self.peak, _status_mb("VmHWM") - self.base)
            _reset_peak()
            rss0 = _status_mb("VmRSS")
            t = time.perf_counter()
            out = fn(*a, **k)
            dt = time.perf_counter() - t
            hwm = _status_mb("VmHWM")
            self.peak = max(self.peak, hwm - self.base)
            key = f"{label} @ {self._size(a)}"
            r = self.rows.setdefault(key, {"stage": key, "calls": 0, "s": 0.0, "rss_in_mb": rss0 - self.base,
                                           "peak_mb": 0.0, "peak_in_stage_mb": 0.0})
            r["calls"] += 1
            r["s"] += dt
            r["peak_mb"] = max(r["peak_mb"], hwm - self.base)
            r["peak_in_stage_mb"] = max(r["peak_in_stage_mb"], hwm - rss0)
            return out

        return run

    def unwrap(self) -> None:
        for mod, attr, fn in self.patched:
            setattr(mod, attr, fn)
        self.patched = []


def _copy_floor_s(nbytes: int, repeats: int = 7) -> float:
    """Best of ``repeats`` numpy copies of ``nbytes``: the time of writing the outputs once (same process)."""
    import numpy as np

    a = np.ones(nbytes // 4, np.float32)
    b = np.empty_like(a)
    best = 1e9
    for _ in range(repeats):
        t = time.perf_counter()
        np.copyto(b, a)
        best = min(best, time.perf_counter() - t)
    return best


def child_whole(h: int, w: int, kind: str, stages: bool) -> dict:
    """One whole default ``solve()`` (normals estimated) on dense or 0.5 %-sparse input, torch CPU."""
    import torch

    from idnrefine.solver import solve

    torch.set_grad_enabled(False)
    depth, _, image, K, conf, sparse = _scene(h, w, "cpu")
    if kind == "sparse":
        depth, conf = depth * sparse, sparse
    del sparse
    # numba's kernels loaded (from its cache) on a small input first, so their code is in the baseline
    s = 64
    solve(depth[..., :s, :s].clone(), None, image[..., :s, :s].clone(), K, conf[..., :s, :s].clone())
    floor = _copy_floor_s(6 * h * w * 4)  # depth, normal (3), two confidences: float32
    _trim()
    base = _status_mb("VmRSS")
    meter = _Meter(base)
    if stages:
        meter.wrap()
    _reset_peak()
    t, cpu = time.perf_counter(), time.process_time()
    res = solve(depth, None, image, K, conf)
    secs, cpu = time.perf_counter() - t, time.process_time() - cpu
    peak = max(meter.peak, _status_mb("VmHWM") - base)
    meter.unwrap()
    levels, coverage = res.levels, float((res.depth > 0).float().mean())
    again = None
    if not stages:
        # the same solve once more in this process (as each view after the first of a `colmap` run):
        # the first one also pays for first touching its ~200 MB of fresh pages
        del res
        _trim()
        t = time.perf_counter()
        solve(depth, None, image, K, conf)
        again = time.perf_counter() - t
    return {"size": f"{w}x{h}", "kind": kind, "seconds": secs, "cpu_s": cpu, "peak_mb": peak, "floor_s": floor,
            "again_s": again, "levels": levels, "coverage": coverage,
            "stages": list(meter.rows.values()), "stages_s": sum(r["s"] for r in meter.rows.values())}


def child_first(h: int, w: int) -> dict:
    """The first ``solve()`` in a fresh process without warm-up (numba's cache warm) against the second."""
    t = time.perf_counter()
    import torch

    from idnrefine.solver import solve

    import_s = time.perf_counter() - t
    torch.set_grad_enabled(False)
    depth, _, image, K, conf, _ = _scene(h, w, "cpu")
    _trim()
    base = _status_mb("VmRSS")
    anon, file, llvm = _status_mb("RssAnon"), _status_mb("RssFile"), _mapped_mb("llvmlite")
    _reset_peak()
    t = time.perf_counter()
    solve(depth, None, image, K, conf)
    first_s = time.perf_counter() - t
    first_mb = _status_mb("VmHWM") - base
    rss1 = _status_mb("VmRSS")
    # private (anonymous) pages against pages of mapped files (shared, clean: the kernel can drop
    # and reread them), numba's LLVM library among them
    anon, file, llvm = _status_mb("RssAnon") - anon, _status_mb("RssFile") - file, _mapped_mb("llvmlite") - llvm
    _reset_peak()
    t = time.perf_counter()
    solve(depth, None, image, K, conf)
    second_s = time.perf_counter() - t
    second_mb = _status_mb("VmHWM") - rss1
    return {"size": f"{w}x{h}", "import_s": import_s, "first_s": first_s, "second_s": second_s,
            "first_peak_mb": first_mb, "second_peak_mb": second_mb, "kept_after_first_mb": rss1 - base,
            "kept_private_mb": anon, "kept_file_mb": file, "kept_llvmlite_mb": llvm}


def whole_report(cases: list[str], repeat: int) -> None:
    """Prints the ``--whole`` tables (markdown) and their targets."""
    targets = {("2048x2048", "dense"): (0.8, 200), ("2048x2048", "sparse"): (1.2, 300),
               ("640x480", "dense"): (None, 50)}
    print(f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at start; best of {repeat} fresh processes")
    print()
    print("| input | levels | time s (target) | CPU s (2 threads) | x copy floor of outputs | peak MB over baseline (target) "
          "| again in that process s |")
    print("|---|---|---|---|---|---|---|")
    staged = []
    for case in cases:
        size, kind = case.split(":")
        runs = [_run_child(["--child-whole", size, "--kind", kind]) for _ in range(repeat)]
        best = min(runs, key=lambda r: r["seconds"] / r["floor_s"])
        ts, mb = targets.get((size, kind), (None, None))
        tt = f" (≤ {ts})" if ts else ""
        tm = f" (≤ {mb})" if mb else ""
        peak = min(r["peak_mb"] for r in runs)
        cpu = min(r["cpu_s"] for r in runs)
        again = min(r["again_s"] for r in runs)
        print(f"| {size} {kind} | {best['levels']} | {best['seconds']:.2f}{tt} | {cpu:.2f} | {best['seconds'] / best['floor_s']:.0f} "
              f"| {peak:.0f}{tm} | {again:.2f} |")
        staged.append(_run_child(["--child-whole", size, "--kind", kind, "--stages"]))
    for r in staged:
        print()
        print(f"{r['size']} {r['kind']}: {r['seconds']:.2f} s ({r['levels']} levels), peak {r['peak_mb']:.0f} MB "
              f"over baseline; per stage (MB over baseline; 'in stage' = its own peak over its entry):")
        print()
        print("| stage @ level size | calls | s | RSS at entry MB | peak MB | in stage MB |")
        print("|---|---|---|---|---|---|")
        for s in r["stages"]:
            print(f"| {s['stage']} | {s['calls']} | {s['s']:.3f} | {s['rss_in_mb']:.0f} | {s['peak_mb']:.0f} | "
                  f"{s['peak_in_stage_mb']:.0f} |")
        print(f"| rest (output, between stages) | | {r['seconds'] - r['stages_s']:.3f} | | | |")
    for extra, label in (([], "scipy importable"), (["--no-scipy"], "scipy hidden, as without the test extras")):
        first = [_run_child(["--child-first", "640x480", *extra]) for _ in range(repeat)]
        _first_line(min(first, key=lambda r: r["first_s"] - r["second_s"]), label)


def _first_line(f: dict, label: str) -> None:
    print()
    print(f"First call in a fresh process, numba cache warm (640x480 dense, no warm-up; {label}): "
          f"import {f['import_s']:.2f} s; first solve {f['first_s']:.2f} s vs second {f['second_s']:.2f} s "
          f"(extra {f['first_s'] - f['second_s']:.2f} s, target ≤ 2); peak {f['first_peak_mb']:.0f} MB vs "
          f"{f['second_peak_mb']:.0f} MB (extra {f['first_peak_mb'] - f['second_peak_mb']:.0f} MB, target ≤ 60; "
          f"kept after the first call {f['kept_after_first_mb']:.0f} MB: {f['kept_private_mb']:.0f} MB private, "
          f"{f['kept_file_mb']:.0f} MB pages of mapped files, {f['kept_llvmlite_mb']:.0f} MB of them "
          "llvmlite's LLVM library)")


def bandwidth_gbs() -> float:
    """Copy bandwidth of this machine: bytes read + written by a 512 MB numpy copy, best of 5."""
    nbytes = 2**29
    return 2 * nbytes / _copy_floor_s(nbytes, repeats=5) / 1e9


def bytes_per_iteration(h: int, w: int, n_offsets: int = 4, itemsize: int = 4, aff_itemsize: int | None = None) -> int:
    """Minimum traffic of one fused iteration (anchor "current"): each step reads its input maps
    and the compact affinity (2 per offset) once and writes its outputs once.

    D-step: reads depth, normal (3), conf_d, conf_n + affinity, writes depth, conf_d.
    N-step: reads depth, conf_d, normal (3), conf_n + affinity, writes normal (3), conf_n.
    The affinity's weights are bfloat16 (2 bytes) where ``fast.BF16_AFFINITY`` keeps them so.
    """
    if aff_itemsize is None:
        from idnrefine.solver import fast

        aff_itemsize = 2 if (fast.BF16_AFFINITY and itemsize == 4) else itemsize
    maps = (6 + 2) + (6 + 4)
    return (maps * itemsize + 2 * (2 * n_offsets) * aff_itemsize) * h * w


def _run_child(args: list[str]) -> dict:
    out = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True, cwd=ROOT)
    if out.returncode != 0:
        raise RuntimeError(f"child {args} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def weights_ratio(h: int, w: int, pairs: int = 6, iterations: int = 5) -> None:
    """A level's time per iteration with bfloat16 and with float32 weights, alternated in one process."""
    import numpy as np
    import torch

    from idnrefine.demo.planes import four_planes
    from idnrefine.solver import fast

    image, K, depth, normal, _ = four_planes(max(h, w), f=float(max(h, w)))
    image, depth, normal = image[:h, :w], depth[:h, :w], normal[:h, :w]
    rng = np.random.default_rng(0)
    d = torch.from_numpy((depth * (1 + 0.01 * rng.normal(size=depth.shape))).astype(np.float32))[None, None]
    n = torch.from_numpy(normal.astype(np.float32)).permute(2, 0, 1)[None].contiguous()
    cd, cn = torch.full_like(d, 0.8), torch.full_like(d, 0.5)
    img = torch.from_numpy(image.astype(np.float32)).permute(2, 0, 1)[None].contiguous()
    Kt = torch.from_numpy(K.astype(np.float32))[None]
    offs = (1, 3, 5, 10)
    built, affs = {}, {}
    for bf in (True, False, True, False):  # the second of each is timed (the first compiles)
        t0 = time.perf_counter()
        affs[bf] = fast.CompactAffinity([fast.compact_affinity(img[0].numpy(), offs, 5.0, 50.0, bf16=bf)], offs)
        built[bf] = time.perf_counter() - t0
    kw = dict(iterations=iterations, offsets=offs, alpha=1.0, sigma_spatial=5.0, sigma_color=50.0, anchor="initial",
              decay=0.9, propagation="blend", mean="inverse")
    t: dict[bool, list[float]] = {True: [], False: []}
    for r in range(pairs + 1):
        for bf in (True, False) if r % 2 == 0 else (False, True):
            t0 = time.perf_counter()
            fast.solve_level_numba(d, n, cd, cn, img, Kt, affinity=affs[bf], **kw)
            t[bf].append((time.perf_counter() - t0) / iterations * 1e3)
    a, b = np.array(t[True][1:]), np.array(t[False][1:])  # the first pair warms up
    mb = {bf: affs[bf].maps[0].nbytes / 2**20 for bf in affs}
    print(f"| {w}x{h} | bfloat16 | {np.median(a):.1f} | {mb[True]:.0f} | {built[True]:.3f} | "
          f"{' '.join(f'{x:.3f}' for x in a / b)} (median {np.median(a / b):.3f}) |")
    print(f"| {w}x{h} | float32 | {np.median(b):.1f} | {mb[False]:.0f} | {built[False]:.3f} | |")


def fit_ratio(cases: list[str], pairs: int = 9) -> None:
    """The plane fit's kernel pixel by pixel against over spans, alternated in one process, per
    ``SIZE:SHARE`` case (SHARE of the pixels with depth, uniformly at random)."""
    import statistics

    import numpy as np
    import torch

    from idnrefine.solver import fast

    offs = (1, 3, 5, 10)
    print(f"2 cores, load average {os.getloadavg()[0]:.1f} at start; median of {pairs} pairs")
    print("| level | share with depth | spans ms | pixel by pixel ms | ratio (median, quartiles) | same bytes |")
    print("|---|---|---|---|---|---|")
    for case in cases:
        size, share = case.split(":")
        w, h = map(int, size.split("x"))
        depth, _, image, K, conf, _ = _scene(h, w, "cpu")
        keep = torch.rand(depth.shape, generator=torch.Generator().manual_seed(1)) < float(share)
        d = (depth * keep)[0, 0].numpy().copy()
        c = (conf * keep)[0, 0].numpy().copy()
        aff = fast.compact_affinity(image[0].numpy(), offs, 5.0, 50.0)
        dys, dxs, ch, at_j = fast.neighbour_table(offs, compact=True)
        rows = fast.block_rows(w)
        tot = fast.affinity_totals(aff, ch, at_j, dys, dxs, rows, d.shape, np.float32)
        kinv = torch.linalg.inv(K[0].double()).numpy()
        f = float(torch.sqrt(K[0, 0, 0] * K[0, 1, 1]))
        lim, rel, spread = fast.SLOPE_LIMIT, fast.REL_EPS, fast.FIT_SPREAD

        def spans(n, s):
            fast._n_nb(d, c, n, s, n, s, aff, ch, at_j, tot, dys, dxs, kinv, f, 0.0, 1.0, lim, rel, spread,
                       fast.CONF_EPS, True, rows)

        def at(n, s):
            fast._fit_at_nb(d, c, n, s, aff, ch, at_j, tot, dys, dxs, kinv, f, lim, rel, spread)

        def fresh():  # as normals_from_depth_numba gives them (the fallback normal, zero support), touched
            n = np.zeros((3, h, w), np.float32)  # before the clock: their pages' first faults are the same for both
            n[:2] = 0.0
            n[2] = -1.0
            s = np.zeros((h, w), np.float32)
            s[:] = 0.0
            return n, s

        outs = []
        for fn in (spans, at):
            n, s = fresh()
            fn(n, s)
            outs.append(n.tobytes() + s.tobytes())
        t: dict[str, list[float]] = {"spans": [], "at": []}
        for p in range(pairs):
            for name in ("spans", "at") if p % 2 == 0 else ("at", "spans"):
                n, s = fresh()
                t0 = time.perf_counter()
                (spans if name == "spans" else at)(n, s)
                t[name].append(time.perf_counter() - t0)
        r = np.array(t["at"]) / np.array(t["spans"])
        q1, q3 = np.percentile(r, [25, 75])
        print(f"| {w}x{h} | {100 * float(share):.1f} % | {1e3 * statistics.median(t['spans']):.1f} | "
              f"{1e3 * statistics.median(t['at']):.1f} | {np.median(r):.3f} ({q1:.3f}-{q3:.3f}) | {outs[0] == outs[1]} |")


def _loop_kernels():
    """The D- and N-steps' neighbour loops alone (``fast._d_sums``, the plane propagation's depth
    mean, and ``fast._fit_pair``), each thread repeating them over one block's rows of its own: the
    loops' instructions with their data in cache, no memory traffic but the first touch."""
    import numba
    import numpy as np
    from numba import njit, prange

    from idnrefine.solver import fast

    def rows_of(s: int, seed: int):
        np.random.seed(seed)
        f32 = np.float32
        a = np.random.randint(16000, 16256, (2, s)).astype(np.uint16)  # bfloat16 weights 0.1-1
        d = (2.0 + 0.1 * np.random.random(s)).astype(f32)
        n = [(v + 0.01 * np.random.random(s)).astype(f32) for v in (0.3, -0.2, -0.93)]
        c = [(0.5 + 0.5 * np.random.random(s)).astype(f32) for _ in range(2)]
        r = [(0.5 * np.random.random(s) - 0.25).astype(f32) for _ in range(2)]
        return a, d, n, c, r

    rows_of = njit(cache=False)(rows_of)

    @njit(parallel=True, cache=False, error_model="numpy")
    def d_loops(s, reps, threads, k):
        acc = np.zeros(threads)
        for t in prange(threads):
            a, d, n, c, r = rows_of(s, t)
            lim = np.full(s, -1e-3, np.float32)
            num, den, vo = np.zeros(s, np.float32), np.zeros(s, np.float32), np.zeros(s, np.float32)
            cs = (k[0], k[1], k[2], k[3], k[4], k[5], k[6], k[7])
            rows = (a[0], d, n[0], n[1], n[2], c[0], c[1], r[0], r[1], lim, num, den, vo)
            for _ in range(reps):
                fast._d_sums(rows, cs, False, False)
            acc[t] = num.sum() + den.sum() + vo.sum()
        return acc

    @njit(parallel=True, cache=False, error_model="numpy")
    def n_loops(s, reps, threads, k):
        acc = np.zeros(threads)
        for t in prange(threads):
            a, d, n, c, r = rows_of(s, t)
            own = (d, (400.0 + c[1]).astype(np.float32), r[0], r[1])
            # one allocation each, as the kernel's: rows of one array lie 4 KB multiples apart, and
            # exact 4 KB aliasing made the D loop alone 1.6-1.9x slower (benchmarks/README.md)
            z = [np.zeros(s, np.float32) for _ in range(7)]
            sums = (z[0], z[1], z[2], z[3], z[4], z[5], z[6])
            nb = (0, 0, 0, k[0], k[1], k[2], k[3])
            nb2 = (1, 0, 0, -k[0], -k[1], -k[2], -k[3])
            for _ in range(reps):
                fast._fit_pair(a, n[0], c[0], own, sums, 0, s, nb, nb2)
            acc[t] = sum([v.sum() for v in z])
        return acc

    # the ray step, ratio bounds and constants as run-time values, as in the kernels (constants the
    # compiler sees are reloaded from memory every iteration: 10 and 16 instructions more)
    kd = np.array([1e-3, 5e-4, 0.1, 10.0, -1.0, 0.0, 1.0, 0.0], np.float32)
    kn = np.array([1e-3, 5e-4, 0.4, 0.2], np.float32)
    threads = numba.get_num_threads()
    d_run = lambda s, reps: d_loops(s, reps, threads, kd)  # noqa: E731
    n_run = lambda s, reps: n_loops(s, reps, threads, kn)  # noqa: E731
    return d_run, n_run, threads, (d_loops, n_loops)


def _vector_loop(kernel) -> dict[str, int]:
    """Instruction counts of ``kernel``'s innermost vector loop (its shortest backward-jump loop
    with 5 or more 8-lane multiplications), read from its x86 assembly; {} where none is found."""
    import re

    try:
        lines = next(iter(kernel.inspect_asm().values())).splitlines()
    except Exception:
        return {}
    labels = {m.group(1): i for i, ln in enumerate(lines) if (m := re.match(r"^\s*(\.?[\w$.]+):", ln))}
    best: list[str] | None = None
    for i, ln in enumerate(lines):
        m = re.match(r"\s*j\w+\s+(\.?[\w$.]+)\s*$", ln)
        if not m or labels.get(m.group(1), i) >= i:
            continue
        body = [x.strip() for x in lines[labels[m.group(1)] + 1 : i + 1]]
        body = [x for x in body if x and not x.startswith((".", "#")) and not re.match(r"^\.?[\w$.]+:", x)]
        if sum(x.startswith("vmulps") and "ymm" in x for x in body) >= 5 and (best is None or len(body) < len(best)):
            best = body
    if best is None:
        return {}
    ops = [x.split()[0] for x in best]
    moves = ("vmovups", "vmovaps", "vmovdqu", "vbroadcastss", "movabsq", "movq")
    # AT&T syntax: a memory operand "(...)" last is a store, elsewhere a load
    stores = sum("(" in x and x.rstrip().endswith(")") and x.split()[0].startswith("vmov") for x in best)
    loads = sum("(" in x for x in best) - stores
    return {
        "instructions": len(ops),
        "loads": loads,
        "stores": stores,
        "vector_ops": sum(o.startswith("v") and not o.startswith(moves) for o in ops),
        "mul": sum(o == "vmulps" for o in ops),
        "add": sum(o in ("vaddps", "vsubps") for o in ops),
        "div": sum(o == "vdivps" for o in ops),
    }


def _clock_ghz() -> float:
    """Core clock from a dependent multiply-add chain in float64 (6 cycles an iteration where the
    multiplication and the addition take 3 cycles each, as on AMD Zen 2-4; 8 on Intel since Skylake)."""
    from numba import njit

    @njit(cache=False)
    def chain(n, x):
        for _ in range(n):
            x = x * 1.0000001 + 1e-9
        return x

    chain(10, 1.0)
    n = 50_000_000
    best = min(_timed(lambda: chain(n, 1.0)) for _ in range(5))
    return 6 * n / best / 1e9


def _mul_rate(ghz: float) -> float:
    """8-lane float32 multiplications a thread retires per cycle in a loop of independent ones (both
    threads busy; Zen 3's documented peak is 2): what this machine gives a loop with no memory traffic."""
    import numba
    import numpy as np
    from numba import njit, prange

    @njit(parallel=True, cache=False, error_model="numpy")
    def products(a, b, o, reps, c):
        c1, c2, c3, c4, c5, c6, c7, c8 = c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]
        for t in prange(a.shape[0]):
            for _ in range(reps):
                for i in range(a.shape[1]):
                    x = a[t, i]
                    y = b[t, i]
                    o[t, 0, i] = ((x * c1) * (y * c2)) * ((x * c5) * (y * c6))
                    o[t, 1, i] = ((x * c3) * (y * c4)) * ((x * c7) * (y * c8))

    threads = numba.get_num_threads()
    a = np.full((threads, 1024), 1.01, np.float32)
    b = np.full((threads, 1024), 0.99, np.float32)
    o = np.empty((threads, 2, 1024), np.float32)
    c = np.linspace(0.9, 1.1, 8).astype(np.float32)
    products(a, b, o, 1, c)
    loop = _vector_loop(products)
    if not loop or not loop["stores"]:
        return float("nan")
    reps = 50_000
    best = min(_timed(lambda: products(a, b, o, reps, c)) for _ in range(3))
    iterations = reps * a.shape[1] / (8 * loop["stores"] / 2)  # two 8-lane stores per 8 elements
    return loop["mul"] * iterations / (best * ghz * 1e9)


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def arith_report(h: int, w: int, pairs: int = 7) -> None:
    """The D- and N-steps of one ``h`` x ``w`` level against the copy floor and against their own
    neighbour loops with the data in cache, alternated in one process (issue 16's "kernel <= 2x the
    bandwidth floor")."""
    import statistics

    import numpy as np

    from idnrefine.solver import fast, solve

    depth, normal, image, K, conf, _ = _scene(h, w, "cpu")
    got: dict[str, tuple] = {}
    od, on = fast._d_nb, fast._n_nb

    def grab(name: str, fn):
        def run(*a):
            if a[0].shape == (h, w):
                got[name] = tuple(x.copy() if isinstance(x, np.ndarray) else x for x in a)
            return fn(*a)

        return run

    fast._d_nb, fast._n_nb = grab("d", od), grab("n", on)  # the kernels' arguments of a one-iteration level
    try:
        solve(depth, normal, image, K, conf, iterations=1, levels=1)
    finally:
        fast._d_nb, fast._n_nb = od, on
    dargs, nargs = list(got["d"]), list(got["n"])
    n_nb = len(dargs[10])

    def d_step() -> float:
        a = list(dargs)
        a[0], a[2] = a[0].copy(), a[2].copy()
        a[4], a[5], a[20], a[21] = a[0], a[2], a[0], a[2]  # anchor "current", in place, as solve() runs it
        return _timed(lambda: od(*a))

    def n_step() -> float:
        a = list(nargs)
        a[2], a[3] = a[2].copy(), a[3].copy()
        a[4], a[5] = a[2], a[3]
        return _timed(lambda: on(*a))

    d_loops, n_loops, threads, compiled = _loop_kernels()
    # one block's span of each neighbour, as the kernels stream them, and a quarter of it (whose
    # rows stay in L2 where a block's do not: 17 arrays of 8192 floats are 544 KB)
    spans = (fast.BLOCK_PIXELS, fast.BLOCK_PIXELS // 4)

    def loops(fn, span: int, per_call: int) -> float:
        reps = max(1, n_nb * h * w // (threads * span * per_call))  # the pixel-neighbours of one step
        return _timed(lambda: fn(span, reps))

    d_loops(64, 1)
    n_loops(64, 1)
    d_step()
    n_step()
    t: dict[str, list[float]] = {}
    for _ in range(pairs):
        for key, run in [("D", d_step), ("N", n_step)] + [
            (f"{name}l{span}", lambda fn=fn, span=span, k=k: loops(fn, span, k))
            for span in spans
            for name, fn, k in (("D", d_loops, 1), ("N", n_loops, 2))
        ]:
            t.setdefault(key, []).append(run())
    ms = {k: 1e3 * statistics.median(v) for k, v in t.items()}
    floor = 1e3 * bytes_per_iteration(h, w) / (bandwidth_gbs() * 1e9)
    ghz = _clock_ghz()
    rate = _mul_rate(ghz)
    print(f"{w}x{h}, {n_nb} neighbours, {threads} threads, load average {os.getloadavg()[0]:.1f}; medians of {pairs} "
          f"alternated rounds; copy floor {floor:.1f} ms ({bytes_per_iteration(h, w) / 2**20:.0f} MB an iteration); "
          f"clock {ghz:.2f} GHz (multiply-add chain, 3-cycle latencies assumed); independent 8-lane "
          f"multiplications {rate:.2f} a cycle per thread (Zen 3's peak: 2)")
    print("| part of an iteration | ms | x copy floor |")
    print("|---|---|---|")
    parts = [("D-step (kernel)", ms["D"]), ("N-step (kernel)", ms["N"]), ("D + N", ms["D"] + ms["N"])]
    for span in spans:
        parts += [(f"D-step's neighbour loops alone, spans of {span} pixels in cache", ms[f"Dl{span}"]),
                  (f"N-step's neighbour loops alone, spans of {span} pixels in cache", ms[f"Nl{span}"]),
                  (f"both loops alone, spans of {span}", ms[f"Dl{span}"] + ms[f"Nl{span}"])]
    for label, v in parts:
        print(f"| {label} | {v:.1f} | {v / floor:.2f} |")
    # what the loops' own instructions need at the core's peak rates: 8 pixels a vector iteration,
    # one neighbour a D iteration, two an N iteration; Zen 3 dispatches 6 instructions a cycle, has
    # 4 floating-point pipes (multiplications on 2 of them, additions on the other 2) and moves two
    # 32-byte loads and one 32-byte store a cycle between its registers and L1
    iters = {"D": n_nb * h * w / 8, "N": n_nb * h * w / 16}
    per = {"D": "neighbour", "N": "two neighbours"}
    bound = 0.0
    for name, kern in zip("DN", compiled, strict=True):
        c = _vector_loop(kern)
        if not c:
            print(f"| {name} loop's instructions | not found in the assembly | |")
            continue
        cycles = max(c["instructions"] / 6, c["vector_ops"] / 4, c["mul"] / 2, c["add"] / 2, c["loads"] / 2,
                     c["stores"])
        ms_bound = 1e3 * iters[name] * cycles / threads / (ghz * 1e9)
        bound += ms_bound
        print(f"| {name} loop at the core's peak rates ({c['instructions']} instructions, {c['vector_ops']} vector "
              f"operations, {c['mul']} multiplications, {c['add']} additions, {c['div']} divisions, {c['loads']} "
              f"loads, {c['stores']} stores per 8 pixels and {per[name]}) | {ms_bound:.1f} | {ms_bound / floor:.2f} |")
    if bound:
        print(f"| both loops at peak rates | {bound:.1f} | {bound / floor:.2f} |")
        at_rate = bound * 2 / rate  # at the share of the peak this machine gave independent multiplications
        print(f"| both loops at the share of those rates a loop of independent multiplications gets here "
              f"({rate / 2:.0%}) | {at_rate:.1f} | {at_rate / floor:.2f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda" if _cuda() else "cpu")
    ap.add_argument("--sizes", default="640x480,2048x2048")
    ap.add_argument("--impls", default="fast,stacked")
    ap.add_argument("--extra", type=int, default=3, help="iterations of the slope (1 vs 1+extra)")
    ap.add_argument("--large", action="store_true", help="only the tiled 24-megapixel solve")
    ap.add_argument("--large-size", default="6000x4000")
    ap.add_argument("--max-memory", type=float, default=3.5e9, help="bytes for the tiled solve")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--impl", default="fast", help=argparse.SUPPRESS)
    ap.add_argument("--child-large", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--whole", action="store_true", help="only the whole default solve, per stage (issue 16)")
    ap.add_argument("--whole-cases", default="640x480:dense,2048x2048:dense,2048x2048:sparse")
    ap.add_argument("--repeat", type=int, default=3, help="fresh processes per --whole case (best time)")
    ap.add_argument("--weights", action="store_true", help="only bfloat16 vs float32 affinity weights, per --sizes")
    ap.add_argument("--fit", action="store_true", help="only the plane fit pixel by pixel vs over spans, per --fit-cases")
    ap.add_argument("--fit-cases", default="2048x2048:0.005,2048x2048:0.02,2048x2048:0.05,1024x1024:0.02,1024x1024:0.05,"
                    "1024x1024:0.1,512x512:0.05,512x512:0.1,512x512:0.2,256x256:0.1,256x256:0.3")
    ap.add_argument("--arith", action="store_true",
                    help="only the D- and N-steps against the copy floor and their own loops in cache, per --sizes")
    ap.add_argument("--child-whole", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--child-first", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--kind", default="dense", help=argparse.SUPPRESS)
    ap.add_argument("--stages", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--no-scipy", action="store_true", help=argparse.SUPPRESS)  # with --child-first
    args = ap.parse_args()
    if args.child:
        w, h = map(int, args.child.split("x"))
        print(json.dumps(child(h, w, args.device, args.impl, args.extra, full=True)))
        return
    if args.child_large:
        w, h = map(int, args.child_large.split("x"))
        print(json.dumps(child_large(h, w, args.max_memory)))
        return
    if args.child_whole:
        w, h = map(int, args.child_whole.split("x"))
        print(json.dumps(child_whole(h, w, args.kind, args.stages)))
        return
    if args.child_first:
        w, h = map(int, args.child_first.split("x"))
        if args.no_scipy:
            # as on an install without the test extras: numba's BLAS check imports scipy.linalg
            # (19 MB, 0.2-0.3 s) at its first dispatch wherever scipy is importable
            sys.modules["scipy"] = None  # type: ignore[assignment]
        print(json.dumps(child_first(h, w)))
        return
    if args.whole:
        whole_report(args.whole_cases.split(","), args.repeat)
        return
    if args.fit:
        fit_ratio(args.fit_cases.split(","))
        return
    if args.arith:
        for size in args.sizes.split(","):
            w, h = map(int, size.split("x"))
            arith_report(h, w)
        return
    if args.weights:
        print("| size | weights | ms / iteration (median) | affinity MB | affinity built s | time ratio bf16 / f32 per pair |")
        print("|---|---|---|---|---|---|")
        for size in args.sizes.split(","):
            w, h = map(int, size.split("x"))
            weights_ratio(h, w)
        return
    if args.large:
        r = _run_child(["--child-large", args.large_size, "--max-memory", str(args.max_memory)])
        print("| size | MP | tiled solve (s) | peak RSS (MB) | inputs (MB) | cap (MB) | levels | filled |")
        print("|---|---|---|---|---|---|---|---|")
        print(f"| {r['size']} | {r['megapixels']:.0f} | {r['seconds']:.1f} | {r['peak_rss_mb']:.0f} | "
              f"{r['inputs_mb']:.0f} | {r['max_memory_mb']:.0f} | {r['levels']} | {100 * r['filled']:.1f} % |")
        return
    impls = args.impls.split(",")
    rows = {}
    for size in args.sizes.split(","):
        for impl in impls:
            rows[size, impl] = _run_child(["--child", size, "--device", args.device, "--impl", impl,
                                           "--extra", str(args.extra)])
    bw = bandwidth_gbs() if args.device == "cpu" else None
    print(f"device {args.device}, torch threads {os.environ.get('OMP_NUM_THREADS', 'default')}, "
          f"{os.cpu_count()} cores" + (f", copy bandwidth {bw:.1f} GB/s" if bw else ""))
    print("| size | impl | ms / iteration | peak MB | speed-up vs stacked | memory vs stacked | floor ms (bandwidth) | x floor |")
    print("|---|---|---|---|---|---|---|---|")
    for size in args.sizes.split(","):
        w, h = map(int, size.split("x"))
        ref = rows.get((size, "stacked"))
        floor = 1000 * bytes_per_iteration(h, w) / (bw * 1e9) if bw else float("nan")
        for impl in impls:
            r = rows[size, impl]
            sp = ref["ms_per_iteration"] / r["ms_per_iteration"] if ref else float("nan")
            mem = r["peak_mb"] / ref["peak_mb"] if ref and ref["peak_mb"] > 0 else float("nan")
            print(f"| {size} | {impl} | {r['ms_per_iteration']:.1f} | {r['peak_mb']:.0f} | {sp:.1f}x | "
                  f"{mem:.3f} | {floor:.1f} | {r['ms_per_iteration'] / floor:.1f} |")
    fast = [rows[s, "fast"] for s in args.sizes.split(",") if (s, "fast") in rows]
    if fast:
        print()
        print("| size | full sparse solve (s) | levels | coverage |")
        print("|---|---|---|---|")
        for r in fast:
            print(f"| {r['size']} | {r['full_sparse_solve_s']:.2f} | {r['levels']} | {100 * r['coverage']:.1f} % |")


def _cuda() -> bool:
    try:
        import torch

        return torch.cuda.is_available()
    except Exception:
        return False


if __name__ == "__main__":
    main()
