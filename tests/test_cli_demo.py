"""End to end through the CLI on the demo scene: demo, colmap (resume / overwrite), fuse, eval."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner

from idnrefine.cli import main

pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("one_torch_thread")]


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        root = tmp_path_factory.mktemp("cli-demo") / "demo"
        r = CliRunner().invoke(main, ["demo", "-o", str(root), "--device", "cpu"])
    finally:
        torch.set_num_threads(n)
    return root, r


def test_demo_refines_fuses_and_evaluates(demo_run):
    root, r = demo_run
    assert r.exit_code == 0, r.output
    s = json.loads((root / "demo.json").read_text())
    ev = s["eval"]
    assert ev["refined"]["completeness"] == 1.0 and ev["input"]["completeness"] < 0.95
    assert ev["refined"]["abs_rel"] < ev["input"]["abs_rel"]
    assert ev["refined@input"]["abs_rel"] < 0.6 * ev["input"]["abs_rel"]
    assert ev["refined"]["rmse"] < ev["input"]["rmse"]
    assert s["refine"]["coverage_after"] == 1.0
    refined = root / "refined"
    summary = json.loads((refined / "summary.json").read_text())
    assert len(summary["per_view"]) == 5
    for name in summary["per_view"]:
        assert (refined / "previews" / f"{name}.png").is_file()
        assert (refined / "stereo" / "depth_maps" / f"{name}.geometric.bin").is_file()
    assert s["fusion"]["vertices"] > 1000 and Path(s["mesh"]).is_file()
    for word in ("AbsRel", "refined", "previews", "mesh"):
        assert word in r.output


def test_colmap_resumes_and_overwrites(demo_run, tmp_path):
    root, _ = demo_run
    ws, out = root / "colmap", root / "refined"
    first = (out / "stereo" / "depth_maps" / "view_000.png.geometric.bin").stat().st_mtime_ns
    r = CliRunner().invoke(main, ["colmap", str(ws), "-o", str(out), "--device", "cpu"])
    assert r.exit_code == 0, r.output
    s = json.loads((out / "summary.json").read_text())
    assert s["refined"] == [] and len(s["already_done"]) == 5 and "5 already done" in r.output
    assert len(s["per_view"]) == 5 and s["coverage_after"] == 1.0  # earlier stats are kept
    assert (out / "stereo" / "depth_maps" / "view_000.png.geometric.bin").stat().st_mtime_ns == first

    r = CliRunner().invoke(main, ["colmap", str(ws), "-o", str(out), "--device", "cpu", "--overwrite",
                                  "--images", "view_000.png", "--formats", "png,npy"])
    assert r.exit_code == 0, r.output
    s = json.loads((out / "summary.json").read_text())
    assert s["refined"] == ["view_000.png"] and s["views"] == 1
    assert (out / "stereo" / "depth_maps" / "view_000.png.geometric.bin").stat().st_mtime_ns != first
    assert list((out / "maps").glob("view_000.png*.npy"))


def test_max_image_size_writes_full_resolution(demo_run, tmp_path):
    from idnrefine.io.workspace import read_output_workspace

    root, _ = demo_run
    out = tmp_path / "small"
    r = CliRunner().invoke(main, ["colmap", str(root / "colmap"), "-o", str(out), "--max-image-size", "160",
                                  "--images", "view_001.png", "--images", "view_002.png", "--iterations", "5"])
    assert r.exit_code == 0, r.output
    s = json.loads((out / "summary.json").read_text())
    assert s["per_view"]["view_001.png"]["processed_size"] == [160, 120]
    v = read_output_workspace(out).view("view_001.png")
    assert v.depth.shape == (240, 320) and (v.depth > 0).all()


def test_a_sparse_only_run_points_to_mvs(demo_run, tmp_path):
    """Densifying SfM points measured worse than matching the images: the run says so (a note and
    the summary's ``advice``); a run on dense maps says nothing of the kind."""
    root, _ = demo_run
    ws = root / "colmap"
    args = ["--max-image-size", "160", "--images", "view_001.png", "--iterations", "2", "--device", "cpu"]
    r = CliRunner().invoke(main, ["colmap", str(ws), "-o", str(tmp_path / "sparse"), "--input", "sparse", *args])
    assert r.exit_code == 0, r.output
    s = json.loads((tmp_path / "sparse" / "summary.json").read_text())
    assert s["input"]["kind"] == "sparse" and len(s["advice"]) == 1
    assert "idnrefine mvs" in s["advice"][0] and f"note: {s['advice'][0]}" in r.output
    assert "--input sparse" in s["advice"][0]  # this workspace has maps: the run was told to ignore them
    bare = tmp_path / "bare"  # the same workspace without its maps: read as points by default
    shutil.copytree(ws, bare, ignore=shutil.ignore_patterns("stereo"))
    r = CliRunner().invoke(main, ["colmap", str(bare), "-o", str(tmp_path / "auto"), *args])
    assert r.exit_code == 0, r.output
    s = json.loads((tmp_path / "auto" / "summary.json").read_text())
    assert s["input"]["kind"] == "sparse" and "has no dense maps" in s["advice"][0]
    r = CliRunner().invoke(main, ["colmap", str(ws), "-o", str(tmp_path / "dense"), *args])
    assert r.exit_code == 0, r.output
    s = json.loads((tmp_path / "dense" / "summary.json").read_text())
    assert s["advice"] == [] and "idnrefine mvs" not in r.output


def test_eval_and_fuse_commands(demo_run, tmp_path):
    root, _ = demo_run
    js = tmp_path / "eval.json"
    r = CliRunner().invoke(main, ["eval", str(root / "refined"), str(root / "ground-truth"), "--json", str(js)])
    assert r.exit_code == 0, r.output
    res = json.loads(js.read_text())
    assert res["matched"] == 5 and res["mean"]["completeness"] == 1.0 and res["mean"]["abs_rel"] < 0.05
    assert "AbsRel" in r.output and "view_004.png" in r.output
    # an output workspace as ground truth of itself: zero error
    r = CliRunner().invoke(main, ["eval", str(root / "refined"), str(root / "refined"), "--json", str(js)])
    assert r.exit_code == 0, r.output
    assert json.loads(js.read_text())["mean"]["abs_rel"] == 0.0

    mesh = tmp_path / "m.ply"
    r = CliRunner().invoke(main, ["fuse", str(root / "refined"), "-o", str(mesh), "--min-confidence", "0.2",
                                  "--points", str(tmp_path / "c.ply")])
    assert r.exit_code == 0, r.output
    f = json.loads(mesh.with_suffix(".json").read_text())
    assert f["vertices"] > 1000 and f["min_confidence"] == 0.2 and (tmp_path / "c.ply").stat().st_size > 1000
