"""The output workspace: layout, resume, read-back and COLMAP fusion on it."""

from __future__ import annotations

import json
import os

import cv2
import numpy as np
import pytest

from idnrefine.errors import IdnError
from idnrefine.io.colmap import read_colmap
from idnrefine.io.maps import load_map
from idnrefine.io.preview import colorize_confidence
from idnrefine.io.workspace import OutputWorkspace, read_output_workspace

pycolmap = pytest.importorskip("pycolmap")


def write_all(root, scene, **kw):
    ws = OutputWorkspace(root, **kw)
    ws.init_from_scene(scene)
    out = {}
    for v in scene.views:
        out[v.name] = ws.write_view(v.name, v.depth, v.normal, v.confidence, formats=("png", "exr", "npy", "pfm"),
                                    input_depth=v.depth * 0.9)
    return ws, out


def test_layout_and_readback(tmp_path, synthetic_plane_scene):
    scene = synthetic_plane_scene(n_views=3)
    ws, out = write_all(tmp_path / "out", scene)
    root = tmp_path / "out"
    for sub in ("images/000.png", "sparse/cameras.bin", "sparse/images.bin", "sparse/points3D.bin",
                "stereo/patch-match.cfg", "stereo/fusion.cfg", "stereo/depth_maps/000.png.geometric.bin",
                "stereo/normal_maps/000.png.geometric.bin", "stereo/confidence_maps/000.png.bin",
                "maps/000.png.depth.exr", "maps/000.png.normal.npy", "maps/000.png.confidence.pfm",
                "maps/000.png.depth.png", "maps/format.json", "previews/000.png.png", "previews/000.png.depth.png",
                "previews/000.png.normal.png", "previews/000.png.confidence.png"):
        assert (root / sub).is_file(), sub
    assert not [p for p in root.rglob("*") if p.name.startswith(".")]  # no temp files left
    assert (root / "stereo" / "fusion.cfg").read_text() == "000.png\n001.png\n002.png\n"
    rec = pycolmap.Reconstruction(str(root / "sparse"))
    assert {c.model.name for c in rec.cameras.values()} == {"PINHOLE"} and rec.num_points3D() == 165
    assert out["000.png"]["depth_exr"] == root / "maps" / "000.png.depth.exr"
    np.testing.assert_allclose(load_map(out["001.png"]["normal_npy"], kind="normal"), scene.views[1].normal)

    s = read_output_workspace(root)
    assert s.meta["input"] == "output" and [v.name for v in s.views] == ["000.png", "001.png", "002.png"]
    for v, t in zip(s.views, scene.views):
        np.testing.assert_array_equal(v.depth, t.depth)
        np.testing.assert_allclose(v.normal, t.normal, atol=1e-7)
        np.testing.assert_array_equal(v.confidence, t.confidence)
        np.testing.assert_array_equal(v.image, t.image)
        np.testing.assert_allclose(v.K, t.K)
        np.testing.assert_allclose(v.cam_from_world, t.cam_from_world, atol=1e-12)
    assert [v.name for v in read_output_workspace(root, images=["001.png"]).views] == ["001.png"]
    # the 16-bit normal PNG (stored, not deflated) round-trips to its quantisation; the confidence
    # preview is one grey channel, the strip's confidence panel
    np.testing.assert_allclose(load_map(out["001.png"]["normal_png"], kind="normal"), scene.views[1].normal, atol=1e-4)
    grey = cv2.imread(str(out["001.png"]["preview_confidence"]), cv2.IMREAD_UNCHANGED)
    assert grey.ndim == 2 and grey.dtype == np.uint8
    np.testing.assert_array_equal(grey, colorize_confidence(scene.views[1].confidence)[..., 0])
    # the workspace is a COLMAP dense workspace for our own reader too
    assert read_colmap(root).meta["map_type"] == "geometric"
    assert json.loads(ws.write_summary({"views": 3, "rmse": np.float32(0.5)}).read_text())["rmse"] == 0.5


