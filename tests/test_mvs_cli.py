"""``idnrefine mvs`` end to end through the CLI, and its errors."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from click.testing import CliRunner

from idnrefine.cli import main
from idnrefine.demo.scene import make_demo_scene
from idnrefine.io.posed import write_idn_folder
from idnrefine.io.workspace import WorkspaceLayout, read_output_workspace


@pytest.fixture(scope="module")
def synthetic_folder(tmp_path_factory) -> Path:
    """Four views of the demo room as a posed (idn) folder with exact depth as ground truth."""
    scene = make_demo_scene(5, num_views=4, width=160, height=120, num_points=10).scene
    views = [v for v in scene.views]
    for v in views:
        v.depth, v.normal = None, None
    return write_idn_folder(tmp_path_factory.mktemp("room") / "posed", views)


def _run(args: list[str]):
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 0, (r.output, r.stderr if hasattr(r, "stderr") else "", r.exception)
    return r


@pytest.mark.slow
def test_mvs_synthetic_end_to_end_eval_fuse_resume(synthetic_folder, tmp_path):
    out = tmp_path / "out"
    r = _run(["mvs", str(synthetic_folder), "-o", str(out), "--matching-views", "2", "--device", "cpu",
              "--iterations", "3"])
    assert "4 views (4 refined" in r.output
    s = json.loads((out / "summary.json").read_text())
    assert s["predictor"] == "patchmatch" and s["views"] == 4 and s["command"] == "mvs"  # auto, no network
    assert all(v["rule"] == "triangulated" and len(v["matching_views"]) == 2 for v in s["per_view"].values())
    ws = read_output_workspace(out)
    assert [v.name for v in ws.views] == sorted(s["targets"])
    assert all((v.depth > 0).mean() > 0.99 for v in ws.views)  # the solver completes the maps
    # eval works on the workspace unchanged. The room has a texture-less wall (a fifth of the
    # pixels) that no stereo can measure; the solver fills it from the confident rest. Measured:
    # Abs Rel 0.061, delta1 0.90 (confident pixels alone: 0.008); a broken sweep or pose convention
    # gives Abs Rel > 0.3.
    _run(["eval", str(out), str(synthetic_folder)])
    ev = json.loads((out / "eval.json").read_text())
    assert ev["mean"]["abs_rel"] < 0.08 and ev["mean"]["delta1"] > 0.85, ev["mean"]
    _run(["fuse", str(out), "-o", str(tmp_path / "mesh.ply"), "--device", "cpu"])
    assert (tmp_path / "mesh.ply").stat().st_size > 1000
    # the predictor's raw maps are COLMAP photometric maps beside the refined (geometric) ones:
    # exactly the cached prediction the solver started from (the target's geometric pass), holes
    # and all, which COLMAP's fusion and ours both read
    assert s["geometric"] and s["seconds_geometric_per_view"] > 0
    raw = read_output_workspace(out, map_type="photometric")
    lay = WorkspaceLayout(out)
    for v, r in zip(ws.views, raw.views):
        pred = lay.load_prediction(v.name, "geometric")
        assert not np.array_equal(pred["depth"], lay.load_prediction(v.name)["depth"])
        assert np.array_equal(r.depth, np.where(np.isfinite(pred["depth"]) & (pred["depth"] > 0), pred["depth"], 0))
        assert np.allclose(r.confidence, np.clip(pred["confidence"], 0, 1))
        h, w = r.depth.shape
        rays = np.stack([*np.meshgrid(np.arange(w), np.arange(h)), np.ones((h, w))], -1) @ np.linalg.inv(r.K).T
        facing = np.einsum("hwc,hwc->hw", r.normal, rays) <= 1e-6
        assert np.allclose(np.linalg.norm(r.normal, axis=-1), 1, atol=1e-4) and facing.all()
        assert not np.array_equal(r.depth, v.depth)  # the solver changed it
    (tmp_path / "fused").mkdir()
    assert pycolmap.stereo_fusion(str(tmp_path / "fused"), str(out), input_type="photometric").num_points3D() > 500
    _run(["fuse", str(out), "-o", str(tmp_path / "raw.mesh.ply"), "--maps", "raw", "--device", "cpu"])
    assert json.loads((tmp_path / "raw.mesh.json").read_text())["maps"] == "raw"
    s2 = json.loads((out / "summary.json").read_text())
    # resume: nothing is redone
    r = _run(["mvs", str(synthetic_folder), "-o", str(out), "--matching-views", "2", "--device", "cpu",
              "--iterations", "3"])
    assert "(0 refined, 4 already done)" in r.output
    # ... and its sparse/ (rewritten at the start of every run) has the points from the maps again
    assert json.loads((out / "summary.json").read_text())["sparse_points"] == s2["sparse_points"] > 100
    assert pycolmap.Reconstruction(str(out / "sparse")).num_points3D() == s2["sparse_points"]
    # other options into the same output: refused, naming what differs
    r = CliRunner().invoke(main, ["mvs", str(synthetic_folder), "-o", str(out), "--matching-views", "3"])
    assert r.exit_code == 2 and "matching_views" in r.stderr and "--overwrite" in r.stderr
    # the same options, but what `auto` resolved to differs (an output of a version whose default was
    # the plane sweep): refused too, not resumed on the other predictor's cached maps
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["options"]["mvs"]["resolved"] == "patchmatch"
    manifest["options"]["mvs"]["resolved"] = "planesweep"
    (out / "manifest.json").write_text(json.dumps(manifest))
    r = CliRunner().invoke(main, ["mvs", str(synthetic_folder), "-o", str(out), "--matching-views", "2",
                                  "--device", "cpu", "--iterations", "3"])
    assert r.exit_code == 2 and "mvs.resolved" in r.stderr and "--overwrite" in r.stderr, r.stderr


def test_mvs_workers_give_the_serial_runs_predictions_and_geometric_passes(synthetic_folder, tmp_path):
    """Two worker processes: every planned view's prediction and geometric pass (the pass's jobs
    read their neighbours' predictions from the workspace, written by other workers) equal the
    serial run's bit for bit; a view redone on resume redoes its missing pass, and no other."""
    args = ["mvs", str(synthetic_folder), "--matching-views", "2", "--device", "cpu", "--iterations", "2"]
    _run([*args, "-o", str(tmp_path / "serial")])
    _run([*args, "-o", str(tmp_path / "workers"), "--workers", "2"])
    a, b = WorkspaceLayout(tmp_path / "serial"), WorkspaceLayout(tmp_path / "workers")
    names = sorted(p.stem for p in (tmp_path / "serial" / "mvs" / "geometric").iterdir())
    assert len(names) == 4
    for n in names:
        for kind in ("initial", "geometric"):
            assert np.array_equal(a.load_prediction(n, kind)["depth"], b.load_prediction(n, kind)["depth"]), (n, kind)
    gone = a.prediction_path(names[0], "geometric")
    kept = a.prediction_path(names[1], "geometric")
    gone.unlink()
    a.preview_path(names[0]).unlink()  # the view is not done any more: it is refined again
    before = kept.stat().st_mtime_ns
    r = _run([*args, "-o", str(tmp_path / "serial"), "--images", names[0]])
    assert "(1 refined" in r.output
    assert gone.is_file() and kept.stat().st_mtime_ns == before
    assert np.array_equal(a.load_prediction(names[0], "geometric")["depth"],
                          b.load_prediction(names[0], "geometric")["depth"])


