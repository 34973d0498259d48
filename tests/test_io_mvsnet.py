"""MVSNet-family outputs: read_mvsnet / write_mvsnet against the public writers' byte layout.

The ``ref_*`` functions re-implement, from their public source, the writers and readers of
YoYo000/MVSNet (``preprocess.py``: write_cam, load_cam), alibaba/cascade-stereo and
FangjinhuaWang/PatchmatchNet (``datasets/data_io.py``: save_pfm, read_pfm, read_cam_file,
read_pair_file) and ``colmap2mvsnet.py`` (pair.txt), independently of idnrefine.io.mvsnet.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import tree_hash

from idnrefine.errors import IdnError
from idnrefine.geometry import scale_intrinsics
from idnrefine.io.maps import _read_pfm
from idnrefine.io.mvsnet import cam_text, detect_mvsnet, encode_pfm, pair_text, read_cam, read_mvsnet, write_mvsnet

# ------------------------------------------------------------------ the public code, re-implemented


def ref_save_pfm(filename: Path, image: np.ndarray, scale: float = 1) -> None:
    """PatchmatchNet / CasMVSNet ``save_pfm``."""
    with open(filename, "wb") as file:
        image = np.flipud(image)
        assert image.dtype.name == "float32"
        color = image.ndim == 3 and image.shape[2] == 3
        file.write(b"PF\n" if color else b"Pf\n")
        file.write(f"{image.shape[1]} {image.shape[0]}\n".encode())
        endian = image.dtype.byteorder
        if endian == "<" or endian == "=" and sys.byteorder == "little":
            scale = -scale
        file.write(("%f\n" % scale).encode())  # noqa: UP031 (as the public code writes it)
        image.tofile(file)


def ref_read_pfm(filename: Path) -> np.ndarray:
    """PatchmatchNet ``read_pfm`` (returns (H, W, 1) for 'Pf')."""
    with open(filename, "rb") as file:
        header = file.readline().decode("utf-8").rstrip()
        color = header == "PF"
        assert header in ("PF", "Pf")
        m = re.match(r"^(\d+)\s(\d+)\s$", file.readline().decode("utf-8"))
        assert m
        width, height = map(int, m.groups())
        scale = float(file.readline().rstrip())
        endian = "<" if scale < 0 else ">"
        data = np.fromfile(file, endian + "f")
    return np.flipud(np.reshape(data, (height, width, 3) if color else (height, width, 1)))


def ref_write_cam(file: Path, cam: np.ndarray) -> None:
    """MVSNet / CasMVSNet ``write_cam`` of a (2, 4, 4) cam."""
    with open(file, "w") as f:
        f.write("extrinsic\n")
        for i in range(4):
            for j in range(4):
                f.write(str(cam[0][i][j]) + " ")
            f.write("\n")
        f.write("\n")
        f.write("intrinsic\n")
        for i in range(3):
            for j in range(3):
                f.write(str(cam[1][i][j]) + " ")
            f.write("\n")
        f.write(
            "\n"
            + str(cam[1][3][0])
            + " "
            + str(cam[1][3][1])
            + " "
            + str(cam[1][3][2])
            + " "
            + str(cam[1][3][3])
            + "\n"
        )


def ref_read_cam_file(filename: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PatchmatchNet ``read_cam_file``: by line position."""
    lines = [line.rstrip() for line in Path(filename).read_text().splitlines(keepends=True)]
    extrinsics = np.array(" ".join(lines[1:5]).split(), dtype=np.float64).reshape(4, 4)
    intrinsics = np.array(" ".join(lines[7:10]).split(), dtype=np.float64).reshape(3, 3)
    depth = np.array(lines[11].split(), dtype=np.float64) if len(lines) >= 12 else np.empty(0)
    return intrinsics, extrinsics, depth


def ref_write_pair(path: Path, view_sel: list[list[tuple[int, float]]]) -> None:
    """``colmap2mvsnet.py``'s pair.txt writer."""
    with open(path, "w") as f:
        f.write("%d\n" % len(view_sel))  # noqa: UP031 (as the public code writes it)
        for i, sorted_score in enumerate(view_sel):
            f.write("%d\n%d " % (i, len(sorted_score)))  # noqa: UP031 (as the public code writes it)
            for image_id, s in sorted_score:
                f.write("%d %f " % (image_id, s))  # noqa: UP031 (as the public code writes it)
            f.write("\n")


