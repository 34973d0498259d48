"""OpenMVS .dmap: read_openmvs / write_dmap against the public saveDMAP / loadDMAP byte layout.

``ref_save_dmap_dr`` / ``ref_load_dmap_dr`` re-implement cdcseacave/openMVS
``scripts/python/MvsUtils.py`` @5a2c24db (the "DR" float32 format); ``ref_save_dmap_d2`` /
``ref_load_dmap_d2`` the same file @1ccc1fa6 (the "D2" format: half depth scaled by 2^-depthExp,
octahedral int16 normals, uint8 confidence over confScale), independently of idnrefine.io.openmvs.
"""

from __future__ import annotations

import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import tree_hash

from idnrefine.errors import IdnError
from idnrefine.io.openmvs import (
    CONF_ADJUSTED,
    decode_normals,
    detect_openmvs,
    read_dmap,
    read_openmvs,
    write_dmap,
)
from idnrefine.records import View

# ------------------------------------------------------------------ the public code, re-implemented


def ref_scale_K(K, sx, sy):
    return np.array(
        [
            [K[0, 0] * sx, K[0, 1] * sx, (K[0, 2] + 0.5) * sx - 0.5],
            [0.0, K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5],
            [0, 0, 1.0],
        ]
    )


def _ref_common(dmap, data, magic: bytes, reserve_or_exp, dtype):
    dmap.write(magic)
    content_type = 1 + 2 * ("normal_map" in data) + 4 * ("confidence_map" in data) + 8 * ("views_map" in data)
    dmap.write(np.array([content_type], dtype=np.uint8))
    dmap.write(np.array([reserve_or_exp], dtype=dtype))
    dmap.write(np.array([data["image_width"], data["image_height"]], dtype=np.uint32))
    dmap.write(np.array([data["depth_width"], data["depth_height"]], dtype=np.uint32))


def ref_save_dmap_dr(data: dict, path: Path) -> None:
    with open(path, "wb") as dmap:
        _ref_common(dmap, data, b"DR", 0, np.uint8)
        dmap.write(np.array([data["depth_min"], data["depth_max"]], dtype=np.float32))
        name = data["file_name"]
        dmap.write(np.array([len(name)], dtype=np.uint16))
        dmap.write(name.encode())
        ids = [data["reference_view_id"]] + data["neighbor_view_ids"]
        dmap.write(np.array([len(ids)], dtype=np.uint32))
        dmap.write(np.array(ids, dtype=np.uint32))
        data["K"].astype(np.float64).tofile(dmap)
        data["R"].astype(np.float64).tofile(dmap)
        data["C"].astype(np.float64).tofile(dmap)
        data["depth_map"].astype(np.float32).tofile(dmap)
        if "normal_map" in data:
            data["normal_map"].astype(np.float32).tofile(dmap)
        if "confidence_map" in data:
            data["confidence_map"].astype(np.float32).tofile(dmap)


def ref_load_dmap_dr(path: Path) -> dict:
    with open(path, "rb") as dmap:
        assert dmap.read(2).decode() == "DR"
        content = np.frombuffer(dmap.read(1), np.uint8)[0]
        dmap.read(1)
        iw, ih = np.frombuffer(dmap.read(8), np.uint32)
        dw, dh = np.frombuffer(dmap.read(8), np.uint32)
        dmin, dmax = np.frombuffer(dmap.read(8), np.float32)
        name = dmap.read(np.frombuffer(dmap.read(2), np.uint16)[0]).decode()
        n = np.frombuffer(dmap.read(4), np.uint32)[0]
        ids = np.frombuffer(dmap.read(4 * n), np.uint32)
        K = np.frombuffer(dmap.read(72), np.float64).reshape(3, 3)
        R = np.frombuffer(dmap.read(72), np.float64).reshape(3, 3)
        C = np.frombuffer(dmap.read(24), np.float64)
        out = {"type": content, "size": (iw, ih, dw, dh), "range": (dmin, dmax), "file_name": name, "ids": ids}
        out.update(K=K, R=R, C=C)
        out["depth_map"] = np.frombuffer(dmap.read(4 * dw * dh), np.float32).reshape(dh, dw)
        if content in (3, 7, 11, 15):
            out["normal_map"] = np.frombuffer(dmap.read(12 * dw * dh), np.float32).reshape(dh, dw, 3)
        if content in (5, 7, 13, 15):
            out["confidence_map"] = np.frombuffer(dmap.read(4 * dw * dh), np.float32).reshape(dh, dw)
        assert dmap.read() == b""
    return out