def test_resume_and_overwrite(tmp_path, synthetic_plane_scene):
    scene = synthetic_plane_scene(n_views=2)
    v = scene.views[0]
    ws = OutputWorkspace(tmp_path / "o")
    ws.init_from_scene(scene)
    assert not ws.is_done(v.name)
    ws.write_view(v.name, v.depth, v.normal, v.confidence)
    assert ws.is_done(v.name) and not ws.is_done(scene.views[1].name)
    p = ws.depth_path(v.name)
    stamp = p.stat().st_mtime_ns
    os.utime(p, ns=(stamp - 10**9, stamp - 10**9))
    ws.write_view(v.name, v.depth * 2, v.normal, v.confidence)  # done: kept
    assert p.stat().st_mtime_ns == stamp - 10**9
    np.testing.assert_array_equal(read_output_workspace(tmp_path / "o").views[0].depth, v.depth)
    OutputWorkspace(tmp_path / "o", overwrite=True).write_view(v.name, v.depth * 2, v.normal, v.confidence)
    np.testing.assert_array_equal(read_output_workspace(tmp_path / "o").views[0].depth, v.depth * 2)
    # an interrupted view (preview strip missing) is not done
    ws.preview_path(v.name).unlink()
    assert not ws.is_done(v.name)


def test_bad_inputs(tmp_path, synthetic_plane_scene):
    scene = synthetic_plane_scene(n_views=1)
    v = scene.views[0]
    ws = OutputWorkspace(tmp_path / "o")
    ws.init_from_scene(scene)
    with pytest.raises(ValueError):
        ws.write_view(v.name, v.depth, v.normal[:3], v.confidence)
    with pytest.raises(ValueError):
        ws.write_view(v.name, v.depth, v.normal, v.confidence, formats=("tiff",))
    (tmp_path / "file").write_text("x")
    with pytest.raises(IdnError, match="not a folder"):
        OutputWorkspace(tmp_path / "file")
    with pytest.raises(IdnError, match="no refined depth maps"):
        read_output_workspace(tmp_path / "o")
    ws.write_view(v.name, v.depth, v.normal, v.confidence, formats=())
    (tmp_path / "o" / "stereo" / "normal_maps" / f"{v.name}.geometric.bin").write_bytes(b"64&48&3&\0\0")
    with pytest.raises(IdnError, match="truncated"):
        read_output_workspace(tmp_path / "o")


def test_nan_depth_written_as_missing(tmp_path, synthetic_plane_scene):
    v = synthetic_plane_scene(n_views=1).views[0]
    ws = OutputWorkspace(tmp_path / "o")
    ws.init_from_scene(synthetic_plane_scene(n_views=1))
    d = v.depth.copy()
    d[0, 0] = np.nan
    ws.write_view(v.name, d, v.normal, v.confidence)
    assert read_output_workspace(tmp_path / "o").views[0].depth[0, 0] == 0


def test_posed_scene_without_points(tmp_path, synthetic_plane_scene):
    # a posed folder has no SfM points: sparse/ gets points made from the depth, so COLMAP
    # fusion still finds neighbours
    scene = synthetic_plane_scene(n_views=5)
    scene.points = scene.point_errors = scene.point_track_lengths = None
    for v in scene.views:
        v.point_ids = None
    write_all(tmp_path / "o", scene)
    s = read_output_workspace(tmp_path / "o")
    assert len(s.views) == 5 and 1000 < len(s.points) <= 5000
    np.testing.assert_allclose(s.points[:, 2], 4.0, atol=1e-4)
    assert np.median(s.point_track_lengths) >= 3
    out = tmp_path / "fused"
    out.mkdir()
    assert pycolmap.stereo_fusion(str(out), str(tmp_path / "o"), input_type="geometric").num_points3D() > 500
    # ground truth is never used for points; without input depth the points come from the maps
    for v in scene.views:
        v.depth = None
    ws = OutputWorkspace(tmp_path / "p")
    ws.init_from_scene(scene)
    assert pycolmap.Reconstruction(str(tmp_path / "p" / "sparse")).num_points3D() == 0
    for v in scene.views[:4]:
        ws.write_view(v.name, v.gt_depth, v.normal, v.confidence, formats=())
    n = ws.add_points_from_maps()
    assert 1000 < n == pycolmap.Reconstruction(str(tmp_path / "p" / "sparse")).num_points3D()
    assert pycolmap.Reconstruction(str(tmp_path / "p" / "sparse")).num_reg_images() == 5
    out = tmp_path / "fused2"
    out.mkdir()
    (tmp_path / "p" / "stereo" / "fusion.cfg").write_text("".join(f"{v.name}\n" for v in scene.views[:4]))
    assert pycolmap.stereo_fusion(str(out), str(tmp_path / "p"), input_type="geometric").num_points3D() > 300


