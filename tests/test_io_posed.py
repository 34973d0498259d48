"""read_posed: our idn layout, DeepVideoMVS (real hololens data), ScanNet and TUM (synthetic)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import tree_hash

from idnrefine.errors import IdnError
from idnrefine.io.posed import detect_layout, read_posed, write_idn_folder


def c2w(T: np.ndarray) -> np.ndarray:
    return np.linalg.inv(T)


def write_png16(path: Path, depth_m: np.ndarray, scale: float) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.rint(depth_m * scale).astype(np.uint16))


def write_rgb(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), rgb[..., ::-1])


# ------------------------------------------------------------------------------------ idn

def test_idn_roundtrip(tmp_path, synthetic_plane_scene):
    scene = synthetic_plane_scene(n_views=3)
    folder = write_idn_folder(tmp_path / "idn", scene.views, depth_scale=1000)
    doc = json.loads((folder / "cameras.json").read_text())
    assert doc["depth_scale"] == 1000 and "cam_from_world" in doc["frames"][0]
    before = tree_hash(folder)
    s = read_posed(folder)
    assert tree_hash(folder) == before
    assert s.meta["layout"] == "idn" and [v.name for v in s.views] == ["000.png", "001.png", "002.png"]
    for v, t in zip(s.views, scene.views):
        np.testing.assert_array_equal(v.image, t.image)
        np.testing.assert_allclose(v.K, t.K)
        np.testing.assert_allclose(v.cam_from_world, t.cam_from_world)
        np.testing.assert_allclose(v.gt_depth, t.gt_depth, atol=0.5e-3 + 1e-6)
        assert v.depth is None
    assert [v.name for v in read_posed(folder, frames=["002.png", 0]).views] == ["000.png", "002.png"]
    assert [v.name for v in read_posed(folder, frames=["001"]).views] == ["001.png"]
    with pytest.raises(IdnError, match="frames not in this folder: 7, x"):
        read_posed(folder, frames=[7, "x"])


def test_idn_variants_and_bad_json(tmp_path, synthetic_plane_scene):
    scene = synthetic_plane_scene(n_views=1)
    v = scene.views[0]
    folder = tmp_path / "f"
    write_rgb(folder / "images" / "a.jpg", v.image)
    (folder / "depth").mkdir()
    np.save(folder / "depth" / "a.npy", v.depth)
    frames = [{"name": "a.jpg", "fx": 60.0, "fy": 60.0, "cx": 31.5, "cy": 23.5,
               "world_from_cam": c2w(v.cam_from_world).tolist()}]
    (folder / "cameras.json").write_text(json.dumps({"frames": frames}))
    s = read_posed(folder, layout="idn")
    np.testing.assert_allclose(s.views[0].cam_from_world, v.cam_from_world, atol=1e-9)
    np.testing.assert_allclose(s.views[0].K, v.K)
    np.testing.assert_array_equal(s.views[0].gt_depth, v.depth)  # .npy depth in metres
    (folder / "cameras.json").write_text("{not json")
    with pytest.raises(IdnError, match="cameras.json"):
        read_posed(folder)
    (folder / "cameras.json").write_text(json.dumps({"frames": [{"name": "a.jpg"}]}))
    with pytest.raises(IdnError, match="bad camera entry"):
        read_posed(folder)


def test_idn_depth_size_mismatch_and_missing_image(tmp_path, synthetic_plane_scene):
    scene = synthetic_plane_scene(n_views=2)
    folder = write_idn_folder(tmp_path / "idn", scene.views)
    write_png16(folder / "depth" / "001.png", np.ones((5, 5)), 1000)
    with pytest.raises(IdnError, match="001.png.*image is 64x48"):
        read_posed(folder)
    (folder / "images" / "000.png").unlink()
    with pytest.raises(IdnError, match="image not found"):
        read_posed(folder, frames=[0])


def test_nan_depth_npy_is_missing(tmp_path, synthetic_plane_scene):
    v = synthetic_plane_scene(n_views=1).views[0]
    folder = write_idn_folder(tmp_path / "idn", [v])
    d = v.depth.copy()
    d[0, 0], d[0, 1] = np.nan, -3
    (folder / "depth" / "000.png").unlink()
    np.save(folder / "depth" / "000.npy", d)
    doc = json.loads((folder / "cameras.json").read_text())
    del doc["frames"][0]["depth"]
    (folder / "cameras.json").write_text(json.dumps(doc))
    g = read_posed(folder).views[0].gt_depth
    assert g[0, 0] == 0 and g[0, 1] == 0 and g[1, 1] > 0


# ---------------------------------------------------------------------------------- layouts

def test_unknown_layout(tmp_path):
    (tmp_path / "x").mkdir()
    with pytest.raises(IdnError, match="unknown posed-image layout; looked for cameras.json.*rgb.txt") as e:
        read_posed(tmp_path / "x")
    assert str(tmp_path / "x") in str(e.value)
    with pytest.raises(IdnError, match="unknown layout 'colmap'"):
        read_posed(tmp_path / "x", layout="colmap")
    with pytest.raises(IdnError, match="not found"):
        read_posed(tmp_path / "missing")
    with pytest.raises(IdnError, match="cameras.json not found"):
        read_posed(tmp_path / "x", layout="idn")


def make_deepvideomvs(folder: Path, scene) -> None:
    for v in scene.views:
        write_rgb(folder / "images" / v.name, v.image)
        write_png16(folder / "depth" / v.name, v.gt_depth, 1000)
    np.savetxt(folder / "K.txt", scene.views[0].K)
    np.savetxt(folder / "poses.txt", np.stack([c2w(v.cam_from_world).ravel() for v in scene.views]))


def test_deepvideomvs_synthetic_and_pose_count(tmp_path, synthetic_plane_scene):
    scene = synthetic_plane_scene(n_views=3)
    folder = tmp_path / "dvm"
    make_deepvideomvs(folder, scene)
    assert detect_layout(folder) == "deepvideomvs"
    s = read_posed(folder)
    for v, t in zip(s.views, scene.views):
        np.testing.assert_allclose(v.cam_from_world, t.cam_from_world, atol=1e-6)
        np.testing.assert_allclose(v.gt_depth, t.gt_depth, atol=1e-3)
    lines = (folder / "poses.txt").read_text().splitlines()
    (folder / "poses.txt").write_text("\n".join(lines[:2]) + "\n")
    with pytest.raises(IdnError, match="expected 3 lines of 16 numbers"):
        read_posed(folder)


def test_scannet_synthetic(tmp_path, synthetic_plane_scene):
    scene = synthetic_plane_scene(n_views=3, w=128, h=96, f=120.0)  # colour at 2x the depth size
    small = synthetic_plane_scene(n_views=3, w=64, h=48, f=60.0)
    folder = tmp_path / "scannet"
    Kc = np.eye(4)
    Kc[:3, :3] = scene.views[0].K
    (folder / "intrinsic").mkdir(parents=True)
    np.savetxt(folder / "intrinsic" / "intrinsic_color.txt", Kc)
    np.savetxt(folder / "intrinsic" / "intrinsic_depth.txt", Kc)
    for i, (v, s) in enumerate(zip(scene.views, small.views)):
        write_rgb(folder / "color" / f"{i * 10}.jpg", v.image)
        write_png16(folder / "depth" / f"{i * 10}.png", s.gt_depth, 1000)
        (folder / "pose").mkdir(exist_ok=True)
        np.savetxt(folder / "pose" / f"{i * 10}.txt", c2w(v.cam_from_world) if i != 1 else np.full((4, 4), -np.inf))
    s = read_posed(folder)
    assert s.meta["layout"] == "scannet" and [v.name for v in s.views] == ["0.jpg", "20.jpg"]
    assert s.meta["skipped"] == ["10.jpg"]
    v = s.views[0]
    assert v.image.shape == (48, 64, 3) and v.gt_depth.shape == (48, 64)
    # K scaled to the depth resolution with pixel centres at integers: exactly the small camera
    np.testing.assert_allclose(v.K, small.views[0].K, atol=1e-9)


def test_tum_synthetic(tmp_path, synthetic_plane_scene):
    scene = synthetic_plane_scene(n_views=3)
    folder = tmp_path / "rgbd_dataset_freiburg1_desk"
    rgb, dep, gt = ["# rgb"], ["# depth"], ["# timestamp tx ty tz qx qy qz qw"]
    for i, v in enumerate(scene.views):
        t = 100.0 + i
        write_rgb(folder / "rgb" / f"{t:.6f}.png", v.image)
        write_png16(folder / "depth" / f"{t + 0.01:.6f}.png", v.gt_depth, 5000)
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        dep.append(f"{t + 0.01:.6f} depth/{t + 0.01:.6f}.png")
        M = c2w(v.cam_from_world)
        R = M[:3, :3]
        qw = np.sqrt(max(1 + np.trace(R), 1e-12)) / 2
        q = [(R[2, 1] - R[1, 2]) / (4 * qw), (R[0, 2] - R[2, 0]) / (4 * qw), (R[1, 0] - R[0, 1]) / (4 * qw), qw]
        gt.append(f"{t - 0.005:.4f} " + " ".join(f"{x:.9f}" for x in [*M[:3, 3], *q]))
    rgb.append("200.000000 rgb/200.000000.png")  # no depth / pose near it: skipped
    (folder / "rgb.txt").write_text("\n".join(rgb) + "\n")
    (folder / "depth.txt").write_text("\n".join(dep) + "\n")
    (folder / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    s = read_posed(folder)
    assert s.meta["layout"] == "tum" and len(s.views) == 3 and s.meta["skipped"] == ["200.000000.png"]
    np.testing.assert_allclose(s.views[0].K[0], [517.3, 0, 318.6])  # freiburg1 from the folder name
    for v, t in zip(s.views, scene.views):
        np.testing.assert_allclose(v.cam_from_world, t.cam_from_world, atol=1e-6)
        np.testing.assert_allclose(v.gt_depth, t.gt_depth, atol=1e-4)
    np.savetxt(folder / "K.txt", scene.views[0].K)
    np.testing.assert_allclose(read_posed(folder, frames=[0]).views[0].K, scene.views[0].K)


# ------------------------------------------------------------------------------- real data

@pytest.mark.slow
@pytest.mark.realdata
def test_hololens_full(hololens):
    s = read_posed(hololens)
    n_images = len(list((hololens / "images").glob("*.png")))
    assert s.meta["layout"] == "deepvideomvs" and len(s.views) == n_images == 373  # README: 373 frames
    assert len((hololens / "poses.txt").read_text().split("\n")) - 1 == n_images
    assert s.views[0].name == "00003.png" and s.views[-1].name == "00378.png"


@pytest.mark.realdata
def test_hololens_geometry(hololens):
    s = read_posed(hololens, frames=["00003.png", "00004.png", 100])
    assert len(s.views) == 3
    a, b = s.views[0], s.views[1]
    K = [[495.5677570093, 0, 269.5028972], [0, 495.4819626, 169.1941121], [0, 0, 1]]
    np.testing.assert_allclose(a.K, K, atol=1e-6)
    assert a.image.shape == (360, 540, 3) and a.gt_depth.shape == (360, 540)
    v = a.gt_depth[a.gt_depth > 0]
    assert 0.7 < v.size / a.gt_depth.size < 0.85 and 0.3 < v.min() and v.max() < 10
    # reproject a's depth into b and compare with b's depth where both exist
    vv, uu = np.nonzero(a.gt_depth > 0)
    P = np.stack([uu, vv, np.ones_like(uu)], 1) @ np.linalg.inv(a.K).T * a.gt_depth[vv, uu][:, None]
    T = b.cam_from_world @ a.world_from_cam
    Q = P @ T[:3, :3].T + T[:3, 3]
    q = Q @ b.K.T
    ub, vb = np.rint(q[:, 0] / q[:, 2]).astype(int), np.rint(q[:, 1] / q[:, 2]).astype(int)
    ok = (ub >= 0) & (ub < 540) & (vb >= 0) & (vb < 360) & (Q[:, 2] > 0)
    db = b.gt_depth[vb[ok], ub[ok]]
    rel = np.abs(db[db > 0] - Q[ok, 2][db > 0]) / db[db > 0]
    assert rel.size > 50000 and np.median(rel) < 0.02


@pytest.mark.realdata
def test_hololens_read_does_not_modify(hololens, tmp_path):
    # hashing the whole 373-frame tree is slow; hash the files one frame reads
    files = [hololens / "K.txt", hololens / "poses.txt",
             hololens / "images" / "00010.png", hololens / "depth" / "00010.png"]
    before = [hashlib.sha256(p.read_bytes()).hexdigest() for p in files]
    read_posed(hololens, frames=["00010"])
    assert [hashlib.sha256(p.read_bytes()).hexdigest() for p in files] == before