def ref_encode_normal_map(normal_map):
    n = normal_map.astype(np.float32)
    l1 = np.abs(n).sum(axis=-1, keepdims=True)
    invalid = l1[..., 0] <= 0.0
    p = np.divide(n, l1, out=np.zeros_like(n), where=l1 > 0)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    folded = z < 0.0
    xf = np.where(folded, np.copysign(1.0 - np.abs(y), x), x)
    yf = np.where(folded, np.copysign(1.0 - np.abs(x), y), y)
    oct_ = np.floor(np.clip(np.stack([xf, yf], axis=-1), -1.0, 1.0) * 32767.0 + 0.5).astype(np.int16)
    oct_[invalid] = -32768
    return oct_


def ref_decode_normal_map(oct_):
    invalid = np.logical_and(oct_[..., 0] == -32768, oct_[..., 1] == -32768)
    p = np.clip(oct_.astype(np.float32) / 32767.0, -1.0, 1.0)
    x, y = p[..., 0], p[..., 1]
    z = 1.0 - np.abs(x) - np.abs(y)
    folded = z < 0.0
    xf = np.where(folded, np.copysign(1.0 - np.abs(y), x), x)
    yf = np.where(folded, np.copysign(1.0 - np.abs(x), y), y)
    nm = np.stack([xf, yf, z], axis=-1)
    norm = np.linalg.norm(nm, axis=-1, keepdims=True)
    nm = np.divide(nm, norm, out=np.zeros_like(nm), where=norm > 0)
    nm[invalid] = 0.0
    return nm


def ref_save_dmap_d2(data: dict, path: Path) -> None:
    depth_map = np.asarray(data["depth_map"], dtype=np.float32)
    max_depth = depth_map.max(initial=0.0)
    depth_exp = int(np.clip(np.floor(np.log2(max_depth)), -100, 100)) if np.isfinite(max_depth) and max_depth > 0 else 0
    q = 1.0 / 1024.0
    depth_min = data["depth_min"] * (1.0 - q) if np.isfinite(data["depth_min"]) else data["depth_min"]
    depth_max = data["depth_max"] * (1.0 + q) if np.isfinite(data["depth_max"]) else data["depth_max"]
    conf_scale = 1.0
    if "confidence_map" in data:
        max_conf = np.asarray(data["confidence_map"], dtype=np.float32).max(initial=0.0)
        if np.isfinite(max_conf) and max_conf > 0:
            conf_scale = float(max_conf)
    with open(path, "wb") as dmap:
        _ref_common(dmap, data, b"D2", depth_exp, np.int8)
        dmap.write(np.array([depth_min, depth_max], dtype=np.float32))
        dmap.write(np.array([conf_scale], dtype=np.float32))
        name = data["file_name"]
        dmap.write(np.array([len(name)], dtype=np.uint16))
        dmap.write(name.encode())
        ids = [data["reference_view_id"]] + data["neighbor_view_ids"]
        dmap.write(np.array([len(ids)], dtype=np.uint32))
        dmap.write(np.array(ids, dtype=np.uint32))
        np.array(data["K"], dtype=np.float64).tofile(dmap)
        np.array(data["R"], dtype=np.float64).tofile(dmap)
        np.array(data["C"], dtype=np.float64).tofile(dmap)
        np.ldexp(depth_map, -depth_exp).astype(np.float16).tofile(dmap)
        if "normal_map" in data:
            ref_encode_normal_map(np.asarray(data["normal_map"])).tofile(dmap)
        if "confidence_map" in data:
            c = np.asarray(data["confidence_map"], dtype=np.float32)
            np.rint(np.clip(c * (255.0 / conf_scale), 0.0, 255.0)).astype(np.uint8).tofile(dmap)


