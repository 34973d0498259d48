"""``idnrefine refine`` on each input layout: COLMAP, MVSNet-family outputs, OpenMVS depth maps.

The demo scene's noisy maps are written the way the networks / OpenMVS write them (by our writers,
which tests/test_io_mvsnet.py and tests/test_io_openmvs.py check byte for byte against the public
code), refined through the CLI, evaluated against the exact depth, and written back in the input's
own layout, which reads again."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from idnrefine.cli import main

FAST = ["--device", "cpu", "--iterations", "3"]


@pytest.fixture(scope="module")
def noisy(demo_workspace):
    from idnrefine.io.colmap import read_colmap

    ws, gt, demo = demo_workspace
    scene = read_colmap(ws, input="dense")
    rng = np.random.default_rng(0)
    for v in scene.views:  # a network's probability: high where the depth is valid
        v.confidence = np.where(v.depth > 0, rng.uniform(0.6, 1.0, v.depth.shape), 0).astype(np.float32)
    return scene, demo


def _abs_rel(out, demo) -> float:
    """Mean Abs Rel of the refined views; the layouts renumber views in the demo's (sorted) order."""
    from idnrefine.io.workspace import read_output_workspace

    errs = []
    truth = sorted(demo.scene.views, key=lambda v: v.name)
    for i, v in enumerate(read_output_workspace(out).views):
        g = truth[i].gt_depth
        m = g > 0
        errs.append(np.mean(np.abs(v.depth[m] - g[m]) / g[m]))
    return float(np.mean(errs))


def _ok(args):
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 0, (r.output, r.exception)
    return r


@pytest.mark.slow
def test_refine_mvsnet_layout_end_to_end(noisy, tmp_path):
    from idnrefine.io.mvsnet import read_mvsnet, write_mvsnet

    from idnrefine.confidence.views import select_source_views

    scene, demo = noisy
    src = tmp_path / "casmvsnet"
    # pair.txt as colmap2mvsnet writes it: each view's best sources (here by shared SfM points)
    write_mvsnet(scene, src, pairs=select_source_views(scene, num=3, min_angle_deg=1.0))
    out = tmp_path / "out"
    # the demo's maps are its ground truth with noise that does not depend on the image (as a
    # sensor's): the texture factor, for matchers' guesses, only costs it (docs/pipeline.md)
    r = _ok(["refine", str(src), "-o", str(out), "--input-layout", *FAST, "--depth-from", "sensor"])
    s = json.loads((out / "summary.json").read_text())
    assert s["command"] == "refine" and s["input"]["layout"] == "mvsnet" and len(s["refined"]) == 5
    assert "input layout:" in r.output
    # sources come from pair.txt
    back = read_mvsnet(src)
    first = back.views[0].name
    assert back.meta["pairs"][first] and s["per_view"][first]["sources"] == back.meta["pairs"][first][:4]
    assert _abs_rel(out, demo) < 0.01  # the input's own error is 0.0083 on its valid pixels only
    again = read_mvsnet(out / "mvsnet")
    assert [v.name for v in again.views] == [v.name for v in back.views]
    assert all((v.depth > 0).all() and v.confidence is not None for v in again.views)


@pytest.mark.slow
def test_refine_openmvs_layout_end_to_end(noisy, tmp_path):
    from idnrefine.io.openmvs import read_openmvs, write_dmap

    scene, demo = noisy
    src = tmp_path / "dense"
    src.mkdir()
    for i, v in enumerate(scene.views):
        v.meta["view_id"] = i
        write_dmap(src / f"depth{i:04d}.dmap", v, v.depth, v.normal, v.confidence)
    out = tmp_path / "out"
    _ok(["refine", str(src), "-o", str(out), "--input-layout", *FAST])
    s = json.loads((out / "summary.json").read_text())
    assert s["input"]["layout"] == "openmvs" and len(s["refined"]) == 5
    again = read_openmvs(out / "openmvs")
    assert len(again.views) == 5 and all((v.depth > 0).all() for v in again.views)


def test_refine_detects_and_refuses(tmp_path):
    r = CliRunner().invoke(main, ["refine", str(tmp_path), "-o", str(tmp_path / "o")])
    assert r.exit_code == 2 and "--layout forces one" in r.stderr
