"""Never a silent wrong result: a resume checks what it resumes; inputs are validated before any
output is written; unusable views are named; names never leave the output folder (issue 13)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from idnrefine.cli import main
from idnrefine.io import colmap_dense
from helpers import tree_hash

FAST = ["--device", "cpu", "--iterations", "1", "--max-image-size", "64"]


@pytest.fixture
def ws(demo_workspace, tmp_path):
    src, _, _ = demo_workspace
    dst = tmp_path / "ws"
    shutil.copytree(src, dst)
    return dst


def _run(args: list[str]):
    return CliRunner().invoke(main, args)


def _one_error(r, expect: str) -> str:
    assert r.exit_code != 0, r.output
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    assert expect in lines[0], lines[0]
    assert "Traceback" not in r.output
    return lines[0]


def test_another_input_into_the_same_output_is_refused(ws, tmp_path):
    out = tmp_path / "out"
    assert _run(["colmap", str(ws), "-o", str(out), *FAST]).exit_code == 0
    other = tmp_path / "other"
    shutil.copytree(ws, other)
    before = tree_hash(out)
    _one_error(_run(["colmap", str(other), "-o", str(out), *FAST]), "--overwrite")
    assert tree_hash(out) == before  # nothing written into it
    # changed options are refused too, naming what differs
    line = _one_error(_run(["colmap", str(ws), "-o", str(out), "--device", "cpu", "--iterations", "2",
                            "--max-image-size", "64"]), "iterations")
    assert "another -o" in line
    # --overwrite replaces it; the summary then states the new options
    assert _run(["colmap", str(other), "-o", str(out), *FAST[:2], "--iterations", "2", "--overwrite"]).exit_code == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["options"]["run"]["solver"]["iterations"] == 2 and s["options"]["run"]["max_image_size"] is None


def test_changed_input_maps_are_redone(ws, tmp_path):
    out = tmp_path / "out"
    assert _run(["colmap", str(ws), "-o", str(out), *FAST]).exit_code == 0
    p = ws / "stereo" / "depth_maps" / "view_002.png.geometric.bin"
    d = colmap_dense.read_array(p)
    colmap_dense.write_array(p, (d * 1.01).astype(np.float32))
    r = _run(["colmap", str(ws), "-o", str(out), *FAST])
    assert r.exit_code == 0, r.output
    s = json.loads((out / "summary.json").read_text())
    assert s["refined"] == ["view_002.png"] and s["redone_changed"] == ["view_002.png"]
    assert "view_002.png: its input changed" in r.stderr


def test_a_foreign_folder_is_not_written_into(ws, tmp_path):
    out = tmp_path / "someones"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    _one_error(_run(["colmap", str(ws), "-o", str(out), *FAST]), "not an idnrefine output workspace")
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


def test_output_inside_the_input_is_refused(ws):
    before = tree_hash(ws)
    _one_error(_run(["colmap", str(ws), "-o", str(ws / "refined"), *FAST]), "inside the input")
    assert tree_hash(ws) == before


def test_a_second_concurrent_run_is_refused(ws, tmp_path):
    from idnrefine.io.workspace import OutputWorkspace
    from idnrefine.errors import IdnError

    out = OutputWorkspace(tmp_path / "out")
    with out.lock():
        with pytest.raises(IdnError, match="another idnrefine run"):
            with OutputWorkspace(tmp_path / "out").lock():
                pass
    with out.lock():  # released: a later run goes on
        pass


def test_one_missing_dense_map_falls_back_for_that_view_only(ws, tmp_path):
    (ws / "stereo" / "depth_maps" / "view_003.png.geometric.bin").unlink()
    out = tmp_path / "out"
    r = _run(["colmap", str(ws), "-o", str(out), *FAST])
    assert r.exit_code == 0, r.output
    assert "view_003.png: no dense depth map: refined from its SfM points" in r.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["input"]["kind"] == "mixed" and list(s["fallback"]) == ["view_003.png"]
    # the other views kept their dense input: coverage before is the dense maps', not the points'
    assert s["per_view"]["view_001.png"]["coverage_before"] > 0.5
    assert s["per_view"]["view_003.png"]["coverage_before"] < 0.05


def test_all_zero_depth_everywhere_without_points_fails(ws, tmp_path):
    import pycolmap

    for p in (ws / "stereo" / "depth_maps").glob("*.bin"):
        colmap_dense.write_array(p, np.zeros_like(colmap_dense.read_array(p)))
    rec = pycolmap.Reconstruction(str(ws / "sparse"))
    r = _run(["colmap", str(ws), "-o", str(tmp_path / "o1"), *FAST])
    # the SfM points still give every view depth: refined from them, each named
    assert r.exit_code == 0 and r.stderr.count("refined from its SfM points") >= 4, r.output
    _one_error(_run(["colmap", str(ws), "-o", str(tmp_path / "o3"), "--input", "dense", *FAST]), "valid depth")
    for pid in list(rec.point3D_ids()):
        rec.delete_point3D(pid)
    rec.write_binary(str(ws / "sparse"))
    _one_error(_run(["colmap", str(ws), "-o", str(tmp_path / "o2"), *FAST]), "points")


@pytest.mark.parametrize("value", [1e30, 1e-30])
def test_absurd_depths_are_dropped_and_never_set_the_png_scale(ws, tmp_path, value):
    p = ws / "stereo" / "depth_maps" / "view_001.png.geometric.bin"
    d = colmap_dense.read_array(p)
    rng = np.random.default_rng(0)
    bad = rng.random(d.shape) < 0.01
    d[bad] = value
    colmap_dense.write_array(p, d.astype(np.float32))
    out = tmp_path / "out"
    r = _run(["colmap", str(ws), "-o", str(out), *FAST])
    assert r.exit_code == 0, r.output
    s = json.loads((out / "summary.json").read_text())
    assert s["implausible"]["view_001.png"] == int(bad.sum())
    assert s["png_depth_scale"] >= 100  # the demo's depths are a few metres: millimetre-ish PNGs
    from idnrefine.io.maps import load_map

    for q in (out / "maps").glob("*.depth.png"):
        assert (load_map(q, kind="depth", depth_scale=s["png_depth_scale"]) > 0).mean() > 0.9, q.name
    from idnrefine.io.workspace import read_output_workspace

    v = read_output_workspace(out).view("view_001.png")
    assert np.nanmax(v.depth) < 100 and np.min(v.depth) > 0.01


def test_random_data_under_a_valid_header_is_one_clear_line_in_dense_mode(ws, tmp_path):
    p = ws / "stereo" / "depth_maps" / "view_001.png.geometric.bin"
    d = colmap_dense.read_array(p)
    noise = np.random.default_rng(1).integers(0, 2**32, d.size, dtype=np.uint64).astype(np.uint32).view(np.float32)
    colmap_dense.write_array(p, noise.reshape(d.shape))
    _one_error(_run(["colmap", str(ws), "-o", str(tmp_path / "o"), "--input", "dense", *FAST]),
               "view_001.png.geometric.bin")
    r = _run(["colmap", str(ws), "-o", str(tmp_path / "o2"), *FAST])
    assert r.exit_code == 0 and "view_001.png: view_001.png.geometric.bin" in r.stderr, r.output


def test_a_three_channel_depth_map_is_refused_before_anything_is_written(ws, tmp_path):
    p = ws / "stereo" / "depth_maps" / "view_002.png.geometric.bin"
    d = colmap_dense.read_array(p)
    colmap_dense.write_array(p, np.stack([d, d, d], -1))
    out = tmp_path / "out"
    _one_error(_run(["colmap", str(ws), "-o", str(out), "--input", "dense", *FAST]), "3 channels")
    assert not out.exists()


def test_image_names_that_climb_out_are_refused(ws, tmp_path):
    import pycolmap

    rec = pycolmap.Reconstruction(str(ws / "sparse"))
    im = next(iter(rec.images.values()))
    evil = "../../../../x.png"
    im.name = evil
    rec.write_binary(str(ws / "sparse"))
    out = tmp_path / "a" / "b" / "out"
    line = _one_error(_run(["colmap", str(ws), "-o", str(out), *FAST]), "../../../../x.png")
    assert "output folder" in line
    assert not (tmp_path / "x.png").exists() and not out.exists()


def test_safe_names():
    from idnrefine.errors import IdnError
    from idnrefine.io.names import inside, safe_name

    assert safe_name("cam0/./0001.jpg") == "cam0/0001.jpg"
    for bad in ("../a.png", "/etc/a.png", "a/../../b.png", "C:/x.png", "a\\..\\b.png", ""):
        with pytest.raises(IdnError):
            safe_name(bad)
    with pytest.raises(IdnError, match="outside"):
        inside(Path("/tmp/out"), Path("/tmp/out/../x"))


def test_bad_option_values_are_refused_before_anything_is_written(ws, tmp_path):
    out = tmp_path / "out"
    for args, flag in ((["--num-source-views", "0"], "--num-source-views"), (["--num-source-views", "-3"],
                        "--num-source-views"), (["--every", "0"], "--every"), (["--workers", "0"], "--workers")):
        _one_error(_run(["colmap", str(ws), "-o", str(out), *args]), flag)
        assert not out.exists()