@pytest.mark.slow
def test_colmap_stereo_fusion_runs(tmp_path, synthetic_plane_scene):
    scene = synthetic_plane_scene(n_views=5)
    write_all(tmp_path / "o", scene)
    out = tmp_path / "fused"
    out.mkdir()
    rec = pycolmap.stereo_fusion(str(out), str(tmp_path / "o"), workspace_format="COLMAP",
                                 pmvs_option_name="option-all", input_type="geometric")
    assert rec.num_points3D() > 500
    z = np.array([p.xyz[2] for p in rec.points3D.values()])
    np.testing.assert_allclose(z, 4.0, atol=1e-3)  # every fused point lies on the plane


def test_png_range_limits_only_the_png_copy(tmp_path, synthetic_plane_scene):
    """A depth beyond the 16-bit PNG range is missing in the PNG copy only: .bin and .exr keep it,
    and its confidence is untouched."""
    from idnrefine.io import colmap_dense

    scene = synthetic_plane_scene(n_views=1)
    v = scene.views[0]
    depth = v.depth.copy()
    far = np.float32(655.35)  # ten times what a 1000-scaled PNG holds
    depth[0, :5] = far
    ws = OutputWorkspace(tmp_path / "o", depth_scale=1000.0)
    ws.init_from_scene(scene)
    paths = ws.write_view(v.name, depth, v.normal, v.confidence, formats=("png", "exr"))
    np.testing.assert_array_equal(colmap_dense.read_array(paths["depth"])[0, :5], far)
    np.testing.assert_allclose(load_map(paths["depth_exr"], kind="depth")[0, :5], far)
    np.testing.assert_array_equal(colmap_dense.read_array(paths["confidence"]), v.confidence)
    png = load_map(paths["depth_png"], kind="depth", depth_scale=1000.0)
    assert (png[0, :5] == 0).all() and np.allclose(png[1:], depth[1:], atol=1e-3)


def test_raw_maps_round_trip_and_absent_raw_maps_are_one_error(tmp_path, synthetic_plane_scene):
    scene = synthetic_plane_scene(n_views=3)
    write_all(tmp_path / "o", scene)
    with pytest.raises(IdnError, match="no photometric"):
        read_output_workspace(tmp_path / "o", map_type="photometric")
    ow = OutputWorkspace(tmp_path / "o")
    v = scene.views[0]
    raw_depth = np.where(np.arange(v.width)[None] % 2 == 0, v.depth, 0).astype(np.float32)  # holes stay holes
    conf = np.full(v.depth.shape, 0.25, np.float32)
    paths = ow.write_raw(v.name, raw_depth, v.normal, conf)
    assert paths["depth"].name == f"{v.name}.photometric.bin" and paths["confidence"].parent.name == "confidence_maps"
    back = read_output_workspace(tmp_path / "o", map_type="photometric")
    assert [x.name for x in back.views] == [v.name] and back.meta["map_type"] == "photometric"
    np.testing.assert_array_equal(back.views[0].depth, raw_depth)
    np.testing.assert_array_equal(back.views[0].confidence, conf)
    # the refined maps are untouched
    np.testing.assert_allclose(read_output_workspace(tmp_path / "o", images=[v.name]).views[0].depth, v.depth)
    with pytest.raises(ValueError, match="map_type"):
        ow.depth_path(v.name, "filtered")
