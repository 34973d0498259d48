"""OpenMVS depth maps (``depthNNNN.dmap``) <-> Scene, in both file formats OpenMVS has used.

A ``.dmap`` holds everything a view needs; the OpenMVS scene (``.mvs``) is not read. Little-endian,
packed (``HeaderDepthDataRaw``, then the fields below in this order)::

    "DR" (OpenMVS up to 2.3)                       "D2" (current)
    u8  type: HAS_DEPTH 1 | HAS_NORMAL 2 | HAS_CONF 4 | HAS_VIEWS 8, flag bits above (CONF_ADJUSTED 16)
    u8  padding (0)                                i8  depthExp (depths stored scaled by 2^-depthExp)
    u32 imageWidth, imageHeight; u32 depthWidth, depthHeight (image >= depth)
    f32 dMin, dMax                                 f32 dMin, dMax; f32 confScale
    u16 nFileNameSize, the image file name (relative to the .dmap's folder)
    u32 nIDs (1..255), u32 IDs: the reference view id, then its neighbour view ids
    f64 K[3][3], R[3][3], C[3] (row-major; K at imageWidth x imageHeight; R world-to-camera, C centre)
    depth   f32 [h][w]                             f16 [h][w] (x 2^depthExp; 0 stays 0)
    normal  f32 [h][w][3]                          i16 [h][w][2] octahedral, (-32768, -32768) = none
    conf    f32 [h][w]                             u8  [h][w] over [0, confScale]
    views   u8  [h][w][4]                          u8  [h][w][4]

Upstream code read and followed byte for byte: cdcseacave/openMVS ``libs/MVS/DepthMap.cpp``
@304bb3cb (``HeaderDepthDataRaw`` "DR", ``ExportDepthDataRaw``/``ImportDepthDataRaw`` float32,
``DepthData::Save`` with ``imageSize = depthMap.size()``); ``scripts/python/MvsUtils.py`` @5a2c24db
(``loadDMAP``/``saveDMAP``, "DR") and @1ccc1fa6 (``loadDMAP``/``saveDMAP``, "D2", ``scale_K``,
``encodeNormalMap``/``decodeNormalMap``); ``libs/MVS/Interface.h`` @1ccc1fa6 (the "D2" header,
``ExportDepthDataRaw``/``ImportDepthDataRaw`` on streams, ``DEPTHDATA::EncodeNormal``/``DecodeNormal``,
``PackDepth``/``PackConf``); ``libs/Math/Interface.h`` @40b3b0d8 (``CONTENT_MASK``, ``CONF_ADJUSTED =
1<<4``: readers test the content bits and mask the rest). Newer OpenMVS reads both magics; releases up
to 2.3 read only "DR".

Conventions converted:

- ``cam_from_world = [R | -R C]``.
- ``K`` is for ``imageWidth x imageHeight``; where the depth map is smaller it is scaled to the depth
  size with :func:`idnrefine.geometry.scale_intrinsics` (``u' = (u + 0.5) s - 0.5``: OpenMVS puts pixel
  centres at integers, as its own ``scale_K`` in ``MvsUtils.py`` does). OpenMVS itself writes
  ``imageSize = depthMap.size()``, so ``K`` is usually used as stored.
- Depth is camera z (``TransformPointI2C(x, y, depth)``); 0 = none. Normals are camera-frame and
  point to the camera (``DepthData::GetNormal``: "pick the direction that points to the camera"), as
  ours; any that do not are flipped, non-unit ones renormalised, zero = missing.
- Confidence is not a probability. After estimation it is ``1 - ZNCC cost`` clipped to [0, 1]
  (``EndDepthMapTmp``: "converted ZNCC [0-2] score, where 0 is best, to [0-1] confidence"); after
  ``FilterDepthMap``'s adjustment it is the sum of the agreeing views' confidences minus the
  disagreeing ones' (up to the number of views); on the semi-global-matching path raw matching
  costs. We keep a map whose maximum is at most 1 as it is and divide any other by its maximum
  (``meta["confidence_scale"]``), so the best pixel of such a view gets 1; the order of pixels
  within a view is kept, the scale across views is not comparable. A raw-cost map (lower is better)
  cannot be told apart from the file and would be read inverted.
- The image: the named file relative to the ``.dmap``'s folder (or under ``image_root``: the name,
  then its last component), resized to the depth size (``cv2.INTER_AREA``); where it does not exist,
  a grey placeholder of the depth size and ``meta["image_missing"] = True``. The view's name is the
  image file's last component (checked by :func:`idnrefine.io.names.safe_name`).

:func:`write_dmap` writes either format (``fmt="old"`` "DR" or ``"new"`` "D2"; default the format
the view was read from, else "DR", which every OpenMVS version reads), with the bytes OpenMVS's
``ExportDepthDataRaw`` writes for the same maps ("D2": ``depthExp = ilogb(max depth)``, ``dMin``/``dMax``
widened by ``1 -/+ 1/1024``, ``confScale`` = the largest confidence, octahedral normals as
``DEPTHDATA::EncodeNormal``, round-to-nearest-even halves and bytes). No views map is written.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import cv2
import numpy as np
import torch

from idnrefine.errors import IdnError
from idnrefine.geometry import face_camera, scale_intrinsics
from idnrefine.io.atomic import write_bytes_atomic
from idnrefine.io.colmap import read_image
from idnrefine.io.maps import clean
from idnrefine.io.names import safe_name
from idnrefine.records import Scene, View
from idnrefine.tensors import map_tensor, matrix_tensor

LAYOUT = "openmvs"
FORMATS = {"old": b"DR", "new": b"D2"}
HAS_DEPTH, HAS_NORMAL, HAS_CONF, HAS_VIEWS = 1, 2, 4, 8
CONTENT_MASK = 15
#: newer OpenMVS: "the stored confMap is the recalibrated (fusion-survival) confidence"
CONF_ADJUSTED = 16
_HEADER = {"old": struct.Struct("<2sBBIIIIff"), "new": struct.Struct("<2sBbIIIIfff")}
_SENTINEL = -32768
#: relative bound of the half rounding the "D2" writer widens [dMin, dMax] by
_DEPTH_QUANT = np.float32(1.0 / 1024.0)


@dataclass
class DepthMapFile:
    """The contents of one ``.dmap`` file as stored (maps decoded to float32, nothing converted)."""

    fmt: str  # "old" ("DR") or "new" ("D2")
    type: int  # the content byte, flag bits included
    image_size: tuple[int, int]  # (width, height) K is for
    depth_range: tuple[float, float]
    image_file: str
    ids: list[int]  # reference view id, then the neighbours
    K: np.ndarray
    R: np.ndarray
    C: np.ndarray
    depth: np.ndarray  # (h, w) float32
    normal: np.ndarray | None  # (h, w, 3) float32
    confidence: np.ndarray | None  # (h, w) float32, raw
    views: np.ndarray | None  # (h, w, 4) uint8
    depth_exp: int = 0
    conf_scale: float = 1.0


# ------------------------------------------------------------------------------ normals ("D2")


def encode_normals(normal: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` float -> ``(H, W, 2)`` int16 octahedral codes, as OpenMVS ``DEPTHDATA::EncodeNormal``
    (float32 arithmetic, ``floor(v * 32767 + 0.5)``; the zero vector -> ``(-32768, -32768)``)."""
    n = np.asarray(normal, np.float32)
    x, y, z = n[..., 0], n[..., 1], n[..., 2]
    invalid = (x == 0) & (y == 0) & (z == 0)
    one = np.float32(1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = one / ((np.abs(x) + np.abs(y)) + np.abs(z))
        px, py = x * inv, y * inv
    sx = np.where(px < 0, -one, one)
    sy = np.where(py < 0, -one, one)
    fold = z < 0
    px, py = np.where(fold, (one - np.abs(py)) * sx, px), np.where(fold, (one - np.abs(px)) * sy, py)
    out = np.empty(n.shape[:-1] + (2,), np.int16)
    for k, p in enumerate((px, py)):
        q = np.floor(np.clip(np.where(invalid, 0, p), -one, one) * np.float32(32767.0) + np.float32(0.5))
        out[..., k] = np.where(invalid, _SENTINEL, q).astype(np.int16)
    return out


def decode_normals(codes: np.ndarray) -> np.ndarray:
    """``(H, W, 2)`` int16 octahedral codes -> ``(H, W, 3)`` float32 unit vectors, as OpenMVS
    ``DEPTHDATA::DecodeNormal``; the sentinel ``(-32768, -32768)`` -> the zero vector."""
    o = np.asarray(codes, np.int16)
    ox, oy = o[..., 0], o[..., 1]
    one = np.float32(1.0)
    step = one / np.float32(32767.0)
    px, py = ox.astype(np.float32) * step, oy.astype(np.float32) * step
    z = (one - np.abs(px)) - np.abs(py)
    fold = z < 0
    x = np.where(fold, (one - np.abs(py)) * np.where(px < 0, -one, one), px)
    y = np.where(fold, (one - np.abs(px)) * np.where(py < 0, -one, one), py)
    inv = one / np.sqrt((x * x + y * y) + z * z)
    n = np.stack([x * inv, y * inv, z * inv], -1).astype(np.float32)
    n[(ox == _SENTINEL) & (oy == _SENTINEL)] = 0.0
    return n


# ------------------------------------------------------------------------------ raw file


class _Reader:
    def __init__(self, data: bytes, path: Path):
        self.data, self.path, self.pos = data, path, 0

    def take(self, n: int, what: str) -> bytes:
        if self.pos + n > len(self.data):
            raise IdnError(
                f"truncated OpenMVS depth map: {what} needs {n} bytes at offset {self.pos}, file has "
                f"{len(self.data) - self.pos} left",
                self.path,
            )
        b = self.data[self.pos : self.pos + n]
        self.pos += n
        return b

    def array(self, dtype: str, shape: tuple[int, ...], what: str) -> np.ndarray:
        dt = np.dtype(dtype)
        count = int(np.prod(shape))
        return np.frombuffer(self.take(dt.itemsize * count, what), dtype=dt).reshape(shape).astype(dt.newbyteorder("="))


def read_dmap(path: str | Path) -> DepthMapFile:
    """Parse one ``.dmap`` ("DR" or "D2") as stored.

    Raises:
        IdnError: missing file, wrong magic, no depth map in it, a depth map larger than its image,
            a truncated file or bytes after the maps, a non-finite or non-pinhole camera.
    """
    path = Path(path)
    if not path.is_file():
        raise IdnError("OpenMVS depth map not found", path)
    data = path.read_bytes()
    magic = data[:2]
    fmt = next((f for f, m in FORMATS.items() if m == magic), None)
    if fmt is None:
        raise IdnError(f"not an OpenMVS depth map: magic {magic!r}, expected b'DR' or b'D2'", path)
    r = _Reader(data, path)
    head = _HEADER[fmt].unpack(r.take(_HEADER[fmt].size, "the header"))
    if fmt == "old":
        _, typ, _pad, iw, ih, dw, dh, dmin, dmax = head
        depth_exp, conf_scale = 0, 1.0
    else:
        _, typ, depth_exp, iw, ih, dw, dh, dmin, dmax, conf_scale = head
    if not typ & HAS_DEPTH:
        raise IdnError(f"OpenMVS depth map without a depth map (content type {typ})", path)
    if dw == 0 or dh == 0 or iw < dw or ih < dh:
        raise IdnError(f"corrupt OpenMVS header: depth {dw}x{dh}, image {iw}x{ih} (image must be >= depth > 0)", path)
    (n_name,) = struct.unpack("<H", r.take(2, "the image name size"))
    image_file = r.take(n_name, "the image name").decode("utf-8", errors="replace")
    (n_ids,) = struct.unpack("<I", r.take(4, "the view id count"))
    if n_ids == 0 or n_ids >= 256:
        raise IdnError(f"corrupt OpenMVS depth map: {n_ids} view ids (1 to 255 allowed)", path)
    ids = [int(i) for i in r.array("<u4", (n_ids,), "the view ids")]
    K = r.array("<f8", (3, 3), "K")
    R = r.array("<f8", (3, 3), "R")
    C = r.array("<f8", (3,), "C")
    h, w = int(dh), int(dw)
    if fmt == "old":
        depth = r.array("<f4", (h, w), "the depth map")
        normal = r.array("<f4", (h, w, 3), "the normal map") if typ & HAS_NORMAL else None
        conf = r.array("<f4", (h, w), "the confidence map") if typ & HAS_CONF else None
    else:
        depth = np.ldexp(r.array("<f2", (h, w), "the depth map").astype(np.float32), int(depth_exp))
        normal = decode_normals(r.array("<i2", (h, w, 2), "the normal map")) if typ & HAS_NORMAL else None
        conf = None
        if typ & HAS_CONF:
            conf = r.array("u1", (h, w), "the confidence map").astype(np.float32) * np.float32(conf_scale / 255.0)
    views = r.array("u1", (h, w, 4), "the views map") if typ & HAS_VIEWS else None
    if r.pos != len(data):
        raise IdnError(f"corrupt OpenMVS depth map: {len(data) - r.pos} bytes after the maps", path)
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(R)) and np.all(np.isfinite(C))):
        raise IdnError("OpenMVS depth map with a non-finite camera (K, R or C)", path)
    if not np.allclose(K[2], [0, 0, 1], atol=1e-9) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise IdnError(f"OpenMVS depth map: K is not a pinhole matrix (rows {K.tolist()})", path)
    if abs(np.linalg.det(R) - 1.0) > 1e-2 or not np.allclose(R @ R.T, np.eye(3), atol=1e-2):
        raise IdnError("OpenMVS depth map: R is not a rotation", path)
    return DepthMapFile(
        fmt=fmt,
        type=int(typ),
        image_size=(int(iw), int(ih)),
        depth_range=(float(dmin), float(dmax)),
        image_file=image_file,
        ids=ids,
        K=K,
        R=R,
        C=C,
        depth=depth,
        normal=normal,
        confidence=conf,
        views=views,
        depth_exp=int(depth_exp),
        conf_scale=float(conf_scale),
    )