def ref_load_dmap_d2(path: Path) -> dict:
    with open(path, "rb") as dmap:
        assert dmap.read(2).decode() == "D2"
        content = np.frombuffer(dmap.read(1), np.uint8)[0]
        depth_exp = np.frombuffer(dmap.read(1), np.int8)[0]
        iw, ih = np.frombuffer(dmap.read(8), np.uint32)
        dw, dh = np.frombuffer(dmap.read(8), np.uint32)
        dmin, dmax = np.frombuffer(dmap.read(8), np.float32)
        conf_scale = np.frombuffer(dmap.read(4), np.float32)[0]
        name = dmap.read(np.frombuffer(dmap.read(2), np.uint16)[0]).decode()
        n = np.frombuffer(dmap.read(4), np.uint32)[0]
        ids = np.frombuffer(dmap.read(4 * n), np.uint32)
        K = np.frombuffer(dmap.read(72), np.float64).reshape(3, 3)
        R = np.frombuffer(dmap.read(72), np.float64).reshape(3, 3)
        C = np.frombuffer(dmap.read(24), np.float64)
        out = {"type": content, "exp": depth_exp, "size": (iw, ih, dw, dh), "range": (dmin, dmax), "scale": conf_scale}
        out.update(file_name=name, ids=ids, K=K, R=R, C=C, depth_K=ref_scale_K(K, dw / iw, dh / ih))
        h = np.frombuffer(dmap.read(2 * dw * dh), np.float16).reshape(dh, dw)
        out["depth_map"] = np.ldexp(h.astype(np.float32), depth_exp)
        if content in (3, 7, 11, 15):
            out["normal_map"] = ref_decode_normal_map(
                np.frombuffer(dmap.read(4 * dw * dh), np.int16).reshape(dh, dw, 2)
            )
        if content in (5, 7, 13, 15):
            u = np.frombuffer(dmap.read(dw * dh), np.uint8).reshape(dh, dw)
            out["confidence_map"] = u.astype(np.float32) * (conf_scale / 255.0)
        assert dmap.read() == b""
    return out


# ------------------------------------------------------------------ test data


def rotation(rx: float, ry: float) -> np.ndarray:
    cx, sx, cy, sy = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry)
    return np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]]) @ np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])


def sample(h=5, w=6, image=(12, 10), seed=0) -> dict:
    """A saveDMAP ``data`` dict: depth with holes, unit normals facing the camera, confidence in [0, 1]."""
    rng = np.random.default_rng(seed)
    depth = rng.uniform(2.0, 5.0, (h, w)).astype(np.float32)
    depth[0, 0] = depth[3, 2] = 0.0
    ab = rng.uniform(-0.5, 0.5, (h, w, 2))
    n = np.concatenate([ab, -np.ones((h, w, 1))], -1)
    n = (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32)
    n[depth == 0] = 0.0
    conf = rng.uniform(0.05, 0.95, (h, w)).astype(np.float32)
    conf[depth == 0] = 0.0
    iw, ih = image
    K = np.array([[9.5, 0, (iw - 1) / 2 + 0.3], [0, 9.25, (ih - 1) / 2 - 0.2], [0, 0, 1.0]])
    return {
        "image_width": iw,
        "image_height": ih,
        "depth_width": w,
        "depth_height": h,
        "depth_min": float(depth[depth > 0].min()),
        "depth_max": float(depth.max()),
        "file_name": "../images/0001.png",
        "reference_view_id": 3,
        "neighbor_view_ids": [1, 5],
        "K": K,
        "R": rotation(0.2, -0.3),
        "C": np.array([0.5, -1.0, 2.0]),
        "depth_map": depth,
        "normal_map": n,
        "confidence_map": conf,
    }


def fresh_view(data: dict) -> View:
    """The same maps as a View of our own (no OpenMVS meta), at the depth map's resolution."""
    T = np.eye(4)
    T[:3, :3] = data["R"]
    T[:3, 3] = -data["R"] @ data["C"]
    h, w = data["depth_map"].shape
    return View(
        name="0001.png",
        image=np.zeros((h, w, 3), np.uint8),
        K=data["K"].copy(),
        cam_from_world=T,
        depth=data["depth_map"].copy(),
        normal=data["normal_map"].copy(),
        confidence=data["confidence_map"].copy(),
    )


