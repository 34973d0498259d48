"""benchmarks/realdata.py: its pure functions on tiny synthetic maps, and one real build of case (b)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks import realdata as rd  # noqa: E402


def test_sparsification_and_ause_known_answer():
    """Errors 1..10: a confidence ranking them exactly is the oracle (AUSE 0); the reversed ranking's curve is
    the mean of the 10k largest errors, so its AUSE is the mean gap of the two, 4.5 (by hand below)."""
    err = np.arange(1.0, 11.0)
    oracle = rd.sparsification(err)
    assert np.allclose(oracle, [np.mean(err[:k]) for k in range(1, 11)])
    assert rd.ause(err, -err) == pytest.approx(0.0)
    worst = [np.mean(err[::-1][:k]) for k in range(1, 11)]
    assert np.allclose(rd.sparsification(err, err), worst)
    assert rd.ause(err, err) == pytest.approx(np.mean(np.array(worst) - oracle))
    assert rd.ause(err, err) == pytest.approx(4.5)  # gap at k: (11 - k) - (k + 1) / 2 ... averaged: 4.5


def test_ties_give_the_flat_curve():
    """A constant confidence says nothing: the curve is the overall mean everywhere, whatever the pixel order."""
    err = np.array([5.0, 1.0, 3.0, 7.0, 2.0, 9.0, 4.0, 8.0, 6.0, 10.0])
    assert np.allclose(rd.sparsification(err, np.ones_like(err)), err.mean())
    assert rd.half_ratio(err, np.ones_like(err)) == pytest.approx(1.0)


def test_half_ratio():
    err = np.array([1.0, 1.0, 3.0, 3.0])
    assert rd.half_ratio(err, np.array([4.0, 3.0, 2.0, 1.0])) == pytest.approx(1 / 3)
    assert rd.half_ratio(err, np.array([1.0, 2.0, 3.0, 4.0])) == pytest.approx(3.0)


def test_nearest_fill():
    d = np.zeros((5, 7), np.float32)
    d[0, 0], d[4, 6] = 1.0, 2.0
    out = rd.nearest_fill(d)
    assert out[0, 0] == 1.0 and out[4, 6] == 2.0
    assert out[1, 1] == 1.0 and out[3, 5] == 2.0 and out[0, 2] == 1.0
    assert (out > 0).all()
    assert (rd.nearest_fill(np.zeros((3, 3), np.float32)) == 0).all()


def test_guided_filter_keeps_constants_and_edges():
    rng = np.random.default_rng(0)
    guide = np.zeros((32, 32, 3))
    guide[:, 16:] = 1.0
    guide += 0.01 * rng.standard_normal(guide.shape)
    const = np.full((32, 32), 2.5)
    assert np.allclose(rd.guided_filter(guide, const, 4, 1e-3), 2.5, atol=1e-4)
    step = np.where(np.arange(32) < 16, 1.0, 3.0)[None].repeat(32, 0)
    out = rd.guided_filter(guide, step, 4, 1e-4)
    assert abs(out[16, 8] - 1.0) < 0.05 and abs(out[16, 24] - 3.0) < 0.05  # the guide's edge is kept
    grey = rd.guided_filter(guide[..., 0], step, 4, 1e-4)
    assert abs(grey[16, 8] - 1.0) < 0.05


def test_confidence_filter_fills_from_valid_pixels_only():
    image = np.full((24, 24, 3), 128, np.uint8)
    depth = np.zeros((24, 24), np.float32)
    depth[::3, ::3] = 2.0
    out = rd.confidence_filter(image, depth, (depth > 0).astype(np.float32), radius=3)
    assert np.nanmax(np.abs(out - 2.0)) < 1e-3  # zeros (holes) do not pull the normalised mean down
    lonely = np.zeros((24, 24), np.float32)
    lonely[0, 0] = 1.0
    far = rd.confidence_filter(image, lonely, (lonely > 0).astype(np.float32), radius=2)
    assert np.isnan(far[20, 20])  # no support: a hole, counted incomplete


def test_view_scores_counts_holes_and_splits_pixels():
    K = np.array([[50.0, 0, 15.5], [0, 50.0, 11.5], [0, 0, 1]])
    gt = np.full((24, 32), 2.0, np.float32)
    gt[0, :] = 0  # no sensor depth: not scored
    inp = np.where(np.arange(32)[None] < 16, 2.0, 0).repeat(24, 0).astype(np.float32)
    pred = inp.copy()
    pred[:, 16:24] = 2.2  # filled 10 % off; the last 8 columns stay holes (NaN)
    pred[:, 24:] = np.nan
    s = rd.view_scores(pred, gt, inp > 0, K, conf=np.where(inp > 0, 1.0, 0.5))
    assert s["completeness"] == pytest.approx(0.75)
    assert s["own_abs_rel"] == pytest.approx(0.0) and s["filled_abs_rel"] == pytest.approx(0.1)
    assert s["abs_rel"] == pytest.approx(0.1 * 8 / 24)
    assert s["half_ratio"] < 0.5 and s["ause"] == pytest.approx(0.0, abs=1e-9)
    assert s["normal_median"] < 1.0  # a fronto-parallel plane, fitted on both sides
    assert np.isnan(s["filled_flat_abs_rel"])  # no texture mask given
    flat = np.zeros(gt.shape, bool)
    flat[:, 20:] = True  # texture-less: columns 20-23 filled (10 % off), 24+ holes
    s = rd.view_scores(pred, gt, inp > 0, K, flat=flat)
    assert s["filled_flat_abs_rel"] == pytest.approx(0.1)


def test_textureless_finds_the_flat_part_of_an_image():
    image = np.full((30, 40, 3), 120, np.uint8)
    image[:, 20:] = np.random.default_rng(0).integers(0, 255, (30, 20, 3), dtype=np.uint8)
    flat = rd.textureless(image)
    assert flat[:, :15].all() and not flat[:, 25:].any()


def test_pick_references_away_from_the_ends():
    frames = [f"{i:05d}.png" for i in range(93)]
    refs = rd.pick_references(frames, 12)
    assert len(refs) == 12 and refs[0] == frames[rd.REF_MARGIN] and refs[-1] == frames[-1 - rd.REF_MARGIN]
    assert rd.split_names(rd.Recording(Path("."), frames, np.eye(3), {}), "check") == frames[-23:]


@pytest.mark.realdata
@pytest.mark.slow
def test_case_b_builds_and_prints_every_peer(hololens, tmp_path, capsys):
    """Case (b) for 3 check-split views (SfM on the frames within 6 of a reference): every peer is in the table.
    About 1.5 minutes on 2 shared cores (SIFT, matching, the CLI)."""
    res = rd.main(["--data", str(hololens), "--split", "check", "--views", "3", "--cases", "b", "--sfm-window", "6",
                   "--cache", str(tmp_path / "cache"), "--json", str(tmp_path / "b.json")])
    out = capsys.readouterr().out
    for label in ("input", "nearest fill", "guided filter", "FBS", "single-scale solver", "idnrefine"):
        assert f"| {label}" in out
    sfm = res["build"]["sfm"]
    assert sfm["max_pose_change"] < 1e-4 and sfm["mean_track_length"] > 2 and sfm["points"] > 100
    m = res["cases"]["b"]["methods"]
    assert m["idnrefine"]["completeness"] > 0.9 > m["input"]["completeness"]
    assert (tmp_path / "b.json").is_file() and len(list(Path(res["cases"]["b"]["previews"]).glob("*.png"))) == 3


def test_upsample_puts_map_pixels_on_their_image_pixels():
    """Map pixel i is image pixel 4 i (the network grid): image pixel x takes map pixel round(x / 4)."""
    m = np.arange(12, dtype=np.float32).reshape(3, 4)
    up = rd.upsample(m, (16, 12))
    assert up.shape == (12, 16)
    assert up[0, 0] == m[0, 0] and up[4, 8] == m[1, 2] and up[8, 12] == m[2, 3]
    assert up[0, 1] == m[0, 0] and up[0, 2] == m[0, 0] and up[0, 3] == m[0, 1]  # round(2 / 4) = 0, round(3 / 4) = 1
    assert up[11, 15] == m[2, 3]  # clipped at the map's edge
    assert rd.upsample(None, (16, 12)) is None


@pytest.mark.realdata
def test_case_f_builder_writes_the_mvsnet_layout_its_reader_rescales(hololens, tmp_path):
    """Case (f)'s builder on 2 references (1 source each), fed the sensor depth as a stand-in prediction: the
    folder is the MVSNet layout (full-size cams and images, 1/4 maps, pair.txt) and reads back with K[:2] / 4,
    the maps on their rays (a few seconds: no SfM, no plane sweep)."""
    from idnrefine.io.mvsnet import read_cam, read_mvsnet
    from idnrefine.io.workspace import WorkspaceLayout

    seq = rd.Recording.read(hololens)
    refs, srcs = [seq.names[20], seq.names[40]], {seq.names[20]: [seq.names[23]], seq.names[40]: [seq.names[43]]}
    mvs_out = tmp_path / "c_out"
    lay = WorkspaceLayout(mvs_out)
    preds = {}
    for n in refs + [s for r in refs for s in srcs[r]]:
        gt = seq.gt(n)
        depth = np.where(rd.gt_mask(gt), gt, 0).astype(np.float32)
        conf = np.where(depth > 0, 0.9, 0.0).astype(np.float32)
        conf[:40] = 0.5  # below the filter's 0.8
        p = lay.prediction_path(n)
        p.parent.mkdir(parents=True, exist_ok=True)
        np.savez(p, depth=depth, confidence=conf)
        preds[n] = (depth, conf)
    (mvs_out / "summary.json").write_text(
        __import__("json").dumps({"per_view": {r: {"consistency_views": srcs[r]} for r in refs}}))
    ws = tmp_path / "f"
    info = rd.build_network(seq, mvs_out, refs, ws)
    w, h = seq.size()
    assert info["views"] == 4 and info["map_size"] == [w // 4, h // 4]
    T, K, line = read_cam(ws / "cams" / f"{rd.net_id(refs[0]):08d}_cam.txt")
    assert np.allclose(K, seq.K) and np.allclose(T, seq.cam_from_world[refs[0]]) and len(line) == 4
    assert (ws / "images" / rd.net_name(refs[0])).is_file()
    scene = read_mvsnet(ws)
    assert len(scene.views) == 4
    v = scene.view(rd.net_name(refs[0]))
    assert v.meta["pair_sources"] == [rd.net_name(srcs[refs[0]][0])] and v.meta["image_size"] == [w, h]
    Ks = seq.K.copy()
    Ks[:2] /= 4
    assert np.allclose(v.K, Ks) and v.image.shape == (h // 4, w // 4, 3)
    assert np.array_equal(v.depth, preds[refs[0]][0][::4, ::4])
    assert np.allclose(v.confidence, preds[refs[0]][1][::4, ::4])
    # MVSNet's check: a view against itself passes everywhere it has depth; against its neighbour (sensor noise,
    # pose error) on a good part of it
    ok = rd.valid(v.depth)
    assert (rd.geometric_votes(v, [v])[ok] == 1).mean() > 0.99
    votes = rd.geometric_votes(v, [scene.view(rd.net_name(srcs[refs[0]][0]))])
    assert votes[ok].mean() > 0.15
    kept = rd.probability_filter(v, votes, 1)
    assert (kept[: 40 // 4] == 0).all() and (kept > 0).sum() > 0.2 * ok.sum()


def test_a_cached_cli_run_is_reused_only_for_the_same_command_and_package_source(tmp_path, monkeypatch):
    """A run of other code is not reused (a change of default, e.g. PatchMatch's geometric pass,
    once came back as the earlier code's cached figures because only the arguments were compared)."""
    calls = []

    def fake_cli(args, log):
        calls.append(list(args))
        (tmp_path / "out").mkdir(exist_ok=True)
        return 1.0

    monkeypatch.setattr(rd, "run_cli", fake_cli)
    code = rd.package_fingerprint()
    assert code == rd.package_fingerprint() and len(code) == 16
    out = tmp_path / "out"
    assert rd.cached_run(out, ["mvs", "x"], ["a"], False)["cached"] is False
    assert rd.cached_run(out, ["mvs", "x"], ["a"], False)["cached"] is True
    assert rd.cached_run(out, ["mvs", "y"], ["a"], False)["cached"] is False  # other arguments
    monkeypatch.setattr(rd, "package_fingerprint", lambda: "other code")
    assert rd.cached_run(out, ["mvs", "y"], ["a"], False)["cached"] is False  # other code
    assert len(calls) == 3
