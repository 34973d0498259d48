"""COLMAP's dense array format (``stereo/depth_maps/*.bin``, ``stereo/normal_maps/*.bin``).

A file is a text header ``W&H&C&`` (decimal width, height, channels, each followed by ``&``)
and then ``W*H*C`` little-endian float32 values stored **planar**: all of channel 0 row-major,
then all of channel 1, and so on (COLMAP ``mvs/mat.h``: ``data[c*W*H + row*W + col]``).

Read and written in numpy. pycolmap's ``NormalMap.to_array``/``from_array`` treat the data as
interleaved (``(H, W, 3)`` row-major), which does not match what COLMAP's own patch-match stereo
writes, so they are not used here.

The values are returned as stored; callers that need "missing" semantics (depth 0, non-finite)
apply them (see :func:`idnrefine.io.maps.load_map`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from idnrefine.errors import IdnError
from idnrefine.io.atomic import write_bytes_atomic

#: a header is three small decimal numbers; anything longer is not a COLMAP array
_MAX_HEADER = 64


def read_header(path: str | Path) -> tuple[int, int, int, int]:
    """Parse the header of a COLMAP array.

    Returns:
        ``(width, height, channels, data_offset_in_bytes)``.
    Raises:
        IdnError: missing file or a header that is not ``W&H&C&`` with positive numbers.
    """
    path = Path(path)
    if not path.is_file():
        raise IdnError("COLMAP array file not found", path)
    with open(path, "rb") as f:
        head = f.read(_MAX_HEADER)
    parts = head.split(b"&", 3)
    if len(parts) < 4:
        raise IdnError("not a COLMAP array: header 'W&H&C&' not found", path)
    try:
        w, h, c = (int(p.decode("ascii")) for p in parts[:3])
    except (UnicodeDecodeError, ValueError):
        raise IdnError(f"not a COLMAP array: bad header {head[:24]!r}", path) from None
    if w <= 0 or h <= 0 or c <= 0:
        raise IdnError(f"corrupt COLMAP array: header says {w}x{h}x{c}", path)
    offset = sum(len(p) for p in parts[:3]) + 3
    return w, h, c, offset


def read_array(path: str | Path) -> np.ndarray:
    """Read a COLMAP dense array.

    Args:
        path: a ``.bin`` file in COLMAP's dense format.
    Returns:
        float32 ``(H, W)`` when the file has one channel, else ``(H, W, C)``; values as stored
        (no NaN/negative clean-up here).
    Raises:
        IdnError: missing file, bad header, or a data size that does not match the header
            (truncated or padded file).
    """
    path = Path(path)
    w, h, c, offset = read_header(path)
    expected = offset + 4 * w * h * c
    size = path.stat().st_size
    if size != expected:
        what = "truncated" if size < expected else "corrupt (trailing bytes)"
        raise IdnError(f"{what} COLMAP array: header says {w}x{h}x{c} = {expected} bytes, file has {size}", path)
    data = np.fromfile(path, dtype="<f4", offset=offset)
    arr = data.reshape(c, h, w)  # planar
    arr = arr[0] if c == 1 else np.moveaxis(arr, 0, -1)
    return np.ascontiguousarray(arr, dtype=np.float32)


def encode_array(array: np.ndarray) -> bytes:
    """The bytes of a COLMAP array file for ``(H, W)`` or ``(H, W, C)`` data."""
    a = np.asarray(array)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[0] == 0 or a.shape[1] == 0 or a.shape[2] == 0:
        raise ValueError(f"COLMAP arrays are (H,W) or (H,W,C), got shape {np.shape(array)}")
    h, w, c = a.shape
    planar = np.ascontiguousarray(np.moveaxis(a, -1, 0), dtype="<f4")
    return f"{w}&{h}&{c}&".encode("ascii") + planar.tobytes()


def write_array(path: str | Path, array: np.ndarray) -> None:
    """Write ``(H, W)`` or ``(H, W, C)`` data as a COLMAP dense array, atomically."""
    write_bytes_atomic(path, encode_array(array))