def as_ours(data: dict, view: View) -> dict:
    """``data`` as our writer describes a fresh view: image size = depth size, pose from the View."""
    d = dict(data)
    h, w = view.depth.shape
    T = view.cam_from_world
    d.update(image_width=w, image_height=h, file_name="0001.png", reference_view_id=0, neighbor_view_ids=[])
    d.update(R=T[:3, :3].copy(), C=-T[:3, :3].T @ T[:3, 3], K=view.K)
    return d


def one_line_error(e: pytest.ExceptionInfo, path: Path) -> None:
    msg = str(e.value)
    assert "\n" not in msg and str(path) in msg, msg


def write_image(path: Path, wh=(12, 10)) -> np.ndarray:
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.random.default_rng(5).integers(0, 255, (wh[1], wh[0], 3)).astype(np.uint8)
    cv2.imwrite(str(path), img[..., ::-1])
    return img


# ------------------------------------------------------------------ "DR"


def test_old_format_written_by_saveDMAP_reads_and_writes_back_byte_for_byte(tmp_path):
    data = sample()
    folder = tmp_path / "dense"
    folder.mkdir()
    ref_save_dmap_dr(data, folder / "depth0003.dmap")
    img = write_image(tmp_path / "images" / "0001.png")
    assert detect_openmvs(folder) and detect_openmvs(folder / "depth0003.dmap") and not detect_openmvs(tmp_path)
    before = tree_hash(tmp_path)
    s = read_openmvs(folder)
    assert tree_hash(tmp_path) == before
    assert s.meta == {"layout": "openmvs", "formats": ["old"]}
    (v,) = s.views
    assert v.name == "0001.png" and v.image_path == folder / "../images/0001.png"
    assert v.meta["input"] == "openmvs" and v.meta["neighbours"] == [1, 5] and v.meta["view_id"] == 3
    assert not v.meta["image_missing"] and v.meta["dmap_format"] == "old"
    # K is for the 12x10 image: scaled to the 6x5 depth map with pixel centres at integers
    np.testing.assert_array_equal(v.K, ref_scale_K(data["K"], 0.5, 0.5))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = data["R"], -data["R"] @ data["C"]
    np.testing.assert_array_equal(v.cam_from_world, T)
    np.testing.assert_array_equal(v.depth, data["depth_map"])
    np.testing.assert_array_equal(v.normal, data["normal_map"])
    np.testing.assert_array_equal(v.confidence, data["confidence_map"])
    np.testing.assert_array_equal(v.image, cv2.resize(img, (6, 5), interpolation=cv2.INTER_AREA))
    # what was read writes back to the same bytes
    write_dmap(tmp_path / "back.dmap", v)
    assert (tmp_path / "back.dmap").read_bytes() == (folder / "depth0003.dmap").read_bytes()


def test_old_format_writer_bytes_equal_saveDMAP_for_the_same_data(tmp_path):
    data = sample(image=(6, 5))
    view = fresh_view(data)
    write_dmap(tmp_path / "ours.dmap", view, fmt="old")
    ref_save_dmap_dr(as_ours(data, view), tmp_path / "ref.dmap")
    ours = (tmp_path / "ours.dmap").read_bytes()
    assert ours == (tmp_path / "ref.dmap").read_bytes()
    # the header fields, as the public loader sees them
    r = ref_load_dmap_dr(tmp_path / "ours.dmap")
    assert r["type"] == 7 and r["size"] == (6, 5, 6, 5) and r["file_name"] == "0001.png" and list(r["ids"]) == [0]
    assert r["range"] == (np.float32(data["depth_min"]), np.float32(data["depth_max"]))
    assert struct.unpack("<2sBBIIIIff", ours[:28])[:3] == (b"DR", 7, 0)
    # without normals or confidence: the content type says so
    view.normal = view.confidence = None
    write_dmap(tmp_path / "depth_only.dmap", view)
    assert ref_load_dmap_dr(tmp_path / "depth_only.dmap")["type"] == 1


# ------------------------------------------------------------------ "D2"