@pytest.mark.slow
@pytest.mark.realdata
def test_mvs_hololens_frames(hololens, tmp_path):
    out = tmp_path / "out"
    frames = [f"{i:05d}" for i in range(100, 108)]
    args = ["mvs", str(hololens), "-o", str(out), "--device", "cpu", "--max-image-size", "270", "--iterations", "3",
            "--targets", "00104", "--targets", "00106"]
    for f in frames:
        args += ["--frames", f]
    _run(args)
    s = json.loads((out / "summary.json").read_text())
    assert sorted(s["refined"]) == ["00104.png", "00106.png"]
    ws = read_output_workspace(out)
    gt = cv2.imread(str(hololens / "depth" / "00104.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000
    # worked at 270x180, written at the input's 540x360
    d = ws.view("00104.png").depth
    m = (gt > 0) & (d > 0)
    ratio = np.maximum(d[m] / gt[m], gt[m] / d[m])
    # a loose sanity bound for 2 frames at half size (the benchmark measures quality)
    assert (ratio < 1.25).mean() > 0.6
    # the raw prediction too is written at the input's size (read_output_workspace checks the shapes)
    raw = read_output_workspace(out, map_type="photometric").view("00104.png")
    assert raw.depth.shape == d.shape == (360, 540)
    m = (gt > 0) & (raw.depth > 0)
    assert (np.maximum(raw.depth[m] / gt[m], gt[m] / raw.depth[m]) < 1.25).mean() > 0.4
    assert s["sparse_points"] > 100  # a posed folder: points made from the refined maps


def _fails(args: list[str], expect: str) -> None:
    r = CliRunner().invoke(main, args)
    assert r.exit_code != 0
    assert r.exception is None or isinstance(r.exception, SystemExit), r.exception
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    assert expect in lines[0], lines[0]


@pytest.fixture
def small_dvmvs(tmp_path) -> Path:
    """A tiny DeepVideoMVS-layout folder: 3 images, K.txt, poses.txt."""
    root = tmp_path / "dv"
    (root / "images").mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(root / "images" / f"{i:05d}.png"), rng.integers(0, 255, (24, 32, 3), dtype=np.uint8))
    np.savetxt(root / "K.txt", np.array([[30.0, 0, 15.5], [0, 30, 11.5], [0, 0, 1]]))
    poses = np.stack([np.eye(4)] * 3)
    poses[:, 0, 3] = [0.0, 0.1, 0.2]
    np.savetxt(root / "poses.txt", poses.reshape(3, 16))
    return root


def test_bad_inputs_give_one_line(small_dvmvs, tmp_path):
    out = str(tmp_path / "o")
    _fails(["mvs", str(tmp_path / "nothing"), "-o", out], "not found")
    _fails(["mvs", str(small_dvmvs), "-o", out, "--depth-range", "5", "1"], "--depth-range")
    _fails(["mvs", str(small_dvmvs), "-o", out, "--targets", "00009"], "00009")
    _fails(["mvs", str(small_dvmvs), "-o", out, "--weights", str(tmp_path / "missing.pt")], "missing.pt")

    mismatched = tmp_path / "mismatched"
    shutil.copytree(small_dvmvs, mismatched)
    np.savetxt(mismatched / "poses.txt", np.eye(4).reshape(1, 16).repeat(2, 0))
    _fails(["mvs", str(mismatched), "-o", out], "poses.txt")

    no_poses = tmp_path / "no_poses"
    shutil.copytree(small_dvmvs, no_poses)
    (no_poses / "poses.txt").unlink()
    _fails(["mvs", str(no_poses), "-o", out], str(no_poses))

    corrupt = tmp_path / "corrupt"
    shutil.copytree(small_dvmvs, corrupt)
    (corrupt / "images" / "00001.png").write_bytes(b"\x89PNG not really")
    _fails(["mvs", str(corrupt), "-o", out], "00001.png")

    _fails(["train", str(tmp_path / "none.json")], "none.json")


@pytest.mark.slow
def test_mvs_on_a_colmap_sparse_model(demo_workspace, tmp_path):
    """A COLMAP workspace: by default the poses plan the views (triangulated range, frustum-overlap
    sources); ``--plan-from points`` uses the sparse points for both, as COLMAP does."""
    ws, gt, _ = demo_workspace
    for plan_from, rule in (("poses", "triangulated"), ("points", "sparse-points")):
        out = tmp_path / plan_from
        args = ["mvs", str(ws), "-o", str(out), "--device", "cpu", "--iterations", "3", "--matching-views", "2",
                "--targets", "view_001.png", "--targets", "view_003.png"]
        _run(args + (["--plan-from", plan_from] if plan_from != "poses" else []))
        s = json.loads((out / "summary.json").read_text())
        assert sorted(s["refined"]) == ["view_001.png", "view_003.png"]
        assert s["options"]["mvs"]["plan_from"] == plan_from
        assert all(v["rule"] == rule for v in s["per_view"].values()), s["per_view"]
        _run(["eval", str(out), str(gt)])
        ev = json.loads((out / "eval.json").read_text())
        assert ev["matched"] == 2 and ev["mean"]["abs_rel"] < 0.1, (plan_from, ev["mean"])


def test_train_command_writes_a_checkpoint(tmp_path):
    cfg = {"output": str(tmp_path / "run"), "network": {"features": 8, "groups": 2, "channels3d": 4, "planes": 8,
                                                         "normal_channels": 8},
           "data": {"synthetic": True, "size": [48, 32], "synthetic_size": [48, 32]},
           "stage1_steps": 2, "stage2_steps": 0, "batch_size": 1}
    (tmp_path / "c.json").write_text(json.dumps(cfg))
    r = _run(["train", str(tmp_path / "c.json")])
    assert "2 steps" in r.output and (tmp_path / "run" / "final.pt").is_file()
    # the checkpoint drives `mvs --weights`
    from idnrefine.mvs.predictor import load_predictor
    assert load_predictor(str(tmp_path / "run" / "final.pt")).name == "network"


def test_mvs_forced_wrong_layout_is_one_clear_error(tmp_path):
    from click.testing import CliRunner

    from idnrefine.cli import main

    folder = tmp_path / "not-tum"
    (folder / "images").mkdir(parents=True)
    r = CliRunner().invoke(main, ["mvs", str(folder), "-o", str(tmp_path / "out"), "--layout", "tum"])
    assert r.exit_code != 0
    lines = [l for l in r.output.strip().splitlines() if l]
    assert len(lines) == 1 and lines[0].startswith("error:"), r.output
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").rglob("*.bin"))
