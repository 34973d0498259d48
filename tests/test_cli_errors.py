"""Bad input at the CLI: one clear line, exit code != 0, no traceback, nothing written into the input."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner
from helpers import tree_hash

from idnrefine.cli import main


@pytest.fixture
def workspace(demo_workspace, tmp_path):
    ws, _, _ = demo_workspace
    dst = tmp_path / "ws"
    shutil.copytree(ws, dst)
    return dst


def _fails(args: list[str], inputs: list[Path], expect: str) -> str:
    before = [tree_hash(p) if p.exists() else None for p in inputs]
    r = CliRunner().invoke(main, args)
    assert r.exit_code != 0
    assert r.exception is None or isinstance(r.exception, SystemExit), r.exception
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    assert "Traceback" not in r.output
    assert expect in lines[0], lines[0]
    assert [tree_hash(p) if p.exists() else None for p in inputs] == before
    return lines[0]


def test_missing_folder(tmp_path):
    out = tmp_path / "out"
    _fails(["colmap", str(tmp_path / "nope"), "-o", str(out)], [tmp_path], "nope")
    assert not out.exists()
    _fails(["fuse", str(tmp_path / "nope"), "-o", str(tmp_path / "m.ply")], [tmp_path], "nope")
    _fails(["eval", str(tmp_path / "nope"), str(tmp_path)], [tmp_path], "nope")


def test_corrupt_depth_map(workspace, tmp_path):
    (workspace / "stereo" / "depth_maps" / "view_001.png.geometric.bin").write_bytes(b"12&garbage")
    line = _fails(["colmap", str(workspace), "-o", str(tmp_path / "out"), "--input", "dense"], [workspace],
                  "view_001.png.geometric.bin")
    assert not (tmp_path / "out").exists(), line


def test_corrupt_model(workspace, tmp_path):
    (workspace / "sparse" / "images.bin").write_bytes(b"\x00\x01not a model")
    _fails(["colmap", str(workspace), "-o", str(tmp_path / "out")], [workspace], "sparse")
    assert not (tmp_path / "out").exists()


def test_zero_point_model(workspace, tmp_path):
    import pycolmap

    rec = pycolmap.Reconstruction(str(workspace / "sparse"))
    for pid in list(rec.point3D_ids()):
        rec.delete_point3D(pid)
    rec.write_binary(str(workspace / "sparse"))
    _fails(["colmap", str(workspace), "-o", str(tmp_path / "out"), "--input", "sparse"], [workspace], "points")
    assert not (tmp_path / "out").exists()


def test_missing_image(workspace, tmp_path):
    (workspace / "images" / "view_002.png").unlink()
    _fails(["colmap", str(workspace), "-o", str(tmp_path / "out")], [workspace], "view_002.png")
    assert not (tmp_path / "out").exists()


def test_bad_options(workspace, tmp_path):
    _fails(["colmap", str(workspace), "-o", str(tmp_path / "out"), "--images", "nope.png"], [workspace], "nope.png")
    _fails(["colmap", str(workspace), "-o", str(workspace)], [workspace], "differ")
    _fails(["colmap", str(workspace), "-o", str(tmp_path / "o2"), "--max-image-size", "4"], [workspace], "max-image-size")
    _fails(["fuse", str(workspace), "-o", str(tmp_path / "m.obj")], [workspace], ".ply")
    _fails(["colmap", str(workspace), "-o", str(tmp_path / "o3"), "--formats", "png,tiff"], [workspace], "tiff")
    assert not (tmp_path / "o3").exists()
    _fails(["colmap", str(workspace), "-o", str(tmp_path / "o4"), "--fine-iterations", "0"], [workspace],
           "--fine-iterations must be at least 1")
    assert not (tmp_path / "o4").exists()


def test_debug_shows_traceback(tmp_path):
    r = CliRunner().invoke(main, ["--debug", "colmap", str(tmp_path / "nope"), "-o", str(tmp_path / "out")])
    assert r.exit_code != 0 and "Traceback" in r.stderr and "error: " in r.stderr


def test_cuda_without_gpu(workspace, tmp_path):
    import torch

    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present")
    _fails(["colmap", str(workspace), "-o", str(tmp_path / "out"), "--device", "cuda"], [workspace], "cuda")
