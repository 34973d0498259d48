"""Many views at once: local worker processes, or a Dask distributed cluster.

Both runners call a per-job function ``fn(job, threads) -> stats`` on picklable job records (the
pipeline passes :func:`idnrefine.pipeline.run_job` with its ``ViewJob`` / ``PredictJob`` records;
this module knows neither). Each worker reads its own view and sources and writes its outputs
atomically (the preview strip last), so

* results are those of the serial run (same function, same inputs, deterministic solver);
* a killed run resumes: finished views are skipped by ``OutputWorkspace.is_done``;
* Dask retries a view whose task failed (``retries``) and reschedules it when a worker dies.

This module imports neither torch nor numba at import time: a spawned worker must set its
thread counts (and ``OMP_WAIT_POLICY``) before those load.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from typing import Any

OnDone = Callable[[str, dict], None]
JobFn = Callable[[Any, int], dict]

_THREADS: int | None = None


def worker_threads(workers: int, cores: int | None = None) -> int:
    """Threads per worker so that ``workers`` processes share the cores: ``max(1, cores // workers)``."""
    cores = cores or os.cpu_count() or 1
    return max(1, cores // max(1, workers))


def init_worker(threads: int) -> None:
    """Process initialiser: bounded threads (torch, OpenMP, numba), passive OpenMP waiting.

    Must run before torch is imported in the process (it is, in a spawned worker).
    """
    global _THREADS
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
        os.environ.setdefault(var, str(threads))
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    _THREADS = threads


def apply_threads(threads: int) -> None:
    """Use ``threads`` threads in this process for torch and the numba kernels (a worker's first step)."""
    import torch

    global _THREADS
    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    from idnrefine.solver import fast

    fast.set_threads(threads)
    _THREADS = threads


def run_local(
    jobs: Sequence[Any], workers: int, fn: JobFn, *, on_done: OnDone | None = None, threads: int | None = None
) -> dict[str, dict]:
    """Views in ``workers`` processes on this machine (``forkserver`` where available, else spawn).

    Args:
        jobs: picklable records with a ``name``.
        workers: processes; each uses ``threads`` threads (default :func:`worker_threads`).
        fn: the per-job function ``fn(job, threads) -> stats`` (picklable: a module-level function).
        on_done: called ``on_done(name, stats)`` in this process as views finish.
    Returns:
        ``{name: stats}``.
    Raises:
        IdnError: naming the first view that failed (the others are still finished or cancelled).
    """
    import multiprocessing as mp
    from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait

    from idnrefine.errors import IdnError

    threads = threads or worker_threads(workers)
    method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
    out: dict[str, dict] = {}
    with ProcessPoolExecutor(
        max_workers=workers, mp_context=mp.get_context(method), initializer=init_worker, initargs=(threads,)
    ) as pool:
        futures = {pool.submit(fn, job, threads): job for job in jobs}
        pending = set(futures)
        while pending:
            done, pending = wait(pending, return_when=FIRST_EXCEPTION)
            for f in done:
                job = futures[f]
                exc = f.exception()
                if exc is not None:
                    for p in pending:
                        p.cancel()
                    raise IdnError(f"view {job.name} failed in a worker: {exc}") from exc
                out[job.name] = f.result()
                if on_done:
                    on_done(job.name, out[job.name])
    return out


def run_dask(
    jobs: Sequence[Any], scheduler: Any, fn: JobFn, *, on_done: OnDone | None = None, retries: int = 2, threads: int = 1
) -> dict[str, dict]:
    """Views on a Dask distributed cluster.

    Args:
        jobs: picklable records with a ``name`` (small: workers read their inputs, so the
            workspace must be visible to them at the same path).
        scheduler: ``tcp://HOST:PORT``, or a ``distributed.Client`` / cluster to use.
        fn: the per-job function ``fn(job, threads) -> stats``.
        on_done: ``on_done(name, stats)`` as views finish.
        retries: times a failed view is re-run before the run fails.
        threads: torch / numba threads per task (match the workers' ``--nthreads``).
    Returns:
        ``{name: stats}``.
    """
    try:
        from distributed import Client, as_completed
    except ImportError as exc:  # pragma: no cover - optional dependency
        from idnrefine.errors import IdnError

        raise IdnError("--scheduler needs dask distributed: pip install 'idnrefine[distributed]'") from exc
    from idnrefine.errors import IdnError

    own = not isinstance(scheduler, Client)
    client = Client(scheduler) if own else scheduler
    out: dict[str, dict] = {}
    try:
        futures = {client.submit(fn, job, threads, retries=retries, pure=False): job for job in jobs}
        for fut in as_completed(futures):
            job = futures[fut]
            try:
                stats = fut.result()
            except Exception as exc:
                raise IdnError(f"view {job.name} failed on the cluster after {retries} retries: {exc}") from exc
            out[job.name] = stats
            if on_done:
                on_done(job.name, stats)
    finally:
        if own:
            client.close()
    return out