def test_new_format_written_by_saveDMAP_reads(tmp_path):
    data = sample()
    ref_save_dmap_d2(data, tmp_path / "depth0003.dmap")
    ref = ref_load_dmap_d2(tmp_path / "depth0003.dmap")
    (v,) = read_openmvs(tmp_path / "depth0003.dmap").views
    assert v.meta["dmap_format"] == "new" and v.meta["image_missing"]  # ../images/0001.png is not there
    assert v.image.shape == (5, 6, 3) and (v.image == 128).all()
    np.testing.assert_array_equal(v.K, ref["depth_K"])
    np.testing.assert_array_equal(v.depth, ref["depth_map"])  # half x 2^depthExp, exactly
    np.testing.assert_allclose(v.depth, data["depth_map"], rtol=2**-11)
    np.testing.assert_array_equal(v.confidence, ref["confidence_map"])
    np.testing.assert_allclose(v.normal, ref["normal_map"], atol=1e-6)  # OpenMVS's C++ decoder vs the Python one
    np.testing.assert_allclose(v.normal, data["normal_map"], atol=1e-4)
    assert not v.normal[0, 0].any() and v.depth[0, 0] == 0  # the sentinel: no normal
    assert v.meta["depth_range"] == [float(x) for x in ref["range"]]
    assert v.meta["neighbours"] == [1, 5]


def test_new_format_writer_bytes_equal_saveDMAP_for_the_same_data(tmp_path):
    data = sample(image=(6, 5), seed=3)
    view = fresh_view(data)
    write_dmap(tmp_path / "ours.dmap", view, fmt="new")
    ref_save_dmap_d2(as_ours(data, view), tmp_path / "ref.dmap")
    ours = (tmp_path / "ours.dmap").read_bytes()
    assert ours == (tmp_path / "ref.dmap").read_bytes()
    magic, typ, exp, iw, ih, dw, dh, dmin, dmax, scale = struct.unpack("<2sBbIIIIfff", ours[:32])
    assert (magic, typ, iw, ih, dw, dh) == (b"D2", 7, 6, 5, 6, 5)
    assert exp == 2  # depths up to 5 m: ilogb(5) = 2, stored as d / 4 in [0.5, 1.25]
    assert dmin == np.float32(data["depth_min"]) * np.float32(1023 / 1024)
    assert dmax == np.float32(data["depth_max"]) * np.float32(1025 / 1024)
    assert scale == np.float32(data["confidence_map"].max())
    # read back, written again: the quantised maps are stable
    (again,) = read_openmvs(tmp_path / "ours.dmap").views
    write_dmap(tmp_path / "again.dmap", again)
    b2 = read_dmap(tmp_path / "again.dmap")
    np.testing.assert_array_equal(b2.depth, again.depth)
    np.testing.assert_allclose(b2.normal, again.normal, atol=1e-4)
    np.testing.assert_allclose(b2.confidence, again.confidence, atol=0.5 / 255 * scale + 1e-7)


def test_normal_codes_decode_to_unit_vectors():
    n = np.array([[[0, 0, -1], [0.6, 0, -0.8], [0, -0.6, 0.8], [-1, 0, 0], [0, 0, 0]]], np.float32)
    from idnrefine.io.openmvs import encode_normals

    codes = encode_normals(n)
    assert tuple(codes[0, 4]) == (-32768, -32768)
    np.testing.assert_allclose(decode_normals(codes), n, atol=1e-4)


def test_formats_convert_and_confidence_is_normalised(tmp_path):
    data = sample(image=(6, 5), seed=1)
    data["confidence_map"] = data["confidence_map"] * 3.5  # FilterDepthMap's summed confidences
    data["normal_map"][1, 1] *= -1  # one normal facing away from the camera
    ref_save_dmap_dr(data, tmp_path / "depth0000.dmap")
    (v,) = read_openmvs(tmp_path).views
    top = float(data["confidence_map"].max())
    assert v.meta["confidence_scale"] == top and v.meta["confidence_raw_max"] == top
    np.testing.assert_allclose(v.confidence, data["confidence_map"] / np.float32(top), rtol=1e-6)
    assert v.confidence.max() == 1.0
    np.testing.assert_array_equal(v.normal[1, 1], -data["normal_map"][1, 1])  # flipped to face the camera
    write_dmap(tmp_path / "new.dmap", v, fmt="new")
    (w,) = read_openmvs(tmp_path / "new.dmap").views
    assert w.meta["dmap_format"] == "new"
    np.testing.assert_allclose(w.depth, v.depth, rtol=2**-11)
    np.testing.assert_allclose(w.confidence, v.confidence, atol=0.5 / 255 + 1e-7)
    np.testing.assert_allclose(w.normal, v.normal, atol=1e-4)
    np.testing.assert_array_equal(w.cam_from_world, v.cam_from_world)
    np.testing.assert_array_equal(w.K, v.K)


