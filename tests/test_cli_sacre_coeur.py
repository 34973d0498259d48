"""Real data: a sparse COLMAP model reconstructed by pycolmap from the Sacré-Cœur photos."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner
from helpers import tree_hash

from idnrefine.cli import main

pytestmark = [pytest.mark.realdata, pytest.mark.slow, pytest.mark.usefixtures("one_torch_thread")]


def test_sparse_model_is_densified_and_fused(sacre_coeur_sparse, tmp_path):
    import pycolmap

    before = tree_hash(sacre_coeur_sparse)
    out = tmp_path / "out"
    r = CliRunner().invoke(main, ["colmap", str(sacre_coeur_sparse), "-o", str(out), "--input", "sparse",
                                  "--max-image-size", "320", "--device", "cpu"])
    assert r.exit_code == 0, r.output
    s = json.loads((out / "summary.json").read_text())
    registered = pycolmap.Reconstruction(str(sacre_coeur_sparse / "sparse")).num_reg_images()
    # every registered image is refined (the fixture keeps its most complete of up to 4 mappings)
    assert s["views"] == registered == len(s["per_view"]) >= 3
    for name, v in s["per_view"].items():
        assert v["coverage_after"] == 1.0, name
        assert v["coverage_before"] < 0.05, name  # it really was sparse
        assert (out / "previews" / f"{name}.png").is_file()
    assert "100.0%" in r.output

    mesh = tmp_path / "mesh.ply"
    # a 3 cm voxel: the default (the pixel footprint, 1.2 cm) spends 35 s in open3d's integration on
    # 2 cores (100 s inside the full suite) for the same check; the default is fused on the demo
    r = CliRunner().invoke(main, ["fuse", str(out), "-o", str(mesh), "--points", str(tmp_path / "cloud.ply"),
                                  "--voxel-size", "0.03"])
    assert r.exit_code == 0, r.output
    f = json.loads(mesh.with_suffix(".json").read_text())
    assert f["vertices"] > 1000 and f["triangles"] > 1000 and mesh.stat().st_size > 10000
    assert (tmp_path / "cloud.ply").is_file()
    assert tree_hash(sacre_coeur_sparse) == before