def _pose(R: np.ndarray, C: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ C
    return T


def _depth_K(d: DepthMapFile) -> np.ndarray:
    h, w = d.depth.shape
    iw, ih = d.image_size
    return d.K.copy() if (iw, ih) == (w, h) else scale_intrinsics(d.K, w / iw, h / ih)


# ------------------------------------------------------------------------------ Scene reader


def _dmap_files(path: Path) -> list[Path]:
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise IdnError("OpenMVS depth map or folder not found", path)
    files = sorted(p for p in path.glob("*.dmap") if not p.name.startswith("."))
    if not files:
        raise IdnError("no OpenMVS depth maps (*.dmap) in this folder", path)
    return files


def _find_image(image_file: str, dmap: Path, image_root: Path | None) -> Path | None:
    name = image_file.replace("\\", "/")  # OpenMVS on Windows writes backslashes
    if not name:
        return None
    p = PurePosixPath(name)
    if image_root is not None:
        cands = ([] if p.is_absolute() else [image_root / name]) + [image_root / p.name]
    else:
        cands = [Path(name) if p.is_absolute() else dmap.parent / name]
    return next((c for c in cands if c.is_file()), None)


def _normals(n: np.ndarray, K: np.ndarray) -> np.ndarray:
    n = clean(n, "normal")
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    fix = (np.abs(norm - 1.0) > 1e-3)[..., 0]
    if fix.any():  # unit ones are left bit-exact
        n[fix] = np.where(norm[fix] > 1e-6, n[fix] / np.maximum(norm[fix], 1e-12), 0.0)
    # flip normals that point away from the camera (the one rule: geometry.face_camera)
    t = face_camera(map_tensor(n, dtype=torch.float64), matrix_tensor(K, dtype=torch.float64))
    return t[0].permute(1, 2, 0).numpy().astype(np.float32)


def _view(d: DepthMapFile, dmap: Path, image_root: Path | None) -> View:
    h, w = d.depth.shape
    K = _depth_K(d)
    depth = clean(d.depth, "depth")
    normal = None if d.normal is None else _normals(d.normal, K)
    conf, scale, raw_max = None, 1.0, None
    if d.confidence is not None:
        raw = np.where(np.isfinite(d.confidence) & (d.confidence > 0), d.confidence, 0.0).astype(np.float32)
        raw_max = float(raw.max(initial=0.0))
        scale = raw_max if raw_max > 1.0 else 1.0
        conf = clean(raw / np.float32(scale) if scale != 1.0 else raw, "confidence")
    base = PurePosixPath(d.image_file.replace("\\", "/")).name if d.image_file else ""
    name = safe_name(base, dmap) if base else f"{dmap.stem}.png"
    img_path = _find_image(d.image_file, dmap, image_root)
    image: np.ndarray
    if img_path is None:
        image = np.full((h, w, 3), 128, np.uint8)
    else:
        image = read_image(img_path)
        H, W = image.shape[:2]
        if abs(H * w / W - h) > 1.0 and abs(W * h / H - w) > 1.0:
            raise IdnError(
                f"image is {W}x{H} but the depth map of {dmap.name} is {w}x{h}: not the same aspect", img_path
            )
        if (H, W) != (h, w):
            image = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA if w < W else cv2.INTER_LINEAR)
    meta = {
        "input": LAYOUT,
        "neighbours": d.ids[1:],
        "view_id": d.ids[0],
        "dmap": dmap.name,
        "dmap_format": d.fmt,
        "image_file": d.image_file,
        "image_missing": img_path is None,
        "image_size": list(d.image_size),
        "depth_size": [w, h],
        "K_file": d.K.tolist(),
        "R": d.R.tolist(),
        "C": d.C.tolist(),
        "depth_range": list(d.depth_range),
        "confidence_scale": scale,
        "confidence_raw_max": raw_max,
        "conf_adjusted": bool(d.type & CONF_ADJUSTED),
    }
    return View(
        name=name,
        image=np.ascontiguousarray(image),
        K=K,
        cam_from_world=_pose(d.R, d.C),
        depth=depth,
        normal=normal,
        confidence=conf,
        image_path=img_path,
        meta=meta,
    )


