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


def init_worker(threads: int, parent_pid: int | None = None) -> None:
    """Process initialiser: bounded threads (torch, OpenMP, numba), passive OpenMP waiting, and
    death with the run (``parent_pid``: the process that started the pool).

    Must run before torch is imported in the process (it is, in a spawned worker).
    """
    global _THREADS
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
        os.environ.setdefault(var, str(threads))
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    _THREADS = threads
    if parent_pid is not None:
        die_with_parent(parent_pid)


#: how often a worker checks that its run is still alive (seconds)
ORPHAN_CHECK_S = 1.0


def die_with_parent(run_pid: int) -> None:
    """End this worker when the run that started it dies, even by ``kill -9`` (no cleanup runs there).

    Two ways, because either alone can miss:

    * Linux ``prctl(PR_SET_PDEATHSIG, SIGKILL)``: the kernel kills us when our parent exits. That
      parent is the run for ``spawn`` workers, but the fork server for ``forkserver`` ones, and the
      fork server outlives the run: every worker holds the write end of the pipe the server
      watches (so that workers may start processes too). The signal then fires only where the fork
      server itself dies.
    * a daemon thread that every :data:`ORPHAN_CHECK_S` checks that our parent is still the one we
      started with (an orphan is re-parented) and that the run itself is alive and no zombie
      (``psutil``, which also tells a reused pid by its start time). It deletes the temporary
      files of the writes in progress (:func:`idnrefine.io.atomic.remove_in_flight`) and
      calls ``os._exit``. This is what ends ``forkserver`` workers; once they are gone the fork server
      sees its pipe close and exits too. (The thread needs the GIL: a worker inside a numba
      kernel ends when the kernel returns, within a second at the sizes we run.)

    A worker killed so loses only the view it was computing: every file is written atomically.
    """
    import sys
    import threading

    if sys.platform.startswith("linux"):
        try:
            import ctypes
            import signal

            libc = ctypes.CDLL(None, use_errno=True)
            PR_SET_PDEATHSIG = 1
            libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):  # no prctl in this libc: the thread below still watches
            pass
    import psutil

    parent = os.getppid()
    try:
        run = psutil.Process(run_pid)
    except psutil.NoSuchProcess:  # it died before we got here
        os._exit(1)

    def alive() -> bool:
        try:
            return os.getppid() == parent and run.is_running() and run.status() != psutil.STATUS_ZOMBIE
        except psutil.Error:  # gone, or no longer ours to see: not the run we knew
            return False

    def watch() -> None:
        import time

        while alive():
            time.sleep(ORPHAN_CHECK_S)
        atomic = sys.modules.get("idnrefine.io.atomic")  # not loaded: nothing was being written
        if atomic is not None:
            atomic.remove_in_flight()
        os._exit(1)

    threading.Thread(target=watch, name="idnrefine-orphan-watch", daemon=True).start()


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
        IdnError: naming the first view that failed, its error as the cause (the views running
            finish, the others are cancelled).
    """
    import multiprocessing as mp
    from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait

    from idnrefine.errors import IdnError

    threads = threads or worker_threads(workers)
    method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
    out: dict[str, dict] = {}
    with ProcessPoolExecutor(
        max_workers=workers,
        mp_context=mp.get_context(method),
        initializer=init_worker,
        initargs=(threads, os.getpid()),
    ) as pool:
        futures = {pool.submit(fn, job, threads): job for job in jobs}
        pending = set(futures)
        try:
            while pending:
                done, pending = wait(pending, return_when=FIRST_EXCEPTION)
                for f in done:
                    job = futures[f]
                    exc = f.exception()
                    if exc is not None:  # the cause is kept: the CLI words an OSError behind it
                        raise IdnError(f"view {job.name} failed in a worker: {exc}") from exc
                    out[job.name] = f.result()
                    if on_done:
                        on_done(job.name, out[job.name])
        except BaseException:
            # an error or an interrupt (Ctrl-C, SIGTERM): views not started are dropped; the ones
            # running finish their (atomic) writes while the pool shuts down, and are still
            # reported, so that the caller records them as done (its manifest) and a rerun skips them
            for p in pending:
                p.cancel()
            pool.shutdown(wait=True)
            for f in pending:
                if f.done() and not f.cancelled() and f.exception() is None and futures[f].name not in out:
                    out[futures[f].name] = f.result()
                    if on_done:
                        try:
                            on_done(futures[f].name, out[futures[f].name])
                        except Exception:  # best effort while unwinding: the original error wins
                            pass
            raise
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