def ref_read_pair_file(filename: Path) -> list[tuple[int, list[int]]]:
    """PatchmatchNet ``read_pair_file``."""
    data = []
    with open(filename) as f:
        for _ in range(int(f.readline())):
            ref_view = int(f.readline().rstrip())
            src_views = [int(x) for x in f.readline().rstrip().split()[1::2]]
            if src_views:
                data.append((ref_view, src_views))
    return data


def one_line_error(e: pytest.ExceptionInfo, path: Path) -> None:
    msg = str(e.value)
    assert "\n" not in msg and str(path) in msg, msg


# ------------------------------------------------------------------ fixtures


def write_rgb(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), rgb[..., ::-1])


def cam_array(T: np.ndarray, K: np.ndarray, line=(2.0, 0.05, 48.0, 4.4)) -> np.ndarray:
    cam = np.zeros((2, 4, 4))
    cam[0] = T
    cam[1, :3, :3] = K
    cam[1, 3] = line
    return cam


def make_dense(root: Path, scene, *, cams_scale: float = 1.0, maps: Path | None = None, pair=True) -> None:
    """A CasMVSNet-style folder from a synthetic scene (images and cams may be ``cams_scale`` x)."""
    maps = maps or root
    for i, v in enumerate(scene.views):
        img = v.image
        K = v.K
        if cams_scale != 1.0:
            h, w = img.shape[:2]
            img = cv2.resize(img, (int(w * cams_scale), int(h * cams_scale)), interpolation=cv2.INTER_NEAREST)
            K = scale_intrinsics(v.K, cams_scale)
        write_rgb(root / "images" / f"{i:08d}.png", img)
        (root / "cams").mkdir(parents=True, exist_ok=True)
        ref_write_cam(root / "cams" / f"{i:08d}_cam.txt", cam_array(v.cam_from_world, K))
        (maps / "depth_est").mkdir(parents=True, exist_ok=True)
        (maps / "confidence").mkdir(parents=True, exist_ok=True)
        ref_save_pfm(maps / "depth_est" / f"{i:08d}.pfm", v.depth.astype(np.float32))
        ref_save_pfm(maps / "confidence" / f"{i:08d}.pfm", np.full(v.depth.shape, 0.25 * (i + 1), np.float32))
    if pair:
        n = len(scene.views)
        ref_write_pair(root / "pair.txt", [[((i + k) % n, 10.0 - k) for k in range(1, n)] for i in range(n)])


# ------------------------------------------------------------------ byte layouts


def test_pfm_bytes_and_row_order_match_public_save_pfm(tmp_path):
    a = np.arange(12, dtype=np.float32).reshape(3, 4) * 0.5 + 1.0
    ref_save_pfm(tmp_path / "ref.pfm", a)
    ref = (tmp_path / "ref.pfm").read_bytes()
    assert encode_pfm(a) == ref
    head = b"Pf\n4 3\n-1.000000\n"
    assert ref.startswith(head)
    # rows bottom to top: the first stored row is the image's last, little-endian float32
    np.testing.assert_array_equal(np.frombuffer(ref[len(head) : len(head) + 16], "<f4"), a[2])
    np.testing.assert_array_equal(_read_pfm(tmp_path / "ref.pfm"), a)
    (tmp_path / "ours.pfm").write_bytes(encode_pfm(a))
    np.testing.assert_array_equal(ref_read_pfm(tmp_path / "ours.pfm")[..., 0], a)
    # a big-endian file (positive scale) as save_pfm writes it for a '>f4' array
    ref_save_pfm(tmp_path / "be.pfm", a.astype(">f4"))
    assert b"\n1.000000\n" in (tmp_path / "be.pfm").read_bytes()[:20]
    np.testing.assert_array_equal(_read_pfm(tmp_path / "be.pfm"), a)


def test_cam_text_is_write_cam_and_reads_back(tmp_path, synthetic_plane_scene):
    v = synthetic_plane_scene(n_views=1).views[0]
    ref_write_cam(tmp_path / "ref_cam.txt", cam_array(v.cam_from_world, v.K))
    assert cam_text(v.cam_from_world, v.K, [2.0, 0.05, 48.0, 4.4]) == (tmp_path / "ref_cam.txt").read_text()
    T, K, line = read_cam(tmp_path / "ref_cam.txt")
    np.testing.assert_array_equal(T, v.cam_from_world)  # str() of a float64 is exact
    np.testing.assert_array_equal(K, v.K)
    assert line == [2.0, 0.05, 48.0, 4.4]
    (tmp_path / "ours.txt").write_text(cam_text(v.cam_from_world, v.K, line))
    Kr, Tr, depth = ref_read_cam_file(tmp_path / "ours.txt")  # the fusion scripts read by line number
    np.testing.assert_array_equal(Kr, v.K)
    np.testing.assert_array_equal(Tr, v.cam_from_world)
    np.testing.assert_array_equal(depth, line)


