"""save_map / load_map: every format and kind, the missing-value rules and bad files."""

from __future__ import annotations

import numpy as np
import pytest

from idnrefine.errors import IdnError
from idnrefine.io.maps import load_map, save_map

FORMATS = [".npy", ".exr", ".pfm", ".png", ".bin"]
RNG = np.random.default_rng(0)
H, W = 11, 17


def sample(kind: str) -> np.ndarray:
    if kind == "depth":
        d = RNG.uniform(0.3, 9.0, (H, W)).astype(np.float32)
        d[2, 3] = 0.0
        return d
    if kind == "confidence":
        return RNG.random((H, W)).astype(np.float32)
    n = RNG.normal(size=(H, W, 3))
    n[..., 2] = -np.abs(n[..., 2]) - 0.1
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return n.astype(np.float32)


TOL = {  # PNG quantises; the float formats are exact
    ("depth", ".png"): 0.5e-3 + 1e-6,
    ("confidence", ".png"): 0.5 / 65535 + 1e-7,
    ("normal", ".png"): 1e-4,
}


@pytest.mark.parametrize("suffix", FORMATS)
@pytest.mark.parametrize("kind", ["depth", "normal", "confidence"])
def test_roundtrip(tmp_path, kind, suffix):
    a = sample(kind)
    p = tmp_path / f"m{suffix}"
    save_map(p, a, kind=kind)
    b = load_map(p, kind=kind)
    assert b.dtype == np.float32 and b.shape == a.shape
    np.testing.assert_allclose(b, a, atol=TOL.get((kind, suffix), 0.0), rtol=0)
    if kind == "depth":
        assert b[2, 3] == 0.0
    assert sorted(x.name for x in tmp_path.iterdir()) == [p.name]  # no temp file left behind


def test_png_depth_scale(tmp_path):
    import cv2

    d = np.full((4, 4), 1.25, np.float32)
    save_map(tmp_path / "d.png", d, kind="depth", depth_scale=5000)
    raw = cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw[0, 0] == 6250
    np.testing.assert_allclose(load_map(tmp_path / "d.png", kind="depth", depth_scale=5000), 1.25)
    with pytest.raises(IdnError, match="16-bit"):
        save_map(tmp_path / "big.png", np.full((2, 2), 70.0), kind="depth", depth_scale=1000)


def test_pfm_is_bottom_up_little_endian(tmp_path):
    d = np.arange(6, dtype=np.float32).reshape(2, 3)
    save_map(tmp_path / "d.pfm", d, kind="depth")
    raw = (tmp_path / "d.pfm").read_bytes()
    assert raw.startswith(b"Pf\n3 2\n-1.0\n")
    np.testing.assert_array_equal(np.frombuffer(raw[-24:], "<f4"), [3, 4, 5, 0, 1, 2])
    # a big-endian file (positive scale) reads too
    big = b"Pf\n3 2\n1.0\n" + np.ascontiguousarray(d[::-1], ">f4").tobytes()
    (tmp_path / "b.pfm").write_bytes(big)
    np.testing.assert_array_equal(load_map(tmp_path / "b.pfm", kind="depth"), d)


def test_exr_channel_names(tmp_path):
    import OpenEXR

    n = sample("normal")
    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(hdr, {"R": n[..., 0].copy(), "G": n[..., 1].copy(), "B": n[..., 2].copy()}) as f:
        f.write(str(tmp_path / "rgb.exr"))
    np.testing.assert_array_equal(load_map(tmp_path / "rgb.exr", kind="normal"), n)
    save_map(tmp_path / "d.exr", sample("depth"), kind="depth")
    with OpenEXR.File(str(tmp_path / "d.exr"), separate_channels=True) as f:
        assert list(f.channels()) == ["Z"]
    save_map(tmp_path / "c.exr", sample("confidence"), kind="confidence")
    with OpenEXR.File(str(tmp_path / "c.exr"), separate_channels=True) as f:
        assert list(f.channels()) == ["Y"]


@pytest.mark.parametrize("suffix", [".npy", ".exr", ".pfm", ".bin"])
def test_nonfinite_and_negative_become_missing(tmp_path, suffix):
    d = np.ones((3, 4), np.float32)
    d[0, 0], d[0, 1], d[0, 2], d[0, 3] = np.nan, np.inf, -2.0, -np.inf
    save_map(tmp_path / f"d{suffix}", d, kind="depth")
    out = load_map(tmp_path / f"d{suffix}", kind="depth")
    assert np.all(out[0] == 0) and np.all(out[1:] == 1)
    c = np.array([[np.nan, 1.5, -0.2, 0.5]], np.float32)
    save_map(tmp_path / f"c{suffix}", c, kind="confidence")
    np.testing.assert_array_equal(load_map(tmp_path / f"c{suffix}", kind="confidence"), [[0, 1, 0, 0.5]])
    n = np.tile(np.array([0, 0, -1], np.float32), (2, 2, 1))
    n[0, 0, 1] = np.nan
    save_map(tmp_path / f"n{suffix}", n, kind="normal")
    out = load_map(tmp_path / f"n{suffix}", kind="normal")
    np.testing.assert_array_equal(out[0, 0], [0, 0, 0])
    np.testing.assert_array_equal(out[1, 1], [0, 0, -1])


@pytest.mark.parametrize("suffix", FORMATS)
def test_missing_file(tmp_path, suffix):
    with pytest.raises(IdnError, match="not found") as e:
        load_map(tmp_path / f"none{suffix}")
    assert f"none{suffix}" in str(e.value)


@pytest.mark.parametrize("suffix", FORMATS)
def test_corrupt_file(tmp_path, suffix):
    save_map(tmp_path / f"d{suffix}", sample("depth"), kind="depth")
    raw = (tmp_path / f"d{suffix}").read_bytes()
    (tmp_path / f"d{suffix}").write_bytes(raw[: len(raw) // 3])
    with pytest.raises(IdnError) as e:
        load_map(tmp_path / f"d{suffix}")
    assert str(tmp_path / f"d{suffix}") in str(e.value)
    (tmp_path / f"x{suffix}").write_bytes(b"this is not a map at all" * 3)
    with pytest.raises(IdnError):
        load_map(tmp_path / f"x{suffix}")


def test_wrong_kind_and_suffix(tmp_path):
    with pytest.raises(IdnError, match="unknown map format"):
        save_map(tmp_path / "d.tiff", sample("depth"))
    with pytest.raises(IdnError, match=r"\(H,W,3\)"):
        save_map(tmp_path / "n.npy", sample("depth"), kind="normal")
    save_map(tmp_path / "d.npy", sample("depth"))
    with pytest.raises(IdnError, match=r"\(H,W,3\)"):
        load_map(tmp_path / "d.npy", kind="normal")
    import cv2

    cv2.imwrite(str(tmp_path / "eight.png"), np.zeros((3, 3), np.uint8))
    with pytest.raises(IdnError, match="16-bit"):
        load_map(tmp_path / "eight.png")


@pytest.mark.realdata
def test_tum_frame_depth(tum_frame):
    d = load_map(tum_frame / "depth.png", kind="depth", depth_scale=5000)
    assert d.shape == (480, 640)
    v = d[d > 0]
    assert 0.5 * d.size < v.size
    assert 0.3 < np.median(v) < 5.0 and v.max() < 10.0
