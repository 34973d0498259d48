"""Issue 13, never a silent wrong result: faults of the machine and of the user's files end in one
line of ours (``error: PATH: ...`` / ``interrupted: ...``), exit non-zero, leave the input as it
was and the output either complete or resumable, never half-written.

The disk faults use tiny tmpfs mounts (a read-only folder cannot be made by chmod: these tests run
as root, who writes anyway); where ``mount`` is not permitted they skip, saying so. Signals and
``kill -9`` run the real CLI in a subprocess.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from helpers import tree_hash

from idnrefine.cli import BOTH_COMPILE_NOTICE, COMPILE_NOTICE, PATCHMATCH_COMPILE_NOTICE, main

ROOT = Path(__file__).resolve().parents[1]
#: small settings: 64 px working size, one iteration, CPU
SMALL = ["--iterations", "1", "--max-image-size", "64", "--device", "cpu"]
#: the names atomic writes use while a file is incomplete (idnrefine/io/atomic.py), and the
#: temporary folder of the sparse model (io/workspace.py)
TEMPORARY = re.compile(r"^\..*\.tmp|^\.sparse\.")


# ------------------------------------------------------------------------------------ helpers


@pytest.fixture
def workspace(demo_workspace, tmp_path) -> Path:
    """A copy of the demo's COLMAP workspace (5 views, 320x240), to break or to watch."""
    dst = tmp_path / "ws"
    shutil.copytree(demo_workspace[0], dst)
    return dst


@pytest.fixture(scope="module")
def refined(demo_workspace, tmp_path_factory) -> Path:
    """A small output workspace of ``idnrefine colmap`` (read only: copy it to change it)."""
    import torch

    out = tmp_path_factory.mktemp("faults") / "refined"
    n = torch.get_num_threads()
    torch.set_num_threads(1)  # 2 shared cores: one thread is faster (conftest.one_torch_thread)
    try:
        r = CliRunner().invoke(main, ["colmap", str(demo_workspace[0]), "-o", str(out), *SMALL])
    finally:
        torch.set_num_threads(n)
    assert r.exit_code == 0, r.output
    return out


def _lines(stderr: str) -> list[str]:
    """stderr's lines without the one-time compile notices (a fresh install prints one first)."""
    notices = (COMPILE_NOTICE, PATCHMATCH_COMPILE_NOTICE, BOTH_COMPILE_NOTICE)
    return [ln for ln in stderr.splitlines() if ln.strip() and ln not in notices]


def _one_line(stderr: str, start: str, *expect: str) -> str:
    lines = _lines(stderr)
    assert len(lines) == 1, stderr
    assert lines[0].startswith(start), lines[0]
    assert "Traceback" not in stderr
    for e in expect:
        assert e in lines[0], (e, lines[0])
    return lines[0]


def _fails(args: list[str], inputs: list[Path], *expect: str, code: int = 2) -> str:
    """Run the CLI in-process: exit ``code``, one ``error:`` line with ``expect``, inputs unchanged."""
    before = [tree_hash(p) for p in inputs]
    r = CliRunner().invoke(main, args)
    assert r.exit_code == code, (r.exit_code, r.output, r.exception)
    assert r.exception is None or isinstance(r.exception, SystemExit), r.exception
    line = _one_line(r.stderr, "error: ", *expect)
    assert [tree_hash(p) for p in inputs] == before
    return line


def _temporaries(root: Path) -> list[Path]:
    return [p for p in Path(root).rglob("*") if TEMPORARY.match(p.name)] if Path(root).exists() else []


def _views_complete(out: Path, names: list[str], *, started: bool = False) -> None:
    """Every view marked done (its preview strip, written last) has its three maps, and every map
    reads in full. ``started``: so has every view with any file in ``previews/`` (a run that was
    let finish its writes, e.g. interrupted by a signal)."""
    from idnrefine.io.colmap_dense import read_array

    for name in names:
        marks = list((out / "previews").glob(f"{name}*")) if started else [out / "previews" / f"{name}.png"]
        if any(p.is_file() for p in marks):
            for sub, suffix in (("depth_maps", ".geometric.bin"), ("normal_maps", ".geometric.bin"),
                                ("confidence_maps", ".bin")):
                assert (out / "stereo" / sub / f"{name}{suffix}").is_file(), (name, sub)
    for p in (out / "stereo").rglob("*.bin") if (out / "stereo").is_dir() else []:
        assert read_array(p).shape[:2] == (240, 320), p  # truncated files do not read