def test_pair_text_is_colmap2mvsnet_and_reads_back(tmp_path):
    sel = [[(1, 20.5), (2, 3.25)], [(0, 20.5)], [(0, 3.25), (1, 0.0)]]
    ref_write_pair(tmp_path / "pair.txt", sel)
    assert pair_text(list(enumerate(sel))) == (tmp_path / "pair.txt").read_text()
    assert ref_read_pair_file(tmp_path / "pair.txt") == [(0, [1, 2]), (1, [0]), (2, [0, 1])]


# ------------------------------------------------------------------ reading and writing


def test_casmvsnet_layout_reads_and_round_trips(tmp_path, synthetic_plane_scene):
    scene = synthetic_plane_scene(n_views=3)
    root = tmp_path / "scan1"
    make_dense(root, scene)
    assert detect_mvsnet(root) and not detect_mvsnet(tmp_path)
    before = tree_hash(root)
    s = read_mvsnet(root)
    assert tree_hash(root) == before
    assert [v.name for v in s.views] == ["00000000.png", "00000001.png", "00000002.png"]
    assert s.meta["layout"] == "mvsnet" and s.meta["variant"] == "pytorch"
    assert s.meta["pairs"]["00000000.png"] == ["00000001.png", "00000002.png"]
    for i, (v, t) in enumerate(zip(s.views, scene.views)):
        np.testing.assert_array_equal(v.depth, t.depth)
        np.testing.assert_array_equal(v.confidence, np.full(t.depth.shape, 0.25 * (i + 1), np.float32))
        np.testing.assert_array_equal(v.image, t.image)
        np.testing.assert_array_equal(v.K, t.K)
        np.testing.assert_array_equal(v.cam_from_world, t.cam_from_world)
        assert v.meta["input"] == "network" and v.meta["layout"] == "mvsnet" and v.meta["view_id"] == i
        assert (v.meta["depth_min"], v.meta["depth_max"]) == (2.0, 4.4) and v.meta["depth_range_source"] == "cam"
        assert v.meta["pair_scores"] == [9.0, 8.0]
    # written back: every map, cam and pair.txt byte for byte as read
    out = write_mvsnet(s, tmp_path / "out")
    for i in range(3):
        for rel in (f"depth_est/{i:08d}.pfm", f"confidence/{i:08d}.pfm", f"cams/{i:08d}_cam.txt"):
            assert (out / rel).read_bytes() == (root / rel).read_bytes(), rel
    assert (out / "pair.txt").read_bytes() == (root / "pair.txt").read_bytes()
    # the public readers read what we wrote
    assert ref_read_pair_file(out / "pair.txt") == ref_read_pair_file(root / "pair.txt")
    np.testing.assert_array_equal(ref_read_pfm(out / "depth_est/00000001.pfm")[..., 0], scene.views[1].depth)
    # refined maps replace the view's own; images are JPEG (the fusion scripts read images/*.jpg)
    refined = {v.name: v.depth * 1.5 for v in s.views}
    out2 = write_mvsnet(s, tmp_path / "out2", depth=refined, confidence={s.views[0].name: np.zeros((48, 64))})
    np.testing.assert_array_equal(_read_pfm(out2 / "depth_est/00000002.pfm"), scene.views[2].depth * 1.5)
    assert not _read_pfm(out2 / "confidence/00000000.pfm").any()
    again = read_mvsnet(out2)
    assert [v.name for v in again.views] == ["00000000.jpg", "00000001.jpg", "00000002.jpg"]
    assert np.abs(again.views[0].image.astype(int) - scene.views[0].image).mean() < 40  # JPEG of noise
    out3 = write_mvsnet(again, tmp_path / "out3")  # a JPEG that decodes to the view's image is copied
    assert (out3 / "images/00000001.jpg").read_bytes() == (out2 / "images/00000001.jpg").read_bytes()


