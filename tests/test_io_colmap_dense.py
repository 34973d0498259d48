"""COLMAP dense array format: ours against pycolmap and against bad files."""

from __future__ import annotations

import numpy as np
import pytest

from idnrefine.errors import IdnError
from idnrefine.io.colmap_dense import encode_array, read_array, read_header, write_array

pycolmap = pytest.importorskip("pycolmap")


def test_roundtrip_1_and_3_channels(tmp_path):
    rng = np.random.default_rng(0)
    d = rng.random((7, 5), dtype=np.float32)
    n = rng.random((7, 5, 3), dtype=np.float32)
    write_array(tmp_path / "d.bin", d)
    write_array(tmp_path / "n.bin", n)
    assert read_array(tmp_path / "d.bin").shape == (7, 5)
    np.testing.assert_array_equal(read_array(tmp_path / "d.bin"), d)
    np.testing.assert_array_equal(read_array(tmp_path / "n.bin"), n)
    assert read_header(tmp_path / "n.bin")[:3] == (5, 7, 3)


def test_layout_is_planar(tmp_path):
    n = np.arange(2 * 3 * 3, dtype=np.float32).reshape(2, 3, 3)
    raw = encode_array(n)
    assert raw.startswith(b"3&2&3&")
    data = np.frombuffer(raw[6:], "<f4")
    np.testing.assert_array_equal(data[:6], n[..., 0].ravel())  # all of channel 0 first
    np.testing.assert_array_equal(data[6:12], n[..., 1].ravel())


def test_depth_against_pycolmap(tmp_path):
    d = np.random.default_rng(1).uniform(1, 5, (6, 9)).astype(np.float32)
    pycolmap.DepthMap.from_array(d, 0.5, 6.0).write(str(tmp_path / "theirs.bin"))
    np.testing.assert_array_equal(read_array(tmp_path / "theirs.bin"), d)
    write_array(tmp_path / "ours.bin", d)
    dm = pycolmap.DepthMap()
    dm.read(str(tmp_path / "ours.bin"))
    np.testing.assert_array_equal(dm.to_array(), d)
    assert (tmp_path / "ours.bin").read_bytes() == (tmp_path / "theirs.bin").read_bytes()


def test_normal_file_written_by_pycolmap(tmp_path):
    # pycolmap's from_array stores its (H,W,3) input interleaved; the file format is planar, so
    # we check our reader against the raw bytes of the file it wrote, not against its to_array.
    x = np.random.default_rng(2).random((4, 6, 3)).astype(np.float32)
    pycolmap.NormalMap.from_array(x).write(str(tmp_path / "n.bin"))
    raw = (tmp_path / "n.bin").read_bytes()
    assert raw.startswith(b"6&4&3&")
    planar = np.frombuffer(raw[6:], "<f4").reshape(3, 4, 6)
    np.testing.assert_array_equal(read_array(tmp_path / "n.bin"), np.moveaxis(planar, 0, -1))


def test_missing_file(tmp_path):
    with pytest.raises(IdnError, match="not found") as e:
        read_array(tmp_path / "nope.bin")
    assert "nope.bin" in str(e.value)


def test_truncated_file(tmp_path):
    write_array(tmp_path / "d.bin", np.ones((10, 10), np.float32))
    raw = (tmp_path / "d.bin").read_bytes()
    (tmp_path / "d.bin").write_bytes(raw[:-7])
    with pytest.raises(IdnError, match="truncated") as e:
        read_array(tmp_path / "d.bin")
    assert str(tmp_path / "d.bin") in str(e.value)
    (tmp_path / "d.bin").write_bytes(raw + b"\0\0\0\0")
    with pytest.raises(IdnError, match="trailing"):
        read_array(tmp_path / "d.bin")


@pytest.mark.parametrize("head", [b"garbage", b"10&x&1&", b"0&4&1&", b"", b"-3&4&1&"])
def test_corrupt_header(tmp_path, head):
    (tmp_path / "bad.bin").write_bytes(head + b"\0" * 16)
    with pytest.raises(IdnError, match="COLMAP array"):
        read_array(tmp_path / "bad.bin")


def test_write_is_atomic_and_leaves_no_temp(tmp_path):
    write_array(tmp_path / "d.bin", np.ones((3, 3), np.float32))
    assert [p.name for p in tmp_path.iterdir()] == ["d.bin"]
