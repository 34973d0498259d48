"""Many views: local worker processes and Dask give the serial results; failures retry; resume."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

from idnrefine.io import colmap_dense
from idnrefine.options import RUN_SOLVER, RunOptions
from idnrefine.parallel import worker_threads
from idnrefine.pipeline import run_colmap

VIEWS = ["view_001.png", "view_003.png"]


def _opts(iterations: int = 3, **kw) -> RunOptions:
    base = dict(device="cpu", max_image_size=160, images=tuple(VIEWS), num_source_views=2)
    return RunOptions(**{**base, **kw}, solver=dataclasses.replace(RUN_SOLVER, iterations=iterations))


def _depths(out: Path) -> dict[str, np.ndarray]:
    return {n: colmap_dense.read_array(out / "stereo" / "depth_maps" / f"{n}.geometric.bin") for n in VIEWS}


@pytest.fixture(scope="module")
def serial(demo_workspace, tmp_path_factory):
    ws, _, _ = demo_workspace
    out = tmp_path_factory.mktemp("serial")
    s = run_colmap(ws, out, _opts())
    assert s["refined"] == VIEWS
    return ws, _depths(out)


def _same(a: dict, b: dict) -> None:
    for name in VIEWS:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_worker_threads_share_the_cores():
    assert worker_threads(2, cores=2) == 1
    assert worker_threads(1, cores=16) == 16
    assert worker_threads(32, cores=8) == 1


def test_local_workers_equal_serial(serial, tmp_path):
    ws, ref = serial
    s = run_colmap(ws, tmp_path / "out", _opts(workers=2))
    assert s["refined"] == VIEWS
    _same(_depths(tmp_path / "out"), ref)


def test_resume_after_a_killed_run_redoes_only_the_unfinished_view(serial, tmp_path):
    """A run killed mid-view leaves no preview strip for it (written last, atomically)."""
    ws, ref = serial
    out = tmp_path / "out"
    run_colmap(ws, out, _opts())
    (out / "previews" / f"{VIEWS[1]}.png").unlink()
    s = run_colmap(ws, out, _opts(workers=2))
    assert s["already_done"] == [VIEWS[0]] and s["refined"] == [VIEWS[1]]
    assert sorted(s["per_view"]) == VIEWS  # the summary still describes both views
    _same(_depths(out), ref)


def _flaky(job, threads):
    """Fails the first attempt of every view (a marker file beside the output), then works."""
    from idnrefine.pipeline import run_job

    marker = Path(job.out) / f".attempted-{job.name}"
    if not marker.exists():
        marker.write_text("1")
        raise RuntimeError("simulated worker failure")
    return run_job(job, threads)


@pytest.fixture(scope="module")
def cluster():
    distributed = pytest.importorskip("distributed")
    import cloudpickle

    # the flaky task function lives in this test module, which workers cannot import
    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as c:
        yield c


def test_dask_equals_serial_and_retries_failed_views(serial, cluster, tmp_path):
    from distributed import Client

    from idnrefine import parallel
    from idnrefine.io.colmap import read_colmap
    from idnrefine.options import COLMAP_CONSISTENCY
    from idnrefine.pipeline import RunInput, ViewJob, process_view

    ws, ref = serial
    # the CLI path: an address string
    s = run_colmap(ws, tmp_path / "a", _opts(scheduler=cluster.scheduler_address))
    assert s["refined"] == VIEWS
    _same(_depths(tmp_path / "a"), ref)
    # a failing first attempt per view is retried
    first = run_colmap(ws, tmp_path / "b", _opts(iterations=1, max_image_size=32, images=(VIEWS[0],)))
    src = RunInput("colmap", str(ws), input=first["input"]["kind"])
    jobs = []
    for name in VIEWS:
        sources = tuple(n for n in ("view_000.png", "view_002.png", "view_004.png"))[:2]
        jobs.append(ViewJob(src, str(tmp_path / "b"), name, sources, first["png_depth_scale"], _opts(overwrite=True),
                            COLMAP_CONSISTENCY))
    with Client(cluster) as client:
        got = parallel.run_dask(jobs, client, _flaky, retries=1)
        assert sorted(got) == VIEWS
        for name in VIEWS:
            assert (tmp_path / "b" / f".attempted-{name}").exists()
        # without retries the failure surfaces, naming the view
        with pytest.raises(Exception, match="failed on the cluster"):
            parallel.run_dask([dataclasses.replace(jobs[0], out=str(tmp_path / "c"))], client, _flaky, retries=0)
    # the per-view function is the same in-process
    scene = read_colmap(ws, input=first["input"]["kind"], images=[VIEWS[0], *jobs[0].sources])
    assert process_view(jobs[0], scene)["processed_size"] == got[VIEWS[0]]["processed_size"]


def test_cli_workers_and_max_memory(serial, tmp_path):
    from click.testing import CliRunner

    from idnrefine.cli import _memory, main

    assert _memory("4G", 1) == 4 * 2**30 and _memory("4GB", 2) == 4 * 2**30 and _memory(None, 2) is None
    assert 0 < _memory("auto", 2) < _memory("auto", 1)
    ws, ref = serial
    args = ["colmap", str(ws), "-o", str(tmp_path / "o"), "--device", "cpu", "--iterations", "3",
            "--max-image-size", "160", "--num-source-views", "2", "--workers", "2", "--max-memory", "1G"]
    for v in VIEWS:
        args += ["--images", v]
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 0, r.output
    _same(_depths(tmp_path / "o"), ref)  # views this small are not tiled: same maps
    bad = CliRunner().invoke(main, ["colmap", str(ws), "-o", str(tmp_path / "p"), "--max-memory", "lots"])
    assert bad.exit_code == 2 and "--max-memory" in bad.output