def test_full_size_cams_are_brought_to_the_depth_grid(tmp_path, synthetic_plane_scene):
    """PatchmatchNet / MVSNet_pytorch: images and cams at full size in ROOT, maps elsewhere."""
    scene = synthetic_plane_scene(n_views=2)
    root, maps = tmp_path / "scan", tmp_path / "outputs" / "scan"
    make_dense(root, scene, cams_scale=2.0, maps=maps)
    ramp = np.repeat(np.repeat((np.arange(128) * 2).astype(np.uint8)[None, :, None], 96, 0), 3, 2)
    write_rgb(root / "images" / "00000000.png", ramp)  # value = 2 x (full-size column)
    K_full = scale_intrinsics(scene.views[0].K, 2.0)
    net = read_mvsnet(root, maps=maps)
    v = net.views[0]
    assert v.image.shape == (48, 64, 3) and v.depth.shape == (48, 64)
    np.testing.assert_allclose(v.K, np.diag([0.5, 0.5, 1.0]) @ K_full)  # K[:2] *= s, as the networks do
    # depth pixel u lies on the ray of full-size column u / s = 2u: the image there shows 2 * 2u
    np.testing.assert_allclose(v.image[10, 5:60, 0], 4 * np.arange(5, 60), atol=1)
    res = read_mvsnet(root, maps=maps, intrinsics="resize").views[0]
    np.testing.assert_allclose(res.K, scale_intrinsics(K_full, 0.5))
    np.testing.assert_allclose(res.image[10, 5:60, 0], 4 * np.arange(5, 60) + 1, atol=1)  # area mean of 2u, 2u+1
    assert res.meta["image_size"] == [128, 96]


def test_tensorflow_mvsnet_layout(tmp_path, synthetic_plane_scene):
    scene = synthetic_plane_scene(n_views=2)
    dense = tmp_path / "dense"
    out = dense / "depths_mvsnet"
    out.mkdir(parents=True)
    for i, v in enumerate(scene.views):
        ref_save_pfm(out / f"{i:08d}_init.pfm", v.depth.astype(np.float32))
        ref_save_pfm(out / f"{i:08d}_prob.pfm", np.full(v.depth.shape, 0.5, np.float32))
        write_rgb(out / f"{i:08d}.jpg", v.image)
        ref_write_cam(out / f"{i:08d}.txt", cam_array(v.cam_from_world, v.K, (2.0, 0.1, 0.0, 0.0)))
    ref_write_pair(dense / "pair.txt", [[(1, 1.0)], [(0, 1.0)]])
    assert detect_mvsnet(dense)
    s = read_mvsnet(dense)
    assert s.meta["variant"] == "tensorflow" and [v.name for v in s.views] == ["00000000.jpg", "00000001.jpg"]
    np.testing.assert_array_equal(s.views[1].depth, scene.views[1].depth)
    assert float(s.views[0].confidence.mean()) == 0.5
    assert s.meta["pairs"] == {"00000000.jpg": ["00000001.jpg"], "00000001.jpg": ["00000000.jpg"]}
    v = s.views[0]  # "2.0 0.1 0.0 0.0": no usable max, so the depth map's own range
    assert v.meta["depth_range_source"] == "depth map" and v.meta["depth_max"] == float(scene.views[0].depth.max())
    assert read_mvsnet(out).meta["variant"] == "tensorflow"