def test_flag_bits_are_masked_and_images_found_under_image_root(tmp_path):
    data = sample(seed=2)
    data["file_name"] = "C:\\work\\images\\0001.png"  # a Windows OpenMVS path
    ref_save_dmap_d2(data, tmp_path / "depth0007.dmap")
    raw = bytearray((tmp_path / "depth0007.dmap").read_bytes())
    raw[2] |= CONF_ADJUSTED  # newer OpenMVS: the confidence was recalibrated
    (tmp_path / "depth0007.dmap").write_bytes(bytes(raw))
    img = write_image(tmp_path / "pics" / "0001.png")
    (v,) = read_openmvs(tmp_path, image_root=tmp_path / "pics").views
    assert v.meta["conf_adjusted"] and v.normal is not None and v.confidence is not None
    assert v.name == "0001.png" and not v.meta["image_missing"]
    np.testing.assert_array_equal(v.image, cv2.resize(img, (6, 5), interpolation=cv2.INTER_AREA))
    assert [x.meta["dmap"] for x in read_openmvs(tmp_path, frames=[3]).views] == ["depth0007.dmap"]
    assert len(read_openmvs(tmp_path, frames=["depth0007"]).views) == 1
    with pytest.raises(IdnError, match="frames not in these depth maps: 4"):
        read_openmvs(tmp_path, frames=[4])


# ------------------------------------------------------------------ bad input


def test_bad_files_each_give_one_error_naming_the_file(tmp_path):
    data = sample()
    good = tmp_path / "good.dmap"
    ref_save_dmap_dr(data, good)
    raw = good.read_bytes()
    bad = tmp_path / "bad" / "depth0000.dmap"
    bad.parent.mkdir()

    cases = {
        "wrong magic": (b"XX" + raw[2:], "not an OpenMVS depth map"),
        "truncated": (raw[:-9], "truncated OpenMVS depth map"),
        "truncated header": (raw[:20], "truncated"),
        "trailing": (raw + b"\0\0", "2 bytes after the maps"),
        "no depth": (raw[:2] + bytes([6]) + raw[3:], "without a depth map"),
        "image smaller than depth": (raw[:4] + struct.pack("<II", 3, 3) + raw[12:], "image must be >= depth"),
    }
    for what, (content, message) in cases.items():
        bad.write_bytes(content)
        with pytest.raises(IdnError, match=message) as e:
            read_openmvs(bad.parent)
        one_line_error(e, bad)
        assert not detect_openmvs(bad.parent) or what != "wrong magic"

    off = 28 + 2 + len(data["file_name"])  # the view id count follows the header and the image name
    bad.write_bytes(raw[:off] + struct.pack("<I", 0) + raw[off + 4 :])
    with pytest.raises(IdnError, match="0 view ids") as e:
        read_openmvs(bad)
    one_line_error(e, bad)

    ref_save_dmap_dr(dict(data, file_name="images/.."), bad)  # a name whose last component climbs out
    with pytest.raises(IdnError, match="climbs out") as e:
        read_openmvs(bad)
    one_line_error(e, bad)
    ref_save_dmap_dr(dict(data, file_name="../../elsewhere/0001.png"), bad)  # reading from above is fine
    assert read_openmvs(bad).views[0].name == "0001.png"

    (tmp_path / "empty").mkdir()
    with pytest.raises(IdnError, match=r"no OpenMVS depth maps \(\*.dmap\)") as e:
        read_openmvs(tmp_path / "empty")
    one_line_error(e, tmp_path / "empty")
    with pytest.raises(IdnError, match="not found"):
        read_openmvs(tmp_path / "nowhere.dmap")