def detect_openmvs(folder: str | Path) -> bool:
    """True for a ``.dmap`` file, or a folder holding one, that starts with OpenMVS's magic."""
    p = Path(folder)
    files = [p] if p.is_file() else sorted(p.glob("*.dmap")) if p.is_dir() else []
    for f in files:
        try:
            with open(f, "rb") as fh:
                if fh.read(2) in FORMATS.values():
                    return True
        except OSError:
            continue
    return False


def read_openmvs(
    path: str | Path, *, image_root: str | Path | None = None, frames: list[str | int] | None = None
) -> Scene:
    """Read OpenMVS ``.dmap`` depth maps (one file or every ``*.dmap`` of a folder) into a Scene.

    Args:
        path: a ``.dmap`` file or a folder of them (OpenMVS names them ``depthNNNN.dmap``).
        image_root: where to look for the images instead of the ``.dmap``'s folder.
        frames: subset by view name, ``.dmap`` stem (``"depth0003"``) or integer view id.
    Returns:
        Scene whose views (in file-name order) have ``image`` (or a grey placeholder), ``K`` at
        the depth size, ``cam_from_world``, ``depth``, ``normal`` and ``confidence`` where the file
        has them (converted: module docstring) and ``meta`` = ``{"input": "openmvs", "neighbours",
        "view_id", "dmap", "dmap_format", "image_file", "image_missing", "image_size",
        "depth_size", "K_file", "R", "C", "depth_range", "confidence_scale", "confidence_raw_max",
        "conf_adjusted"}``. ``Scene.meta = {"layout": "openmvs", "formats": [...]}``.
    Raises:
        IdnError: no ``.dmap`` file, a corrupt one (:func:`read_dmap`), an image name whose last
            component climbs out (``..``), an image whose aspect differs from its depth map, or
            unknown ``frames``.
    """
    path = Path(path)
    root = path if path.is_dir() else path.parent
    files = _dmap_files(path)
    img_root = Path(image_root) if image_root is not None else None
    if img_root is not None and not img_root.is_dir():
        raise IdnError("image folder not found", img_root)
    views = []
    for f in files:
        d = read_dmap(f)
        views.append(_view(d, f, img_root))
    seen: dict[str, int] = {}
    for v in views:
        seen[v.name] = seen.get(v.name, 0) + 1
    for v in views:  # two depth maps of images with one file name: keep both, named apart
        if seen[v.name] > 1:
            v.name = safe_name(f"{Path(v.meta['dmap']).stem}_{v.name}", root / v.meta["dmap"])
    if frames is not None:
        keys: dict[str, int] = {}
        for k, v in enumerate(views):
            keys[v.name] = k
            keys[Path(v.meta["dmap"]).stem] = k
        chosen, unknown = set(), []
        for fr in frames:
            if isinstance(fr, (int, np.integer)) and not isinstance(fr, bool):
                hits = [k for k, v in enumerate(views) if v.meta["view_id"] == int(fr)]
                if hits:
                    chosen.update(hits)
                else:
                    unknown.append(str(fr))
            elif str(fr) in keys:
                chosen.add(keys[str(fr)])
            else:
                unknown.append(str(fr))
        if unknown:
            raise IdnError(f"frames not in these depth maps: {', '.join(unknown)}", root)
        views = [views[k] for k in sorted(chosen)]
    return Scene(
        views=views, root=root, meta={"layout": LAYOUT, "formats": sorted({v.meta["dmap_format"] for v in views})}
    )