@contextlib.contextmanager
def _tmpfs(path: Path, options: str) -> Iterator[Path]:
    """A tmpfs mounted at ``path`` for the test (skipped where mounting is not permitted)."""
    path.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root or CAP_SYS_ADMIN): {r.stderr.strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


def _env() -> dict[str, str]:
    """The subprocess's environment: this checkout first on the path."""
    path = os.environ.get("PYTHONPATH", "")
    return {**os.environ, "PYTHONPATH": str(ROOT) + (os.pathsep + path if path else "")}


#: every CLI subprocess a test started; killed with its process group when the test ends, so a
#: test that fails (or a run that hangs) never leaves a process behind to slow the rest of the suite
_CHILDREN: list[subprocess.Popen] = []


def _start(args: list[str]) -> subprocess.Popen:
    """The CLI in a subprocess of its own process group, its stacks dumped on SIGABRT (faulthandler)."""
    p = subprocess.Popen([sys.executable, "-m", "idnrefine.cli", *args], env={**_env(), "PYTHONFAULTHANDLER": "1"},
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    _CHILDREN.append(p)
    return p


@pytest.fixture(autouse=True)
def _no_child_outlives_its_test() -> Iterator[None]:
    yield
    while _CHILDREN:
        p = _CHILDREN.pop()
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(p.pid, signal.SIGKILL)  # the run and whatever it started (workers, fork server)
        with contextlib.suppress(subprocess.TimeoutExpired):
            p.communicate(timeout=30)


def _communicate(p: subprocess.Popen, timeout: float) -> tuple[str, str]:
    """``p.communicate(timeout)``; a run still going then fails the test with its Python stacks."""
    try:
        return p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.send_signal(signal.SIGABRT)  # faulthandler prints every thread's stack, then it dies
        _, err = p.communicate(timeout=60)
        pytest.fail(f"the run did not end within {timeout} s; its stacks:\n{err[-6000:]}")


def _wait_for(check, timeout: float, what: str, proc: subprocess.Popen | None = None) -> None:
    t0 = time.monotonic()
    while not check():
        if proc is not None and proc.poll() is not None:
            pytest.fail(f"the run ended (exit {proc.returncode}) before {what}: {proc.stderr.read()}")
        if time.monotonic() - t0 > timeout:
            pytest.fail(f"no {what} after {timeout} s")
        time.sleep(0.05)


def _maps(out: Path) -> dict[str, bytes]:
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted((out / "stereo").rglob("*.bin"))}


# ------------------------------------------------------------- 1. every OS error is one line


def test_read_only_output_folder(workspace, tmp_path, one_torch_thread):
    """An existing output folder on a read-only mount, and one to be made there: the line names
    the folder that could not be written, with the OS's reason."""
    with _tmpfs(tmp_path / "ro", "size=1m") as ro:
        (ro / "out").mkdir()
        subprocess.run(["mount", "-o", "remount,ro", str(ro)], check=True)
        line = _fails(["colmap", str(workspace), "-o", str(ro / "out"), *SMALL], [workspace],
                      "Read-only file system")
        # the first file the run makes in it (its lock, or images/ before the run lock existed)
        assert re.fullmatch(rf"error: {re.escape(str(ro / 'out'))}/[^/ ]+: Read-only file system", line), line
        _fails(["colmap", str(workspace), "-o", str(ro / "new"), *SMALL], [workspace],
               f"error: {ro / 'new'}: Read-only file system")
        assert not (ro / "new").exists() and list((ro / "out").iterdir()) == []


def test_output_whose_parent_is_a_file(workspace, tmp_path, one_torch_thread):
    (tmp_path / "file").write_text("not a folder")
    line = _fails(["colmap", str(workspace), "-o", str(tmp_path / "file" / "out"), *SMALL], [workspace],
                  f"{tmp_path / 'file' / 'out'}: Not a directory")
    assert line.endswith(f"({tmp_path / 'file'} is a file)"), line


@pytest.mark.parametrize("size", ["200k", "1m"])
def test_disk_full(workspace, tmp_path, size, one_torch_thread):
    """200k fills up while the images are copied (main thread), 1m while the first view's maps are
    written (the background writer): one line "No space left" naming the file, no temporary file
    left, nothing half-written (the images copied are the input's bytes, every map reads in full)."""
    with _tmpfs(tmp_path / "full", f"size={size}") as full:
        out = full / "out"
        line = _fails(["colmap", str(workspace), "-o", str(out), *SMALL], [workspace], "No space left on device")
        assert re.match(rf"error: {re.escape(str(out))}/\S+: No space left on device$", line), line
        assert _temporaries(out) == []
        for p in (out / "images").iterdir():
            assert p.read_bytes() == (workspace / "images" / p.name).read_bytes(), p
        if size == "1m":
            assert "stereo" in line or "maps" in line or "previews" in line, line  # past the images
        names = sorted(p.name for p in (workspace / "images").iterdir())
        _views_complete(out, names)


@pytest.mark.slow
def test_disk_full_in_a_worker(workspace, tmp_path):
    """The same with --workers 2: the worker's OSError, the cause of the IdnError naming the view
    that the pool re-raises, is still one line ``PATH: No space left on device``."""
    with _tmpfs(tmp_path / "full", "size=1m") as full:
        out = full / "out"
        before = tree_hash(workspace)
        p = _start(["colmap", str(workspace), "-o", str(out), *SMALL, "--workers", "2"])
        _, err = _communicate(p, 300)
        assert p.returncode == 2, err
        _one_line(err, f"error: {out}/", "No space left on device")
        assert tree_hash(workspace) == before and _temporaries(out) == []


def test_fuse_into_a_read_only_place(refined, tmp_path):
    with _tmpfs(tmp_path / "ro", "size=64k,ro") as ro:
        _fails(["fuse", str(refined), "-o", str(ro / "mesh.ply"), "--device", "cpu"], [refined],
               f"error: {ro / 'mesh.ply'}: Read-only file system")


def test_os_errors_name_the_target_not_the_temporary(tmp_path):
    """Library level: atomic writes name the file asked for, and leave no temporary behind."""
    from idnrefine.io.atomic import write_atomic

    def fail(p: Path) -> None:
        raise OSError(28, "No space left on device")  # as a full disk raises it from write()

    with pytest.raises(OSError, match="No space left") as e:
        write_atomic(tmp_path / "a.bin", fail)
    assert e.value.filename == str(tmp_path / "a.bin") and list(tmp_path.iterdir()) == []

    def other(p: Path) -> None:
        open(tmp_path / "missing" / "x")  # an error about another file stays about that file

    with pytest.raises(FileNotFoundError) as e:
        write_atomic(tmp_path / "b.bin", other)
    assert e.value.filename == str(tmp_path / "missing" / "x") and list(tmp_path.iterdir()) == []


def test_cli_words_an_os_error_behind_a_wrapper():
    """The IdnError a worker's failure is re-raised as keeps the OSError as its cause: the CLI
    prints the OS error's file and reason, not the wrapper's repr of it."""
    from idnrefine.cli import describe_os_error, os_error_of
    from idnrefine.errors import IdnError

    disk = OSError(28, "No space left on device", "/out/stereo/depth_maps/a.bin")
    try:
        raise IdnError(f"view a failed in a worker: {disk}") from disk
    except IdnError as e:
        wrapped = e
    assert os_error_of(wrapped.__cause__) is disk and os_error_of(ValueError("bug")) is None
    assert describe_os_error(disk) == "/out/stereo/depth_maps/a.bin: No space left on device"
    assert describe_os_error(OSError(5, "Input/output error")) == "Input/output error"


# --------------------------------------------------------------------- 2. SIGTERM like SIGINT


@pytest.mark.slow
def test_sigterm_exits_like_sigint(workspace, tmp_path):
    """SIGTERM after the first view: exit 143 (128 + SIGTERM), one ``interrupted:`` line naming the
    output, no C stack dump, no temporary file, every started view complete; the rerun resumes
    and its maps equal an uninterrupted run's, byte for byte."""
    out, ref = tmp_path / "out", tmp_path / "ref"
    args = ["--iterations", "5", "--device", "cpu"]  # full size: ~1.5 s a view after the first
    before = tree_hash(workspace)
    p = _start(["colmap", str(workspace), "-o", str(out), *args])
    _wait_for(lambda: (out / "previews").is_dir() and any((out / "previews").iterdir()), 300, "preview", p)
    p.send_signal(signal.SIGTERM)
    _, err = _communicate(p, 120)
    assert p.returncode == 143, (p.returncode, err)
    _one_line(err, "interrupted: ", f"finished outputs are kept in {out}; rerun to resume")
    assert "Aborted" not in err and "SIGTERM" not in err
    assert tree_hash(workspace) == before and _temporaries(out) == []
    names = sorted(p.name for p in (workspace / "images").iterdir())
    _views_complete(out, names, started=True)
    done = [n for n in names if (out / "previews" / f"{n}.png").is_file()]
    assert 1 <= len(done) < len(names), done  # interrupted part way

    runs = {}
    for target in (out, ref):  # resume, and the uninterrupted reference
        runs[target] = subprocess.run([sys.executable, "-m", "idnrefine.cli", "colmap", str(workspace), "-o",
                                       str(target), *args], env=_env(), cwd=ROOT, capture_output=True, text=True,
                                      timeout=300)
        assert runs[target].returncode == 0, runs[target].stderr
    # the view whose write the interrupt let finish is recorded as done (the runner settles the
    # write in flight before it unwinds): the rerun skips every complete view, redoes none
    assert f"{len(names)} views (" in runs[out].stdout, runs[out].stdout
    assert "redone" not in runs[out].stderr, runs[out].stderr
    s = json.loads((out / "summary.json").read_text())
    assert len(s["already_done"]) == len(names) - len(s["refined"]) and not s["redone_changed"]
    assert _maps(out) == _maps(ref) and len(_maps(ref)) == 3 * len(names)


def test_sigterm_while_pycolmap_loads_waits_for_our_handler(tmp_path):
    """A SIGTERM sent while the CLI imports pycolmap (before its handler can be set, glog's would
    print a C stack) is held blocked and then handled as ours: exit 143, one ``interrupted:`` line."""
    script = (
        "import builtins, os, signal, sys\n"
        "import idnrefine.cli as cli\n"
        "real = builtins.__import__\n"
        "def hook(name, *a, **k):\n"
        "    if name == 'pycolmap':\n"
        "        os.kill(os.getpid(), signal.SIGTERM)\n"
        "    return real(name, *a, **k)\n"
        "builtins.__import__ = hook\n"
        f"sys.argv = ['idnrefine', 'colmap', {str(tmp_path / 'nope')!r}, '-o', {str(tmp_path / 'out')!r}]\n"
        "cli.main()\n"
    )
    r = subprocess.run([sys.executable, "-c", script], env=_env(), cwd=ROOT, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 143, (r.returncode, r.stderr)
    _one_line(r.stderr, "interrupted: ", "rerun to resume")


def test_sigterm_handler_is_restored(workspace, tmp_path, one_torch_thread):
    """In-process (CliRunner), the CLI's SIGTERM handler is the command's only: the host's returns."""
    before = signal.getsignal(signal.SIGTERM)
    r = CliRunner().invoke(main, ["colmap", str(tmp_path / "nope"), "-o", str(tmp_path / "out")])
    assert r.exit_code == 2
    assert signal.getsignal(signal.SIGTERM) in (before, signal.SIG_DFL)


# ------------------------------------------------------------ 3. kill -9 leaves no workers


@pytest.mark.slow
def test_kill_9_leaves_no_worker_processes(workspace, tmp_path):
    """``kill -9`` of a ``--workers 2`` run while the workers are busy: within a few seconds every
    process it started (fork server, workers, resource tracker) is gone; no temporary file stays."""
    import psutil

    out = tmp_path / "out"
    p = _start(["colmap", str(workspace), "-o", str(out), *SMALL, "--workers", "2"])
    main_proc = psutil.Process(p.pid)

    def workers() -> list[psutil.Process]:
        try:
            return [c for c in main_proc.children(recursive=True) if c.ppid() != p.pid]  # forkserver's children
        except psutil.Error:
            return []

    def busy() -> bool:  # both workers have a job (they import torch to unpickle it)
        try:
            ws = workers()
            return len(ws) == 2 and all(w.cpu_times().user > 1.0 for w in ws)
        except psutil.Error:
            return False

    _wait_for(busy, 180, "two busy workers", p)
    family = main_proc.children(recursive=True)
    assert len(family) >= 3, family  # fork server + 2 workers (+ resource tracker)
    p.kill()
    p.communicate(timeout=30)

    def running(q: psutil.Process) -> bool:
        try:
            return q.is_running() and q.status() != psutil.STATUS_ZOMBIE
        except psutil.Error:
            return False

    t0 = time.monotonic()
    while any(running(q) for q in family) and time.monotonic() - t0 < 10:
        time.sleep(0.1)
    left = [(q.pid, " ".join(q.cmdline())[:80]) for q in family if running(q)]
    for q in family:  # never leave them to the next test
        with contextlib.suppress(psutil.Error):
            q.kill()
    assert not left, left
    assert time.monotonic() - t0 < 5
    assert _temporaries(out) == []
    _views_complete(out, sorted(q.name for q in (workspace / "images").iterdir()))


# ---------------------------------------------------------- 4. a voxel size that cannot fit


def test_voxel_size_that_would_exhaust_memory_is_refused(refined, tmp_path):
    t0 = time.monotonic()
    line = _fails(["fuse", str(refined), "-o", str(tmp_path / "m.ply"), "--voxel-size", "1e-6", "--device", "cpu"],
                  [refined], "--voxel-size 1e-06 would need about ", "GB of voxel blocks (available ",
                  "GB); use --voxel-size >= ")
    assert time.monotonic() - t0 < 5, "refused before open3d integrates anything"
    assert str(refined) in line and not (tmp_path / "m.ply").exists()
    # the default still fuses
    r = CliRunner().invoke(main, ["fuse", str(refined), "-o", str(tmp_path / "m.ply"), "--device", "cpu"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "m.ply").stat().st_size > 1000


def test_voxel_estimate_and_the_size_it_suggests(refined, monkeypatch):
    """With 1 GB available the suggested voxel size passes and 0.9 x it does not; the estimate
    is within 2x of the blocks open3d activates at the default voxel size (measured: 304 vs 338)."""
    from idnrefine.errors import IdnError
    from idnrefine.fusion import tsdf
    from idnrefine.io.workspace import read_output_workspace

    scene = read_output_workspace(refined)
    monkeypatch.setattr(tsdf, "_available_bytes", lambda device: 1e9)
    with pytest.raises(IdnError, match=r"use --voxel-size >= (\S+)$") as e:
        tsdf.choose_params(scene, voxel_size=1e-4, device="cpu")
    fits = float(re.search(r">= (\S+)$", str(e.value)).group(1))
    tsdf.choose_params(scene, voxel_size=fits, device="cpu")
    with pytest.raises(IdnError, match="would need about"):
        tsdf.choose_params(scene, voxel_size=0.9 * fits, device="cpu")

    p = tsdf.choose_params(scene, device="cpu")
    area = tsdf.surface_area(scene, p.max_depth, p.min_confidence)
    blocks = tsdf.estimate_block_bytes(area, p.voxel_size, p.trunc_voxels) / tsdf.BLOCK_BYTES
    import open3d as o3d
    import open3d.core as o3c

    grid = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"), attr_dtypes=(o3c.float32,) * 3,
        attr_channels=(o3c.SizeVector([1]), o3c.SizeVector([1]), o3c.SizeVector([3])),
        voxel_size=p.voxel_size, block_resolution=16, block_count=4096, device=o3c.Device("CPU:0"))
    for v in scene.views:
        d = np.where(np.isfinite(v.depth) & (v.depth > 0), v.depth, 0).astype(np.float32)
        coords = grid.compute_unique_block_coordinates(
            o3d.t.geometry.Image(o3c.Tensor(d)), o3c.Tensor(np.asarray(v.K, np.float64)),
            o3c.Tensor(np.asarray(v.cam_from_world, np.float64)), 1.0, p.max_depth, p.trunc_voxels)
        grid.hashmap().activate(coords)
    actual = grid.hashmap().size()
    assert 0.5 * actual < blocks < 2 * actual, (blocks, actual)


# ---------------------------------------------------------------------- 5. umask

def test_outputs_honour_the_umask(workspace, tmp_path, one_torch_thread):
    from idnrefine.io.atomic import current_umask, write_bytes_atomic

    old = os.umask(0o022)
    try:
        assert current_umask() == 0o022 and current_umask() == 0o022  # read, not changed
        r = CliRunner().invoke(main, ["colmap", str(workspace), "-o", str(tmp_path / "out"), *SMALL])
        assert r.exit_code == 0, r.output
        modes = {p.relative_to(tmp_path): p.stat().st_mode & 0o777 for p in (tmp_path / "out").rglob("*")}
        files = {p: m for p, m in modes.items() if (tmp_path / p).is_file()}
        assert files and set(files.values()) == {0o644}, {str(p): oct(m) for p, m in files.items() if m != 0o644}
        assert {m for p, m in modes.items() if p not in files} == {0o755}
        os.umask(0o027)
        assert write_bytes_atomic(tmp_path / "x.bin", b"1").stat().st_mode & 0o777 == 0o640
    finally:
        os.umask(old)


# ------------------------------------------------------------------------ 6. wording


def test_size_mismatch_names_both_sides(workspace, tmp_path, one_torch_thread):
    import cv2

    from idnrefine.io.colmap_dense import write_array

    dm = workspace / "stereo" / "depth_maps" / "view_001.png.geometric.bin"
    write_array(dm, np.ones((120, 160), np.float32))
    _fails(["colmap", str(workspace), "-o", str(tmp_path / "out"), "--input", "dense", *SMALL], [workspace],
           f"error: {dm}: depth map is 160x120 (WxH) but its image is 320x240")
    img = workspace / "images" / "view_002.png"
    cv2.imwrite(str(img), np.zeros((120, 160, 3), np.uint8))
    line = _fails(["colmap", str(workspace), "-o", str(tmp_path / "out"), *SMALL], [workspace],
                  f"error: {img}: image is 160x120 (WxH) but its camera (id ")
    assert line.endswith(") in the model is 320x240"), line
    assert not (tmp_path / "out").exists()


def _deepvideomvs(folder: Path, views) -> None:
    """A DeepVideoMVS folder: images/, K.txt, poses.txt (camera-to-world, 16 numbers a line)."""
    import cv2

    (folder / "images").mkdir(parents=True)
    for v in views:
        cv2.imwrite(str(folder / "images" / v.name), v.image[..., ::-1])
    np.savetxt(folder / "K.txt", views[0].K)
    np.savetxt(folder / "poses.txt", np.stack([np.linalg.inv(v.cam_from_world).ravel() for v in views]))


def test_malformed_pose_files_are_one_line_of_ours(tmp_path, synthetic_plane_scene):
    """No numpy words (``could not convert``, ``cannot reshape``, ``number of columns``): the file,
    the line and what was expected."""
    import json

    from idnrefine.errors import IdnError
    from idnrefine.io.posed import read_posed, write_idn_folder

    views = synthetic_plane_scene(n_views=3).views
    folder = tmp_path / "dvm"
    _deepvideomvs(folder, views)
    assert len(read_posed(folder).views) == 3
    poses = folder / "poses.txt"
    good = poses.read_text().splitlines()
    numpy_words = ("could not convert", "cannot reshape", "number of columns", "ValueError", "float64")

    def message(lines: list[str], path: Path = poses) -> str:
        path.write_text("\n".join(lines) + "\n")
        with pytest.raises(IdnError) as e:
            read_posed(folder)
        text = str(e.value)
        assert "\n" not in text and text.startswith(f"{path}: ") and not any(w in text for w in numpy_words), text
        return text

    bad = good[1].split()
    assert message([good[0], " ".join(["abc", *bad[1:]]), good[2]]).endswith("line 2: 'abc' is not a number")
    assert message([good[0], good[1], " ".join(good[2].split()[:15])]).endswith(
        "line 3: expected 16 numbers (a 4x4 camera-to-world pose), found 15")
    assert message([good[0], "", "# a comment", good[1]]).endswith(
        "expected 3 lines of 16 numbers (one per image), found 2 lines")
    scaled = " ".join(str(2 * float(x)) if i < 11 and i % 4 != 3 else x for i, x in enumerate(good[0].split()))
    assert re.search(r"line 1 \(000.png\): pose rotation has determinant 8.000, expected 1 \(a camera-to-world",
                     message([scaled, good[1], good[2]]))
    poses.write_text("\n".join(good) + "\n")
    k = folder / "K.txt"
    kk = k.read_text().splitlines()
    assert message([kk[0], kk[1], " ".join(kk[2].split()[:2])], k).endswith(
        "expected a 3x3 matrix (9 numbers), found 8 numbers on 3 lines")
    assert message([kk[0], "0 1,5 23.5", kk[2]], k).endswith("line 2: '1,5' is not a number")
    k.write_text("\n".join(kk) + "\n")

    idn = write_idn_folder(tmp_path / "idn", views)
    doc = json.loads((idn / "cameras.json").read_text())
    doc["frames"][1]["K"] = [[60, 0, 31.5], [0, 60, 23.5], [0, 0]]
    (idn / "cameras.json").write_text(json.dumps(doc))
    with pytest.raises(IdnError) as e:
        read_posed(idn)
    assert re.fullmatch(rf"{re.escape(str(idn / 'cameras.json'))}: frame '001.png': \"K\" must be 3x3 numbers, "
                        r"found \S+.*", str(e.value)), str(e.value)
    assert not any(w in str(e.value) for w in numpy_words), str(e.value)

    # and through the CLI: one line, nothing written
    poses.write_text("\n".join([good[0], "1 2 3", good[2]]) + "\n")
    _fails(["mvs", str(folder), "-o", str(tmp_path / "out"), "--device", "cpu"], [folder],
           f"error: {poses}: line 2: expected 16 numbers")
    assert not (tmp_path / "out").exists()


def test_eval_writes_json_only_into_its_own_outputs(refined, demo_workspace, tmp_path):
    ws, gt, _ = demo_workspace
    own = tmp_path / "own"
    shutil.copytree(refined, own)
    r = CliRunner().invoke(main, ["eval", str(own), str(gt)])
    assert r.exit_code == 0, r.output
    assert (own / "eval.json").is_file() and r.output.splitlines()[-1] == f"5 views matched; json: {own}/eval.json"

    # someone's COLMAP workspace read as a prediction: nothing is written into it
    theirs = tmp_path / "theirs"
    shutil.copytree(ws, theirs)
    before = tree_hash(theirs)
    r = CliRunner().invoke(main, ["eval", str(theirs), str(gt)])
    assert r.exit_code == 0, r.output
    assert tree_hash(theirs) == before
    assert r.output.splitlines()[-1] == (f"5 views matched; no json written ({theirs} is not an output workspace "
                                         "of idnrefine colmap/refine/mvs; use --json PATH)")
    r = CliRunner().invoke(main, ["eval", str(theirs), str(gt), "--json", str(tmp_path / "e.json")])
    assert r.exit_code == 0 and (tmp_path / "e.json").is_file() and tree_hash(theirs) == before
    assert r.output.splitlines()[-1] == f"5 views matched; json: {tmp_path / 'e.json'}"


def test_kernels_cached_reads_numbas_index(monkeypatch):
    from idnrefine.solver import fast

    kernels = (fast._affinity_nb, fast._d_nb, fast._n_nb, fast._fit_at_nb, fast._upsample_nb, fast._downsample_nb,
               fast._clean_nb, fast._totals_nb, fast._finish_nb)
    assert isinstance(fast.kernels_cached(), bool)
    for k in kernels:  # what numba's own index says, per kernel
        monkeypatch.setattr(k._cache._cache_file, "_load_index", lambda: {("sig",): "x.1.nbc"})
    assert fast.kernels_cached() is True
    monkeypatch.setattr(kernels[4]._cache._cache_file, "_load_index", lambda: {})  # stale or absent
    assert fast.kernels_cached() is False
    monkeypatch.setenv("IDNREFINE_NO_NUMBA", "1")  # nothing to compile
    assert fast.kernels_cached() is True


@pytest.mark.parametrize("cached", [False, True])
def test_compile_notice_before_the_solver(workspace, tmp_path, monkeypatch, cached, one_torch_thread):
    from idnrefine.solver import fast

    monkeypatch.setattr(fast, "kernels_cached", lambda: cached)
    r = CliRunner().invoke(main, ["colmap", str(workspace), "-o", str(tmp_path / "out"), *SMALL])
    assert r.exit_code == 0, r.output
    assert (COMPILE_NOTICE in r.stderr.splitlines()) is not cached, r.stderr
    assert r.stderr.count(COMPILE_NOTICE) <= 1
    # an error found before the solver runs is still one line alone
    r = CliRunner().invoke(main, ["colmap", str(tmp_path / "nope"), "-o", str(tmp_path / "o2"), *SMALL])
    assert r.exit_code == 2 and len(r.stderr.splitlines()) == 1, r.stderr


def test_compile_notice_names_patchmatchs_kernels_for_mvs(monkeypatch):
    """``mvs`` with PatchMatch compiles its kernels too (~20 s on a fresh install): the notice says
    which kernels; a CUDA run or the plane sweep compiles none of PatchMatch's."""
    from idnrefine import cli
    from idnrefine.mvs import patchmatch
    from idnrefine.options import MvsOptions
    from idnrefine.solver import fast

    assert isinstance(patchmatch.kernels_cached(), bool)
    pm_opts, sweep = MvsOptions(predictor="patchmatch"), MvsOptions(predictor="planesweep")
    for solver_cached, pm_cached, want in (
        (True, True, None),
        (False, True, COMPILE_NOTICE),
        (True, False, PATCHMATCH_COMPILE_NOTICE),
        (False, False, BOTH_COMPILE_NOTICE),
    ):
        monkeypatch.setattr(fast, "kernels_cached", lambda *a, c=solver_cached: c)
        monkeypatch.setattr(patchmatch, "kernels_cached", lambda c=pm_cached: c)
        assert cli._compile_notice("cpu", pm_opts) == want
        assert cli._compile_notice("cpu", sweep) == (None if solver_cached else COMPILE_NOTICE)
        assert cli._compile_notice("cpu") == (None if solver_cached else COMPILE_NOTICE)  # colmap, refine


def test_cv2_png_encoding_survives_the_clis_imports():
    """Importing pycolmap before cv2 made cv2's PNG encoder abort (free(): invalid pointer) in a
    fresh virtual environment; the CLI imports them in the order that works. In a subprocess: an
    abort would take pytest down."""
    code = (
        "import threading, click\n"
        "from idnrefine import cli\n"
        "cli._catch_sigterm(click.Context(cli.main))\n"
        "import cv2, numpy as np\n"
        "def enc():\n"
        "    for _ in range(10):\n"
        "        cv2.imencode('.png', (np.random.rand(64, 64) * 65535).astype(np.uint16))\n"
        "t = threading.Thread(target=enc); t.start(); t.join(); enc(); print('ok')\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-2000:]
