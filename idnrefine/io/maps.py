"""Depth, normal and confidence maps in every file format we read or write.

The format follows the suffix (see ``docs/formats.md``):

========  ============================================================================
``.npy``  numpy array as is: depth/confidence ``(H, W)`` float32, normal ``(H, W, 3)`` float32
``.exr``  OpenEXR float32 (ZIP): depth channel ``"Z"``; normal ``"X","Y","Z"`` (read also
          ``"R","G","B"``); confidence ``"Y"``. Reading a depth/confidence file with other
          channel names takes the only channel there is.
``.pfm``  Portable Float Map, little-endian (scale ``-1.0``), rows stored bottom to top as the
          spec says; ``Pf`` for depth/confidence, ``PF`` for normals.
``.png``  16-bit: depth ``value = round(depth * depth_scale)``, 0 = missing, so metres =
          value / depth_scale (default 1000: millimetres); confidence ``round(c * 65535)``;
          normal RGB ``round((n + 1) / 2 * 65535)``.
``.bin``  COLMAP's dense array format (:mod:`idnrefine.io.colmap_dense`).
========  ============================================================================

Loading cleans values so that later layers can trust them: non-finite or negative depth becomes
0 (missing); non-finite normals become the zero vector (missing); non-finite confidence becomes 0
and confidence is clipped to [0, 1]. Those are *values*, not errors; only a missing, corrupt or
unreadable file raises :class:`~idnrefine.errors.IdnError`. Every write is atomic.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from idnrefine.errors import IdnError
from idnrefine.io import colmap_dense
from idnrefine.io.atomic import atomic_path, write_bytes_atomic

KINDS = ("depth", "normal", "confidence")
SUFFIXES = (".npy", ".exr", ".pfm", ".png", ".bin")
#: the largest 16-bit value; PNG confidence uses the full range
_U16 = 65535


def _check_kind(kind: str) -> None:
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")


def _suffix(path: Path) -> str:
    s = path.suffix.lower()
    if s not in SUFFIXES:
        raise IdnError(f"unknown map format {s or '(no suffix)'!r}; use one of {', '.join(SUFFIXES)}", path)
    return s


def _as_kind(array: np.ndarray, kind: str, path: Path) -> np.ndarray:
    a = np.asarray(array, dtype=np.float32)
    if kind == "normal":
        if a.ndim != 3 or a.shape[2] != 3:
            raise IdnError(f"a normal map must be (H,W,3), got shape {a.shape}", path)
    elif a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if kind != "normal" and a.ndim != 2:
        raise IdnError(f"a {kind} map must be (H,W), got shape {a.shape}", path)
    if a.shape[0] == 0 or a.shape[1] == 0:
        raise IdnError(f"empty {kind} map, shape {a.shape}", path)
    return a


def clean(array: np.ndarray, kind: str) -> np.ndarray:
    """Apply the "missing" conventions: see the module docstring. Returns a new float32 array."""
    _check_kind(kind)
    a = np.array(array, dtype=np.float32, copy=True)
    if kind == "depth":
        a[~np.isfinite(a) | (a < 0)] = 0.0
    elif kind == "normal":
        bad = ~np.all(np.isfinite(a), axis=-1)
        a[bad] = 0.0
    else:
        a[~np.isfinite(a)] = 0.0
        np.clip(a, 0.0, 1.0, out=a)
    return a


def check_shape(
    array: np.ndarray, hw: tuple[int, int], path: str | Path, what: str = "map", against: str = "its image"
) -> None:
    """Raise IdnError unless ``array`` is ``hw`` (height, width) in its first two axes.

    The message names both sides: ``{what} is WxH (WxH) but {against} is WxH``.
    """
    if tuple(array.shape[:2]) != tuple(hw):
        raise IdnError(
            f"{what} is {array.shape[1]}x{array.shape[0]} (WxH) but {against} is {hw[1]}x{hw[0]}",
            path,
        )


# ---------------------------------------------------------------------------------------- PFM


def _encode_pfm(a: np.ndarray) -> bytes:
    h, w = a.shape[:2]
    tag = b"PF" if a.ndim == 3 else b"Pf"
    rows = np.ascontiguousarray(a[::-1], dtype="<f4")  # PFM stores the bottom row first
    return tag + b"\n" + f"{w} {h}\n-1.0\n".encode("ascii") + rows.tobytes()


def _read_pfm(path: Path) -> np.ndarray:
    data = path.read_bytes()
    # header: three whitespace-separated text tokens, then exactly one whitespace byte
    tokens: list[bytes] = []
    i = 0
    while len(tokens) < 4 and i < min(len(data), 256):
        while i < len(data) and data[i : i + 1].isspace():
            i += 1
        j = i
        while j < len(data) and not data[j : j + 1].isspace():
            j += 1
        tokens.append(data[i:j])
        i = j
    if len(tokens) < 4 or tokens[0] not in (b"PF", b"Pf"):
        raise IdnError("not a PFM file (header 'PF'/'Pf' missing)", path)
    try:
        w, h, scale = int(tokens[1]), int(tokens[2]), float(tokens[3])
    except ValueError:
        raise IdnError("corrupt PFM header", path) from None
    if w <= 0 or h <= 0 or scale == 0 or not np.isfinite(scale):
        raise IdnError(f"corrupt PFM header: {w}x{h}, scale {scale}", path)
    i += 1  # the single whitespace byte after the scale
    c = 3 if tokens[0] == b"PF" else 1
    n = w * h * c * 4
    if len(data) - i != n:
        raise IdnError(f"truncated or corrupt PFM: {w}x{h}x{c} needs {n} data bytes, file has {len(data) - i}", path)
    dt = "<f4" if scale < 0 else ">f4"
    a = np.frombuffer(data, dtype=dt, count=w * h * c, offset=i).reshape((h, w, c) if c == 3 else (h, w))
    return np.ascontiguousarray(a[::-1], dtype=np.float32)


# ---------------------------------------------------------------------------------------- EXR


def _write_exr(path: Path, a: np.ndarray, kind: str) -> None:
    import OpenEXR

    if kind == "normal":
        channels = {k: np.ascontiguousarray(a[..., i]) for i, k in enumerate("XYZ")}
    else:
        channels = {("Z" if kind == "depth" else "Y"): np.ascontiguousarray(a)}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, channels) as f:
        f.write(str(path))


def _read_exr(path: Path, kind: str) -> np.ndarray:
    import OpenEXR

    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            ch = {k: np.asarray(v.pixels) for k, v in f.channels().items()}
    except Exception as e:  # OpenEXR raises RuntimeError/ValueError of its own
        raise IdnError(f"cannot read EXR file: {e}", path) from None
    if kind == "normal":
        for names in ("XYZ", "RGB"):
            if all(n in ch for n in names):
                return np.stack([ch[n] for n in names], -1).astype(np.float32)
        raise IdnError(f"EXR normal map needs channels X,Y,Z or R,G,B; has {sorted(ch)}", path)
    for name in ("Z", "Y", "R") if kind == "depth" else ("Y", "Z", "R"):
        if name in ch:
            return ch[name].astype(np.float32)
    if len(ch) == 1:
        return next(iter(ch.values())).astype(np.float32)
    raise IdnError(f"EXR {kind} map needs one channel ('Z' for depth, 'Y' for confidence); has {sorted(ch)}", path)


# ---------------------------------------------------------------------------------------- PNG


#: OpenCV's PNG row-filter flag (None in an OpenCV without it, which keeps libpng's per-row choice)
PNG_FILTER = getattr(cv2, "IMWRITE_PNG_FILTER", None)
#: lossless at any setting. Huffman-only measured fastest and smallest on 16-bit maps (the LZ77
#: matches of deflate find little in noisy low bytes): a 640x480 normal map 57 -> 34 ms; one row
#: filter, "sub", instead of libpng's per-row trial of all five: 48 -> 30 ms for 2 % more bytes
#: (depth 13 -> 9 ms, 15 % more). An OpenCV without the flag keeps libpng's choice.
PNG_MAPS = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY] + (
    [] if PNG_FILTER is None else [PNG_FILTER, int(cv2.IMWRITE_PNG_FILTER_SUB)]
)


#: normal maps stored (deflate level 0, no row filter): their 16-bit values are noise in the low
#: bytes, so Huffman coding saved only 25 % of their bytes (640x480: 1.85 -> 1.38 MB) for 25 ms of
#: encoding, the largest item of a view's writing; stored: 2 ms (measured). Depth and confidence
#: keep PNG_MAPS (they shrink to a third and to 80 % for ~8 ms each).
PNG_NORMALS = [cv2.IMWRITE_PNG_COMPRESSION, 0] + (
    [] if PNG_FILTER is None else [PNG_FILTER, int(cv2.IMWRITE_PNG_FILTER_NONE)]
)


def _encode_png(a: np.ndarray, kind: str, depth_scale: float, path: Path, far_missing: bool = False) -> bytes:
    if kind == "depth":
        if not depth_scale > 0:
            raise ValueError(f"depth_scale must be > 0, got {depth_scale}")
        d = np.where(np.isfinite(a) & (a > 0), a, 0.0).astype(np.float64) * depth_scale
        if far_missing:  # the 16-bit copy cannot hold it: "missing" there, exact in .bin/.exr/.npy
            d = np.where(d > _U16 + 0.5, 0.0, d)
        top = float(d.max(initial=0.0))
        if top > _U16 + 0.5:
            raise IdnError(
                f"depth up to {top / depth_scale:.4g} does not fit a 16-bit png at depth_scale "
                f"{depth_scale:g} (max {_U16 / depth_scale:.4g}); lower depth_scale or use .exr/.npy",
                path,
            )
        img = np.rint(d).astype(np.uint16)
    elif kind == "confidence":
        c = np.clip(np.where(np.isfinite(a), a, 0.0), 0.0, 1.0)
        img = np.rint(c * _U16).astype(np.uint16)
    else:
        n = np.clip(np.where(np.isfinite(a), a, 0.0), -1.0, 1.0)
        img = np.rint((n + 1.0) * 0.5 * _U16).astype(np.uint16)[..., ::-1]  # cv2 writes BGR
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img), PNG_NORMALS if kind == "normal" else PNG_MAPS)
    if not ok:
        raise IdnError("PNG encoding failed", path)
    return buf.tobytes()


def _read_png(path: Path, kind: str, depth_scale: float) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise IdnError("cannot read PNG (corrupt or not a PNG)", path)
    if img.dtype != np.uint16:
        raise IdnError(f"expected a 16-bit PNG for a {kind} map, got {img.dtype}", path)
    if kind == "normal":
        if img.ndim != 3 or img.shape[2] < 3:
            raise IdnError("a normal PNG needs 3 channels", path)
        n = img[..., 2::-1].astype(np.float32) / _U16 * 2.0 - 1.0  # BGR -> RGB
        norm = np.linalg.norm(n, axis=-1, keepdims=True)
        # missing normals were stored as (0,0,0) -> mid-grey; quantisation keeps unit ones near 1
        return np.where(norm > 0.5, n / np.maximum(norm, 1e-12), 0.0).astype(np.float32)
    if img.ndim != 2:
        raise IdnError(f"a {kind} PNG must have one channel, has {img.shape[2]}", path)
    if kind == "depth":
        if not depth_scale > 0:
            raise ValueError(f"depth_scale must be > 0, got {depth_scale}")
        return (img.astype(np.float64) / depth_scale).astype(np.float32)
    return img.astype(np.float32) / _U16


# ------------------------------------------------------------------------------------- public


def save_map(
    path: str | Path,
    array: np.ndarray,
    *,
    kind: str = "depth",
    depth_scale: float = 1000.0,
    png_far_missing: bool = False,
) -> None:
    """Write a depth / normal / confidence map in the format given by the suffix, atomically.

    Args:
        path: ``.npy``, ``.exr``, ``.pfm``, ``.png`` (16-bit) or ``.bin`` (COLMAP).
        array: depth ``(H, W)`` in scene units (metres for PNG), normal ``(H, W, 3)`` unit vectors
            in the camera frame, or confidence ``(H, W)`` in [0, 1].
        kind: ``"depth"``, ``"normal"`` or ``"confidence"``.
        depth_scale: PNG only: stored value = round(depth * depth_scale).
        png_far_missing: PNG only: depth beyond the 16-bit range is stored as 0 (missing) instead
            of raising; the other formats always keep every value.
    Raises:
        IdnError: unknown suffix, a wrong shape, or depth too large for 16-bit PNG.
    """
    _check_kind(kind)
    path = Path(path)
    s = _suffix(path)
    a = _as_kind(array, kind, path)
    if s == ".npy":
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.save(f, a, allow_pickle=False)
    elif s == ".exr":
        with atomic_path(path) as tmp:
            _write_exr(tmp, a, kind)
    elif s == ".pfm":
        write_bytes_atomic(path, _encode_pfm(a))
    elif s == ".png":
        write_bytes_atomic(path, _encode_png(a, kind, depth_scale, path, png_far_missing))
    else:
        colmap_dense.write_array(path, a)


def load_map(path: str | Path, *, kind: str = "depth", depth_scale: float = 1000.0) -> np.ndarray:
    """Read a map written by :func:`save_map` (or by COLMAP, a depth camera, ...).

    Args:
        path: file whose suffix selects the format.
        kind: ``"depth"``, ``"normal"`` or ``"confidence"``.
        depth_scale: PNG depth only: metres = value / depth_scale (1000 for millimetres,
            5000 for TUM RGB-D).
    Returns:
        float32 depth ``(H, W)`` (NaN/inf/negative set to 0 = missing), normal ``(H, W, 3)``
        (non-finite set to the zero vector = missing) or confidence ``(H, W)`` (non-finite set to
        0, clipped to [0, 1]).
    Raises:
        IdnError: missing, unreadable or corrupt file, or a shape that does not fit ``kind``.
    """
    _check_kind(kind)
    path = Path(path)
    s = _suffix(path)
    if not path.is_file():
        raise IdnError(f"{kind} map not found", path)
    if s == ".npy":
        try:
            a = np.load(path, allow_pickle=False)
        except Exception as e:  # ValueError/EOFError/UnpicklingError for damaged files
            raise IdnError(f"corrupt .npy file: {e}", path) from None
        if not np.issubdtype(a.dtype, np.number):
            raise IdnError(f"a .npy map must be numeric, got {a.dtype}", path)
    elif s == ".exr":
        a = _read_exr(path, kind)
    elif s == ".pfm":
        a = _read_pfm(path)
    elif s == ".png":
        a = _read_png(path, kind, depth_scale)
    else:
        a = colmap_dense.read_array(path)
    return clean(_as_kind(a, kind, path), kind)