# ------------------------------------------------------------------------------ writer


def _unorm8(c: np.ndarray, scale: float) -> np.ndarray:
    """``Float2Unorm8(c * 255 / scale)``: round to nearest even, NaN and <= 0 -> 0, >= 255 -> 255."""
    v = np.asarray(c, np.float32) * np.float32(255.0 / scale)
    return np.where(~(v > 0), 0, np.where(v >= 255, 255, np.rint(np.where(v > 0, v, 0)))).astype(np.uint8)


def dmap_bytes(
    fmt: str,
    *,
    image_size: tuple[int, int],
    depth_range: tuple[float, float],
    image_file: str,
    ids: list[int],
    K: np.ndarray,
    R: np.ndarray,
    C: np.ndarray,
    depth: np.ndarray,
    normal: np.ndarray | None = None,
    confidence: np.ndarray | None = None,
    flags: int = 0,
) -> bytes:
    """The bytes of a ``.dmap`` as OpenMVS's ``ExportDepthDataRaw`` of that format writes them.

    ``flags``: bits above ``CONTENT_MASK`` (e.g. :data:`CONF_ADJUSTED`) to carry in the type byte.
    """
    if fmt not in FORMATS:
        raise ValueError(f"fmt must be one of {sorted(FORMATS)}, got {fmt!r}")
    d = np.asarray(depth, np.float32)
    h, w = d.shape
    typ = (flags & ~CONTENT_MASK & 0xFF) | HAS_DEPTH
    typ |= HAS_NORMAL if normal is not None else 0
    typ |= HAS_CONF if confidence is not None else 0
    iw, ih = int(image_size[0]), int(image_size[1])
    if iw < w or ih < h:
        raise ValueError(f"image size {iw}x{ih} is smaller than the depth map {w}x{h}")
    if not 1 <= len(ids) < 256:
        raise ValueError(f"1 to 255 view ids, got {len(ids)}")
    name = image_file.encode("utf-8")
    if len(name) > 0xFFFF:
        raise ValueError("image file name longer than 65535 bytes")
    dmin, dmax = np.float32(depth_range[0]), np.float32(depth_range[1])
    body = [
        struct.pack("<H", len(name)),
        name,
        struct.pack("<I", len(ids)),
        np.asarray(ids, "<u4").tobytes(),
        np.ascontiguousarray(K, "<f8").tobytes(),
        np.ascontiguousarray(R, "<f8").tobytes(),
        np.ascontiguousarray(C, "<f8").reshape(3).tobytes(),
    ]
    if fmt == "old":
        head = _HEADER["old"].pack(b"DR", typ, 0, iw, ih, w, h, dmin, dmax)
        body.append(np.ascontiguousarray(d, "<f4").tobytes())
        if normal is not None:
            body.append(np.ascontiguousarray(normal, "<f4").tobytes())
        if confidence is not None:
            body.append(np.ascontiguousarray(confidence, "<f4").tobytes())
        return head + b"".join(body)
    top = float(np.max(d, initial=0.0))
    exp = int(np.clip(np.frexp(np.float32(top))[1] - 1, -100, 100)) if top > 0 and np.isfinite(top) else 0  # ilogb
    if np.isfinite(dmin):
        dmin = dmin * (np.float32(1.0) - _DEPTH_QUANT)
    if np.isfinite(dmax):
        dmax = dmax * (np.float32(1.0) + _DEPTH_QUANT)
    conf_scale = np.float32(1.0)
    if confidence is not None:
        top_c = np.float32(np.max(np.asarray(confidence, np.float32), initial=0.0))
        conf_scale = top_c if top_c > 0 and np.isfinite(top_c) else np.float32(1.0)
    head = _HEADER["new"].pack(b"D2", typ, exp, iw, ih, w, h, dmin, dmax, conf_scale)
    body.append(np.ldexp(d, -exp).astype("<f2").tobytes())
    if normal is not None:
        body.append(encode_normals(normal).astype("<i2").tobytes())
    if confidence is not None:
        body.append(_unorm8(confidence, float(conf_scale)).tobytes())
    return head + b"".join(body)


