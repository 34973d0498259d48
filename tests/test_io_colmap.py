"""read_colmap / sparse_depth / undistort_workspace on synthetic and real (sacre-coeur) models."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import tree_hash

from idnrefine.errors import IdnError
from idnrefine.io.colmap import find_model, read_colmap, sparse_confidence, sparse_depth, undistort_workspace
from idnrefine.io.colmap_dense import write_array
from idnrefine.io.workspace import OutputWorkspace
from idnrefine.records import Scene, View

pycolmap = pytest.importorskip("pycolmap")


@pytest.fixture
def colmap_ws(tmp_path, synthetic_plane_scene):
    """A COLMAP workspace (images/, sparse/ PINHOLE, stereo/ cfgs) of the synthetic plane, no maps."""
    scene = synthetic_plane_scene(n_views=3)
    ws = tmp_path / "ws"
    OutputWorkspace(ws).init_from_scene(scene)
    return ws, scene


def add_dense(ws: Path, scene: Scene, map_type: str, normal_sign: float = 1.0) -> None:
    for v in scene.views:
        write_array(ws / "stereo" / "depth_maps" / f"{v.name}.{map_type}.bin", v.depth)
        write_array(ws / "stereo" / "normal_maps" / f"{v.name}.{map_type}.bin", normal_sign * v.normal)


# ---------------------------------------------------------------------------------- sparse

def test_sparse_depth_nearest_front_inside():
    K = np.array([[10.0, 0, 4.5], [0, 10.0, 3.5], [0, 0, 1]])
    pts = np.array([
        [0.0, 0.0, 2.0],    # centre pixel (4.5 -> round 4, 3.5 -> 4) at z=2
        [0.0, 0.0, 1.0],    # same pixel, nearer: kept
        [0.0, 0.0, -1.0],   # behind the camera: dropped
        [10.0, 0.0, 1.0],   # outside the image: dropped
        [0.2, 0.1, 2.0],    # u = 4.5 + 1 = 5.5 -> 6 (round half to even), v = 3.5 + .5 = 4
    ])
    view = View(name="a", image=np.zeros((8, 10, 3), np.uint8), K=K, cam_from_world=np.eye(4),
                point_ids=np.arange(5))
    scene = Scene(views=[view], points=pts, point_errors=np.array([0.1, 0.2, 0.1, 0.1, 4.0]),
                  point_track_lengths=np.array([3, 6, 3, 3, 2]))
    d, c = sparse_depth(view, scene)
    assert d.shape == (8, 10) and d.dtype == np.float32
    assert np.count_nonzero(d) == 2
    assert d[4, 4] == 1.0 and d[4, 6] == 2.0
    assert c[4, 4] == pytest.approx(sparse_confidence(np.array([6]), np.array([0.2]))[0])
    assert 0 < c[4, 6] < 0.05  # 4 px error, 2-view track
    assert np.all((c >= 0) & (c <= 1)) and np.all((c > 0) == (d > 0))


def test_sparse_confidence_shape_of_the_curve():
    c = sparse_confidence(np.array([2, 3, 5, 50, 5]), np.array([0, 0, 0, 0, 2.0]))
    assert np.all(np.diff(c[:4]) > 0) and c[3] == pytest.approx(1.0, abs=1e-6)
    assert c[4] == pytest.approx(c[2] / np.e, rel=1e-5)


def test_read_sparse_synthetic(colmap_ws):
    ws, truth = colmap_ws
    before = tree_hash(ws)
    scene = read_colmap(ws)
    assert tree_hash(ws) == before  # inputs are never modified
    assert scene.meta["input"] == "sparse" and [v.name for v in scene.views] == ["000.png", "001.png", "002.png"]
    assert scene.points.shape == (165, 3) and np.allclose(scene.points, truth.points)
    assert np.all(scene.point_track_lengths >= 1) and scene.point_errors.shape == (165,)
    for v, t in zip(scene.views, truth.views):
        np.testing.assert_allclose(v.K, t.K)
        np.testing.assert_allclose(v.cam_from_world, t.cam_from_world, atol=1e-9)
        np.testing.assert_array_equal(v.image, t.image)
        assert v.point_ids.min() >= 0 and v.point_ids.max() < 165
        m = v.depth > 0
        assert m.sum() > 50
        np.testing.assert_allclose(v.depth[m], t.depth[m], rtol=0.02)  # within a pixel of the plane
        assert v.confidence.shape == v.depth.shape and v.confidence[m].min() > 0.5


def test_read_dense_prefers_geometric(colmap_ws):
    ws, truth = colmap_ws
    add_dense(ws, truth, "photometric", normal_sign=-1.0)  # flipped normals: turned back on reading
    s = read_colmap(ws)
    assert s.meta["input"] == "dense" and s.meta["map_type"] == "photometric"
    np.testing.assert_allclose(s.views[0].normal, truth.views[0].normal, atol=1e-6)
    g = truth.views[0].depth * 2
    add_dense(ws, truth, "geometric")
    write_array(ws / "stereo" / "depth_maps" / "000.png.geometric.bin", g)
    s = read_colmap(ws, input="dense", images=["000.png"])
    assert s.meta["map_type"] == "geometric" and len(s.views) == 1
    np.testing.assert_array_equal(s.views[0].depth, g)
    assert s.points.shape == (165, 3) and s.views[0].point_ids.size > 0
    assert read_colmap(ws, input="sparse").meta["input"] == "sparse"


def test_dense_nan_negative_become_missing(colmap_ws):
    ws, truth = colmap_ws
    add_dense(ws, truth, "geometric")
    d = truth.views[1].depth.copy()
    d[0, :3] = [np.nan, -1.0, np.inf]
    write_array(ws / "stereo" / "depth_maps" / "001.png.geometric.bin", d)
    v = read_colmap(ws, input="dense").view("001.png")
    assert np.all(v.depth[0, :3] == 0) and np.all(v.depth[1:] > 0)


def test_dense_missing_and_size_mismatch(colmap_ws):
    ws, truth = colmap_ws
    with pytest.raises(IdnError, match="no dense depth map"):
        read_colmap(ws, input="dense")
    add_dense(ws, truth, "geometric")
    write_array(ws / "stereo" / "depth_maps" / "002.png.geometric.bin", np.ones((10, 10), np.float32))
    with pytest.raises(IdnError, match="002.png.geometric.bin.*image is 64x48"):
        read_colmap(ws, input="dense")
    # auto: that view alone falls back to its SfM points, and says why
    s = read_colmap(ws)
    assert s.meta["input"] == "mixed" and list(s.meta["fallback"]) == ["002.png"]
    assert "image is 64x48" in s.view("002.png").meta["fallback"] and s.view("000.png").meta["input"] == "dense"
    p = ws / "stereo" / "depth_maps" / "002.png.geometric.bin"
    p.write_bytes(b"64&48&1&" + b"\0" * 100)
    with pytest.raises(IdnError, match="truncated"):
        read_colmap(ws, input="dense")


def test_images_subset_and_unknown(colmap_ws):
    ws, _ = colmap_ws
    s = read_colmap(ws, images=["002.png", "000.png"])
    assert [v.name for v in s.views] == ["000.png", "002.png"]
    with pytest.raises(IdnError, match="nope.png, other.jpg"):
        read_colmap(ws, images=["000.png", "nope.png", "other.jpg"])


def test_missing_folder_model_image(tmp_path, colmap_ws):
    with pytest.raises(IdnError, match="not found"):
        read_colmap(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(IdnError, match="no COLMAP sparse model"):
        read_colmap(tmp_path / "empty")
    ws, _ = colmap_ws
    (ws / "images" / "001.png").unlink()
    with pytest.raises(IdnError, match="image not found") as e:
        read_colmap(ws)
    assert "001.png" in str(e.value)
    with pytest.raises(IdnError, match="001.png"):
        read_colmap(ws, images=["001.png"])
    assert len(read_colmap(ws, images=["000.png"]).views) == 1


def test_image_size_differs_from_camera(colmap_ws):
    ws, _ = colmap_ws
    cv2.imwrite(str(ws / "images" / "000.png"), np.zeros((10, 12, 3), np.uint8))
    # both sides named: the image file's size and its camera's in the model
    both = r"000.png: image is 12x10 \(WxH\) but its camera \(id \d+\) in the model is 64x48"
    with pytest.raises(IdnError, match=both):
        read_colmap(ws)


def test_corrupt_and_truncated_model(colmap_ws):
    ws, _ = colmap_ws
    p = ws / "sparse" / "images.bin"
    raw = p.read_bytes()
    p.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(IdnError, match="corrupt or truncated") as e:
        read_colmap(ws)
    assert str(ws / "sparse") in str(e.value)
    p.write_bytes(b"\xff" * 40)
    with pytest.raises(IdnError, match="corrupt or truncated"):
        read_colmap(ws)
    p.unlink()
    with pytest.raises(IdnError, match="missing images.bin"):
        read_colmap(ws)


def _rewrite_model(ws: Path, edit) -> None:
    rec = pycolmap.Reconstruction(str(ws / "sparse"))
    edit(rec)
    for f in (ws / "sparse").iterdir():
        f.unlink()
    rec.write(str(ws / "sparse"))


def test_zero_points_and_zero_images(colmap_ws):
    ws, _ = colmap_ws
    _rewrite_model(ws, lambda r: r.delete_all_points2D_and_points3D())
    with pytest.raises(IdnError, match="no 3D points"):
        read_colmap(ws)

    def drop_images(r):
        for fid in list(r.reg_frame_ids()):
            r.deregister_frame(fid)
    _rewrite_model(ws, drop_images)
    with pytest.raises(IdnError, match="no registered images"):
        read_colmap(ws)


def test_model_in_sparse_0_or_root(colmap_ws):
    ws, _ = colmap_ws
    (ws / "sparse" / "0").mkdir()
    for f in list((ws / "sparse").glob("*.bin")):
        shutil.move(f, ws / "sparse" / "0" / f.name)
    assert find_model(ws) == ws / "sparse" / "0"
    assert len(read_colmap(ws).views) == 3


def test_text_model(colmap_ws):
    ws, _ = colmap_ws
    rec = pycolmap.Reconstruction(str(ws / "sparse"))
    for f in (ws / "sparse").iterdir():
        f.unlink()
    rec.write_text(str(ws / "sparse"))
    assert len(read_colmap(ws).views) == 3


def _distorted_ws(tmp_path: Path, scene: Scene) -> Path:
    src = tmp_path / "distorted"
    (src / "images").mkdir(parents=True)
    rec = pycolmap.Reconstruction()
    v0 = scene.views[0]
    cam = pycolmap.Camera(camera_id=1, model="SIMPLE_RADIAL", width=v0.width, height=v0.height,
                          params=[v0.K[0, 0], v0.K[0, 2], v0.K[1, 2], 0.05])
    rec.add_camera_with_trivial_rig(cam)
    for i, v in enumerate(scene.views, 1):
        cv2.imwrite(str(src / "images" / v.name), v.image[..., ::-1])
        Xc = scene.points @ v.cam_from_world[:3, :3].T + v.cam_from_world[:3, 3]
        kp = np.array([cam.img_from_cam(x / x[2]) for x in Xc])
        rec.add_image_with_trivial_frame(pycolmap.Image(name=v.name, keypoints=kp, camera_id=1, image_id=i),
                                         pycolmap.Rigid3d(v.cam_from_world[:3, :4]))
    for p, X in enumerate(scene.points):
        t = pycolmap.Track()
        for i in range(1, len(scene.views) + 1):
            t.add_element(i, p)
        rec.add_point3D(X, t)
    (src / "sparse").mkdir()
    rec.write(str(src / "sparse"))
    return src


def test_distorted_refused_then_undistorted(tmp_path, synthetic_plane_scene):
    scene = synthetic_plane_scene(n_views=3)
    src = _distorted_ws(tmp_path, scene)
    with pytest.raises(IdnError, match="SIMPLE_RADIAL.*image_undistorter.*undistort_workspace"):
        read_colmap(src)
    before = tree_hash(src)
    dst = undistort_workspace(src, tmp_path / "undistorted")
    assert tree_hash(src) == before
    assert (dst / "stereo" / "patch-match.cfg").is_file()
    s = read_colmap(dst)
    assert len(s.views) == 3 and s.points.shape[0] == 165
    assert all(np.count_nonzero(v.depth) > 30 for v in s.views)
    with pytest.raises(IdnError, match="different folder"):
        undistort_workspace(src, src)


# ------------------------------------------------------------------------------- real data

@pytest.mark.slow
@pytest.mark.realdata
def test_sacre_coeur_sparse(sacre_coeur_sparse):
    ws = sacre_coeur_sparse
    before = tree_hash(ws)
    scene = read_colmap(ws)
    assert tree_hash(ws) == before
    assert scene.meta["input"] == "sparse"
    import pycolmap

    # every registered image is read (how many register depends on the CPU: see the fixture)
    assert len(scene.views) == pycolmap.Reconstruction(str(ws / "sparse")).num_reg_images() >= 3
    assert scene.points.shape[0] > 100 and scene.points.shape[1] == 3
    assert np.all(scene.point_track_lengths >= 2)
    assert np.nanmedian(scene.point_errors) < 2.0
    names = [v.name for v in scene.views]
    assert names == sorted(names)
    for v in scene.views:
        assert v.image.dtype == np.uint8 and v.image.shape[2] == 3 and max(v.image.shape[:2]) <= 700
        assert v.K[0, 0] > 0 and v.K[2, 2] == 1 and abs(v.K[0, 1]) == 0
        R = v.cam_from_world[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        m = v.depth > 0
        assert m.sum() > 50 and np.all(v.confidence[m] > 0) and np.all(v.confidence[~m] == 0)
        # the depth of each splatted point is its camera z: check by reprojecting the pixels
        ids = v.point_ids
        Xc = scene.points[ids] @ R.T + v.cam_from_world[:3, 3]
        assert np.median(Xc[:, 2]) > 0
        vv, uu = np.nonzero(m)
        P = np.stack([uu, vv, np.ones_like(uu)], 1) @ np.linalg.inv(v.K).T * v.depth[m][:, None]
        dist = np.min(np.linalg.norm(P[:, None] - Xc[None], axis=-1), axis=1)
        assert np.median(dist / v.depth[m]) < 2e-3  # within about a pixel


@pytest.mark.slow
@pytest.mark.realdata
def test_sacre_coeur_to_output_workspace(sacre_coeur_sparse, tmp_path):
    scene = read_colmap(sacre_coeur_sparse)
    ws = OutputWorkspace(tmp_path / "out")
    ws.init_from_scene(scene)
    v = scene.views[0]
    # JPEG images are copied byte for byte, not re-encoded
    assert (tmp_path / "out" / "images" / v.name).read_bytes() == (sacre_coeur_sparse / "images" / v.name).read_bytes()
    rec = pycolmap.Reconstruction(str(tmp_path / "out" / "sparse"))
    assert rec.num_reg_images() == len(scene.views)
    assert rec.num_points3D() == len(scene.points)
    back = read_colmap(tmp_path / "out")
    np.testing.assert_allclose(back.points, scene.points)
    np.testing.assert_array_equal(back.point_track_lengths, scene.point_track_lengths)
    for a, b in zip(back.views, scene.views):
        np.testing.assert_array_equal(a.point_ids, b.point_ids)
        np.testing.assert_allclose(a.K, b.K)
        np.testing.assert_allclose(a.cam_from_world, b.cam_from_world, atol=1e-12)
        np.testing.assert_array_equal(a.depth, b.depth)  # same splats: same projections