def test_confidence_variants_and_depth_lines(tmp_path, synthetic_plane_scene):
    scene = synthetic_plane_scene(n_views=2)
    root = tmp_path / "s"
    make_dense(root, scene)
    conf = root / "confidence"
    for p in conf.iterdir():
        p.unlink()
    h, w = scene.views[0].depth.shape
    ref_save_pfm(conf / "00000000_stage1.pfm", np.full((h, w), 0.1, np.float32))
    ref_save_pfm(conf / "00000000_stage2.pfm", np.full((h, w), 0.2, np.float32))
    ref_save_pfm(conf / "00000000_stage3.pfm", np.full((h // 2, w // 2), 0.3, np.float32))  # smaller: nearest
    np.save(conf / "00000001.npy", np.stack([np.full((h, w), 0.4), np.full((h, w), 0.9)], -1).astype(np.float32))
    ref_write_cam(root / "cams" / "00000001_cam.txt", cam_array(scene.views[1].cam_from_world, scene.views[1].K))
    (root / "cams" / "00000001_cam.txt").write_text(
        (root / "cams" / "00000001_cam.txt").read_text().rsplit("\n\n", 1)[0] + "\n\n3.0 0.5 2.0\n"
    )
    s = read_mvsnet(root)
    np.testing.assert_allclose(s.views[0].confidence, 0.3)
    assert s.views[0].meta["confidence_files"] == ["00000000_stage1.pfm", "00000000_stage2.pfm", "00000000_stage3.pfm"]
    np.testing.assert_allclose(s.views[1].confidence, 0.9)
    assert (s.views[1].meta["depth_min"], s.views[1].meta["depth_max"]) == (3.0, 4.0)  # min + interval * num
    assert [v.name for v in read_mvsnet(root, frames=[1]).views] == ["00000001.png"]
    assert [v.name for v in read_mvsnet(root, frames=["00000000"]).views] == ["00000000.png"]


# ------------------------------------------------------------------ bad input


def test_bad_inputs_each_name_the_file(tmp_path, synthetic_plane_scene):
    scene = synthetic_plane_scene(n_views=3)
    root = tmp_path / "s"
    make_dense(root, scene)
    read_mvsnet(root)

    depth = root / "depth_est" / "00000001.pfm"
    good = depth.read_bytes()
    depth.write_bytes(good[:-7])
    with pytest.raises(IdnError, match="truncated") as e:
        read_mvsnet(root)
    one_line_error(e, depth)
    depth.write_bytes(good)

    cam = root / "cams" / "00000002_cam.txt"
    text = cam.read_text()
    lines = text.splitlines(keepends=True)
    cam.write_text("".join(lines[:3] + lines[4:]))  # an extrinsic row missing
    with pytest.raises(IdnError, match="extrinsic") as e:
        read_mvsnet(root)
    one_line_error(e, cam)
    cam.write_text(text.replace("intrinsic\n", ""))
    with pytest.raises(IdnError, match="no 'intrinsic' line") as e:
        read_mvsnet(root)
    one_line_error(e, cam)
    cam.write_text(text.replace("\n\n2.0 0.05", "\n\n2.0 abc"))
    with pytest.raises(IdnError, match="'abc' is not a number") as e:
        read_mvsnet(root)
    one_line_error(e, cam)
    cam.write_text(text)

    pair = root / "pair.txt"
    ptext = pair.read_text()
    pair.write_text(ptext.replace("0\n2 1 ", "0\n2 7 "))  # view 0's best source: a view that does not exist
    with pytest.raises(IdnError, match="names view 7, which has no depth map") as e:
        read_mvsnet(root)
    one_line_error(e, pair)
    pair.write_text(ptext.rsplit(" ", 3)[0])
    with pytest.raises(IdnError, match="ends early") as e:
        read_mvsnet(root)
    one_line_error(e, pair)
    pair.write_text(ptext + "5\n")
    with pytest.raises(IdnError, match="1 values after the 3 views") as e:
        read_mvsnet(root)
    one_line_error(e, pair)
    pair.write_text(ptext)

    img = root / "images" / "00000000.png"
    write_rgb(img, np.zeros((40, 80, 3), np.uint8))
    with pytest.raises(IdnError, match="another aspect ratio") as e:
        read_mvsnet(root)
    one_line_error(e, img)
    img.unlink()
    with pytest.raises(IdnError, match="image not found") as e:
        read_mvsnet(root)
    one_line_error(e, root / "images")
    write_rgb(img, scene.views[0].image)

    with pytest.raises(IdnError, match="no MVSNet depth maps"):
        read_mvsnet(tmp_path / "s" / "cams")
    with pytest.raises(IdnError, match="frames not in this folder: 9"):
        read_mvsnet(tmp_path / "s", frames=[9])
    with pytest.raises(IdnError, match="not found"):
        read_mvsnet(tmp_path / "nowhere")


def test_writer_refuses_clashing_ids_and_missing_depth(tmp_path, synthetic_plane_scene):
    views = synthetic_plane_scene(n_views=2).views
    views[1].meta["view_id"] = 0
    with pytest.raises(IdnError, match="would both be written as view 00000000"):
        write_mvsnet(views, tmp_path / "a")
    views[1].meta["view_id"] = 1
    views[1].depth = None
    with pytest.raises(IdnError, match="no depth map"):
        write_mvsnet(views, tmp_path / "b")
    views[1].depth = views[0].depth
    with pytest.raises(IdnError, match="names 'x.png', which is not written"):
        write_mvsnet(views, tmp_path / "c", pairs={"000.png": ["x.png"]})
    out = write_mvsnet(views, tmp_path / "d")  # no pairs known: every view listed with no sources
    assert (out / "pair.txt").read_text() == "2\n0\n0 \n1\n0 \n"
    _, _, line = read_cam(out / "cams" / "00000000_cam.txt")
    d = views[0].depth
    assert line == [float(d.min()), (float(d.max()) - float(d.min())) / 191, 192.0, float(d.max())]