def write_dmap(
    path: str | Path,
    view: View,
    depth: np.ndarray | None = None,
    normal: np.ndarray | None = None,
    confidence: np.ndarray | None = None,
    *,
    fmt: str | None = None,
) -> Path:
    """Write one view's maps as an OpenMVS ``.dmap`` (atomically).

    The maps default to the view's own (``None`` and no map on the view: not written). The header
    comes from ``view.meta`` where the view was read by :func:`read_openmvs` and still fits (the
    image name, the view ids, the stored ``K``/image size while ``K`` and the depth size are
    unchanged, ``R``/``C`` while the pose is unchanged, the depth range while it encloses the depth),
    otherwise from the view: image size = depth size, ``K = view.K``, ``R``/``C`` from
    ``cam_from_world``, the depth's own range, the image's path relative to the ``.dmap`` folder.
    Normals are written as they are (camera frame, facing the camera: OpenMVS's convention too).

    Args:
        path: the ``.dmap`` to write.
        view: the view (pose, ``K``, ``meta``).
        depth, normal, confidence: ``(H, W)``, ``(H, W, 3)``, ``(H, W)`` maps at the view's size.
        fmt: ``"old"`` ("DR", read by every OpenMVS) or ``"new"`` ("D2"); default the format the
            view was read from, else ``"old"``.
    Returns:
        ``path``.
    Raises:
        IdnError: no depth map, or a map whose size differs from the view's.
    """
    path = Path(path)
    fmt = fmt or view.meta.get("dmap_format") or "old"
    if fmt not in FORMATS:
        raise ValueError(f"fmt must be one of {sorted(FORMATS)}, got {fmt!r}")
    d = depth if depth is not None else view.depth
    if d is None:
        raise IdnError(f"view {view.name!r} has no depth map to write", path)
    d = clean(np.asarray(d, np.float32), "depth")
    h, w = d.shape[:2]
    if (h, w) != (view.height, view.width) or d.ndim != 2:
        raise IdnError(f"depth map of view {view.name!r} is {d.shape}, the view is {view.width}x{view.height}", path)
    n = normal if normal is not None else view.normal
    c = confidence if confidence is not None else view.confidence
    if n is not None:
        n = clean(np.asarray(n, np.float32), "normal")
        if n.shape != (h, w, 3):
            raise IdnError(f"normal map of view {view.name!r} is {n.shape}, expected {(h, w, 3)}", path)
    if c is not None:
        c = clean(np.asarray(c, np.float32), "confidence")
        if c.shape != (h, w):
            raise IdnError(f"confidence map of view {view.name!r} is {c.shape}, expected {(h, w)}", path)
    meta = view.meta
    K, image_size = np.asarray(view.K, np.float64), (w, h)
    if meta.get("K_file") is not None and meta.get("depth_size") == [w, h] and meta.get("image_size"):
        Kf = np.asarray(meta["K_file"], np.float64)
        iw, ih = meta["image_size"]
        derived = Kf if (iw, ih) == (w, h) else scale_intrinsics(Kf, w / iw, h / ih)
        if np.allclose(derived, K, rtol=1e-12, atol=1e-12):
            K, image_size = Kf, (int(iw), int(ih))
    T = np.asarray(view.cam_from_world, np.float64)
    R, C = T[:3, :3].copy(), -T[:3, :3].T @ T[:3, 3]
    if meta.get("R") is not None and meta.get("C") is not None:
        R0, C0 = np.asarray(meta["R"], np.float64), np.asarray(meta["C"], np.float64)
        if np.allclose(_pose(R0, C0), T, rtol=1e-12, atol=1e-12):
            R, C = R0, C0
    valid = d[d > 0]
    lo, hi = (float(valid.min()), float(valid.max())) if valid.size else (0.0, 0.0)
    rng = meta.get("depth_range")
    if isinstance(rng, list) and len(rng) == 2 and (valid.size == 0 or (rng[0] <= lo and rng[1] >= hi)):
        lo, hi = float(rng[0]), float(rng[1])
    if meta.get("image_file") is not None:
        image_file = str(meta["image_file"])
    elif view.image_path is not None:
        image_file = Path(os.path.relpath(Path(view.image_path).resolve(), path.parent.resolve())).as_posix()
    else:
        image_file = view.name
    ids = [int(meta.get("view_id", 0))] + [int(i) for i in meta.get("neighbours", [])]
    data = dmap_bytes(
        fmt,
        image_size=image_size,
        depth_range=(lo, hi),
        image_file=image_file,
        ids=ids,
        K=K,
        R=R,
        C=C,
        depth=d,
        normal=n,
        confidence=c,
    )
    write_bytes_atomic(path, data)
    return path
