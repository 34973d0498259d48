"""MVSNet-family network outputs (MVSNet, MVSNet_pytorch, CasMVSNet and its derivatives, PatchmatchNet).

Layout read by :func:`read_mvsnet` and written by :func:`write_mvsnet` (``NNNNNNNN`` is the view id,
zero-padded to 8 digits as ``'{:0>8}'.format(id)`` / ``'%08d' % id`` write it)::

    ROOT/images/NNNNNNNN.jpg | .png       the images
    ROOT/cams/NNNNNNNN_cam.txt            "extrinsic" 4x4 world-to-camera, "intrinsic" 3x3,
                                          then "depth_min depth_interval [depth_num [depth_max]]"
    ROOT/pair.txt                         view count, then per view: ref id / "n src score src score ..."
    MAPS/depth_est/NNNNNNNN.pfm | .bin    depth (camera z), PFM 'Pf' (or a COLMAP dense array)
    MAPS/confidence/NNNNNNNN.pfm          photometric confidence (probability in [0, 1])

``MAPS`` is ``ROOT`` for CasMVSNet (its ``test.py`` writes ``cams/`` and ``images/`` next to the
maps, at the depth maps' resolution); PatchmatchNet and MVSNet_pytorch write only ``depth_est/``
and ``confidence/`` to their ``--outdir`` and read ``images/``, ``cams/``, ``pair.txt`` from the
input scan folder (pass that as ``root`` and the output folder as ``maps``).

Variants read (all found in the public code):

- confidence ``confidence/NNNNNNNN.pfm`` (the final stage); where it is missing, the highest
  ``confidence/NNNNNNNN_stageK.pfm`` (CasMVSNet-derived test scripts also write the earlier stages,
  resized to the final size); ``confidence/NNNNNNNN.npy`` of shape ``(H, W)`` or ``(H, W, S)``
  (stacked stages, the last is the final one); ``.bin`` (PatchmatchNet ``--file_format .bin``).
  ``depth_est/NNNNNNNN_stageK.pfm`` files are ignored: the final depth has no suffix.
- The original TensorFlow MVSNet/R-MVSNet ``test.py``: ``DENSE/depths_mvsnet/NNNNNNNN_init.pfm``
  (depth), ``NNNNNNNN_prob.pfm`` (probability), ``NNNNNNNN.jpg`` and ``NNNNNNNN.txt`` (image and cam,
  both already at the depth map's resolution), ``DENSE/pair.txt``. Pass ``DENSE`` or its
  ``depths_mvsnet``. Read only; :func:`write_mvsnet` writes the layout above.

Conventions converted:

- PFM rows are stored bottom to top: the public ``write_pfm``/``save_pfm`` write ``np.flipud(image)``
  and ``load_pfm``/``read_pfm`` flip back (``cv2.flip(data, 0)`` / ``np.flipud``); so do we
  (:func:`idnrefine.io.maps._read_pfm`). Their scale line is ``'%f\\n' % -1`` = ``-1.000000``
  (little-endian); a positive scale (big-endian) is read too.
- The cam ``extrinsic`` is world-to-camera: ``View.cam_from_world`` as is.
- ``K`` is for the image beside it. When the depth map is smaller than the image (MVSNet_pytorch
  and PatchmatchNet keep full-size input cams), every one of those codebases scales ``K`` as
  ``K[:2] *= s`` (``scale_camera`` in MVSNet, ``intrinsics[:2, :] /= 4`` in MVSNet_pytorch's
  ``eval.py``, ``intrinsic[0] *= w / W`` in PatchmatchNet's ``datasets/mvs.py``) and computes and
  fuses the depth with that ``K``: depth pixel ``u`` lies on the ray through full-size image
  coordinate ``u / s`` (the strided feature grid: feature ``i`` sits on input pixel ``i / s``).
  With ``intrinsics="network"`` (default) we keep exactly that ``K`` (so the depth keeps the
  geometry it was computed with, pixel centres at integers in *that* ``K``) and resample the image
  onto the same grid (``cv2.INTER_AREA`` to the depth size, then shifted by ``0.5 - 0.5 s`` pixels
  so that pixel ``u`` shows image coordinate ``u / s``). ``intrinsics="resize"`` instead treats the
  depth map as a plain resize of the image: ``K`` by :func:`idnrefine.geometry.scale_intrinsics`
  (``u' = (u + 0.5) s - 0.5``) and the image by ``cv2.INTER_AREA`` alone; the depth then sits
  ``0.5 - 0.5 s`` depth pixels (0.375 at s = 1/4) from where the network put it.
- Depth: non-finite or negative values become 0 (missing). Confidence is clipped to [0, 1].
- ``depth_min``/``depth_max`` in ``View.meta``: from the cam's last line as MVSNet's ``load_cam``
  reads it (4 values: min and max; 3 values: ``min + interval * num``); where the line has fewer
  values or zeros (CasMVSNet's ``write_cam`` of a projection matrix writes ``0.0 0.0 0.0 0.0``), the
  range of the depth map's valid values (``meta["depth_range_source"] = "depth map"``).

Written by :func:`write_mvsnet`, byte for byte as the public writers write them: ``save_pfm``
(``Pf``, ``"%d %d\\n"``, ``-1.000000``, rows bottom to top, float32 little-endian), ``write_cam``
(``str()`` of every number followed by a space, the blank lines where ``read_cam_file`` expects
them: extrinsic rows on lines 1-4, intrinsic rows on lines 7-9, the depth range on line 11),
``pair.txt`` as ``colmap2mvsnet.py`` writes it (``"%d\\n%d "`` then ``"%d %f "`` per source), and
``images/NNNNNNNN.jpg``. CasMVSNet's and PatchmatchNet's fusion read the result unchanged.

Checked against: YoYo000/MVSNet ``mvsnet/preprocess.py`` (``load_cam``, ``write_cam``, ``load_pfm``,
``write_pfm``, ``scale_camera``) @0090bf35, ``mvsnet/test.py`` @078038bb, ``mvsnet/colmap2mvsnet.py``
@887dfd16; alibaba/cascade-stereo ``CasMVSNet/test.py`` and ``CasMVSNet/datasets/data_io.py``
@85691ed9; xy-guo/MVSNet_pytorch ``eval.py`` @da168148; FangjinhuaWang/PatchmatchNet
``datasets/data_io.py`` @209819d1, ``datasets/mvs.py`` @210b80f8, ``eval.py`` @029c2b10.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np

from idnrefine.errors import IdnError
from idnrefine.geometry import scale_intrinsics
from idnrefine.io import colmap_dense
from idnrefine.io.atomic import write_bytes_atomic, write_text_atomic
from idnrefine.io.colmap import read_image
from idnrefine.io.maps import _read_pfm, clean
from idnrefine.records import Scene, View

LAYOUT = "mvsnet"
IMAGE_SUFFIXES = (".jpg", ".png", ".jpeg")
INTRINSICS_RULES = ("network", "resize")
#: depth hypotheses written to a cam's last line when the view does not say (CasMVSNet's default)
DEPTH_NUM = 192
_TF_FOLDER = "depths_mvsnet"


# ------------------------------------------------------------------------------ small readers


def _numbers(words: Sequence[str], path: Path, what: str) -> list[float]:
    out = []
    for w in words:
        try:
            out.append(float(w))
        except ValueError:
            raise IdnError(f"{what}: {w!r} is not a number", path) from None
    return out


def read_cam(path: str | Path) -> tuple[np.ndarray, np.ndarray, list[float]]:
    """An MVSNet cam file: ``(cam_from_world (4,4), K (3,3), depth line values)``.

    Read by words as MVSNet's ``load_cam`` does: ``extrinsic``, 16 numbers, ``intrinsic``, 9 numbers,
    then 0 to 4 numbers (``depth_min depth_interval [depth_num [depth_max]]``).

    Raises:
        IdnError: missing file, a missing or extra line, a word that is not a number, a pose that is
            not rigid or intrinsics that are not a pinhole ``K``.
    """
    path = Path(path)
    if not path.is_file():
        raise IdnError("cam file not found", path)
    try:
        words = path.read_text().split()
    except (OSError, UnicodeDecodeError) as e:
        raise IdnError(f"cannot read cam file: {e}", path) from None
    if not words or words[0] != "extrinsic":
        raise IdnError("not an MVSNet cam file: it must start with the line 'extrinsic'", path)
    if "intrinsic" not in words:
        raise IdnError("cam file has no 'intrinsic' line", path)
    k = words.index("intrinsic")
    if k != 17:
        raise IdnError(
            f"cam file: expected 4 lines of 4 extrinsic numbers before 'intrinsic', found {k - 1} numbers", path
        )
    if len(words) < 27:
        raise IdnError(f"cam file: expected 3 lines of 3 intrinsic numbers, found {len(words) - 18} numbers", path)
    if len(words) > 31:
        raise IdnError(f"cam file: {len(words) - 27} values after the intrinsics, at most 4 (the depth range)", path)
    T = np.asarray(_numbers(words[1:17], path, "extrinsic"), np.float64).reshape(4, 4)
    K = np.asarray(_numbers(words[18:27], path, "intrinsic"), np.float64).reshape(3, 3)
    depth_line = _numbers(words[27:], path, "depth range")
    if not np.all(np.isfinite(T)) or not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
        raise IdnError(f"extrinsic is not a 4x4 rigid transform (last row {T[3].tolist()})", path)
    R = T[:3, :3]
    if abs(np.linalg.det(R) - 1.0) > 1e-2 or not np.allclose(R @ R.T, np.eye(3), atol=1e-2):
        raise IdnError("extrinsic rotation is not a rotation (det or orthonormality off by more than 1e-2)", path)
    if not np.all(np.isfinite(K)) or not np.allclose(K[2], [0, 0, 1], atol=1e-9) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise IdnError(f"intrinsic is not a pinhole K (rows {K.tolist()})", path)
    return T, K, depth_line


def read_pair(path: str | Path) -> list[tuple[int, list[tuple[int, float]]]]:
    """``pair.txt``: ``[(ref_id, [(src_id, score), ...]), ...]`` in file order.

    Raises:
        IdnError: missing or truncated file, words that are not numbers, a view listed twice, or
            values after the announced number of views.
    """
    path = Path(path)
    if not path.is_file():
        raise IdnError("pair file not found", path)
    words = path.read_text().split()
    if not words:
        raise IdnError("empty pair file", path)

    def integer(i: int, what: str) -> int:
        if i >= len(words):
            raise IdnError(f"pair file ends early: {what} missing", path)
        try:
            return int(words[i])
        except ValueError:
            raise IdnError(f"pair file: {what} {words[i]!r} is not an integer", path) from None

    n = integer(0, "view count")
    out: list[tuple[int, list[tuple[int, float]]]] = []
    seen = set()
    i = 1
    for k in range(n):
        ref = integer(i, f"reference id of view {k + 1} of {n}")
        m = integer(i + 1, f"source count of view {ref}")
        i += 2
        if ref in seen:
            raise IdnError(f"pair file lists view {ref} twice", path)
        seen.add(ref)
        srcs = []
        for j in range(m):
            src = integer(i, f"source {j + 1} of {m} of view {ref}")
            if i + 1 >= len(words):
                raise IdnError(f"pair file ends early: score of source {src} of view {ref} missing", path)
            try:
                score = float(words[i + 1])
            except ValueError:
                raise IdnError(f"pair file: score {words[i + 1]!r} of view {ref} is not a number", path) from None
            srcs.append((src, score))
            i += 2
        out.append((ref, srcs))
    if i != len(words):
        raise IdnError(f"pair file has {len(words) - i} values after the {n} views it announces", path)
    return out


def _map_file(path: Path, kind: str) -> np.ndarray:
    """One single-channel map from ``.pfm``, ``.bin`` (COLMAP) or ``.npy`` (last channel = final stage)."""
    s = path.suffix.lower()
    if s == ".pfm":
        a = _read_pfm(path)
    elif s == ".bin":
        a = colmap_dense.read_array(path)
    else:
        try:
            a = np.load(path, allow_pickle=False)
        except Exception as e:  # ValueError/EOFError for damaged files
            raise IdnError(f"corrupt .npy file: {e}", path) from None
        if a.ndim == 3:
            a = a[..., -1]  # stacked stage confidences, final stage last
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim != 2 or a.size == 0 or not np.issubdtype(a.dtype, np.number):
        raise IdnError(f"a {kind} map must have one channel, got shape {a.shape}", path)
    return clean(a, kind)


# ------------------------------------------------------------------------------ layout


class _Layout:
    """Where the files of one folder are (pytorch-style or the TensorFlow ``depths_mvsnet``)."""

    def __init__(self, root: Path, maps: Path | None):
        self.root = root
        tf = root / _TF_FOLDER if (root / _TF_FOLDER).is_dir() else root
        self.tf = maps is None and not (root / "depth_est").is_dir() and any(tf.glob("*_init.pfm"))
        if self.tf:
            self.maps = tf
            self.pair = tf / "pair.txt" if (tf / "pair.txt").is_file() else tf.parent / "pair.txt"
        else:
            self.maps = maps if maps is not None else root
            self.pair = root / "pair.txt"
        self.variant = "tensorflow" if self.tf else "pytorch"

    def depth_ids(self) -> dict[int, Path]:
        """``{view id: depth file}``; the id is the number the file name spells (``00000003``)."""
        out: dict[int, Path] = {}
        if self.tf:
            for p in self.maps.glob("*_init.pfm"):
                stem = p.name[: -len("_init.pfm")]
                if stem.isdigit():
                    out[int(stem)] = p
            return out
        folder = self.maps / "depth_est"
        if not folder.is_dir():
            return out
        for suffix in (".bin", ".pfm"):  # .pfm wins where both exist
            for p in folder.glob(f"*{suffix}"):
                if p.stem.isdigit():
                    out[int(p.stem)] = p
        return out

    @staticmethod
    def stem(depth_file: Path) -> str:
        """The id as its files spell it (``'{:0>8}'.format(id)`` in the public code)."""
        name = depth_file.name
        return name[: -len("_init.pfm")] if name.endswith("_init.pfm") else depth_file.stem

    def cam(self, stem: str) -> Path:
        return self.maps / f"{stem}.txt" if self.tf else self.root / "cams" / f"{stem}_cam.txt"

    def image(self, stem: str) -> Path:
        folder = self.maps if self.tf else self.root / "images"
        for suffix in IMAGE_SUFFIXES:
            p = folder / f"{stem}{suffix}"
            if p.is_file():
                return p
        raise IdnError(f"image not found (looked for {stem}.jpg, .png, .jpeg)", folder)

    def confidence(self, stem: str) -> tuple[Path | None, list[str]]:
        """The confidence file of a view and the names of every confidence file it has."""
        if self.tf:
            p = self.maps / f"{stem}_prob.pfm"
            return (p, [p.name]) if p.is_file() else (None, [])
        folder = self.maps / "confidence"
        if not folder.is_dir():
            return None, []
        found = sorted(
            p.name
            for p in folder.glob(f"{stem}*")
            if p.suffix.lower() in (".pfm", ".npy", ".bin") and (p.stem == stem or p.stem.startswith(stem + "_"))
        )
        for suffix in (".pfm", ".npy", ".bin"):
            if f"{stem}{suffix}" in found:
                return folder / f"{stem}{suffix}", found
        stages = []
        for name in found:
            rest = Path(name).stem[len(stem) :]
            if Path(name).suffix.lower() == ".pfm" and rest.startswith("_stage") and rest[6:].isdigit():
                stages.append((int(rest[6:]), name))
        if stages:
            return folder / max(stages)[1], found
        return None, found


def detect_mvsnet(folder: str | Path) -> bool:
    """True when ``folder`` holds MVSNet-family depth maps: ``depth_est/`` beside ``cams/`` (or
    ``images/`` + ``pair.txt``), or a TensorFlow MVSNet ``depths_mvsnet/`` (``*_init.pfm``)."""
    f = Path(folder)
    if not f.is_dir():
        return False
    lay = _Layout(f, None)
    if lay.tf:
        return True
    if not lay.depth_ids():
        return False
    return (f / "cams").is_dir() or ((f / "images").is_dir() and (f / "pair.txt").is_file())


def _fit_image(
    img: np.ndarray, K: np.ndarray, hw: tuple[int, int], rule: str, path: Path
) -> tuple[np.ndarray, np.ndarray]:
    """The image and ``K`` on the depth map's pixel grid (see the module docstring)."""
    h, w = hw
    H, W = img.shape[:2]
    if (H, W) == (h, w):
        return img, K
    sx, sy = w / W, h / H
    if abs(H * sx - h) > 1.0 and abs(W * sy - w) > 1.0:
        raise IdnError(
            f"image is {W}x{H} but its depth map {w}x{h} has another aspect ratio (did the network crop its "
            "input?); crop the images and their cams as the network did",
            path,
        )
    small = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if w < W else cv2.INTER_LINEAR)
    if rule == "resize":
        return small, scale_intrinsics(K, sx, sy)
    Kn = K.copy()
    Kn[0] *= sx  # K[:2] *= s, as the networks and their fusion scale it
    Kn[1] *= sy
    # INTER_AREA pixel j shows image coordinate (j + 0.5) / s - 0.5; pixel u must show u / s
    M = np.array([[1.0, 0.0, -(0.5 - 0.5 * sx)], [0.0, 1.0, -(0.5 - 0.5 * sy)]], np.float64)
    small = cv2.warpAffine(
        small, M, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE
    )
    return small, Kn


def _depth_range(line: list[float], depth: np.ndarray) -> tuple[float, float, str]:
    d_min = line[0] if line else 0.0
    d_max = 0.0
    if len(line) >= 4:
        d_max = line[3]
    elif len(line) == 3:
        d_max = line[0] + line[1] * line[2]  # load_cam: depth_max = min + interval * num
    if d_min > 0 and d_max > d_min and np.isfinite(d_max):
        return float(d_min), float(d_max), "cam"
    valid = depth[depth > 0]
    if valid.size == 0:
        return 0.0, 0.0, "depth map"
    return float(valid.min()), float(valid.max()), "depth map"


def _select(ids: list[int], names: dict[int, str], frames: Sequence[str | int] | None, root: Path) -> list[int]:
    if frames is None:
        return ids
    lookup: dict[str, int] = {}
    for i in ids:
        lookup[names[i]] = i
        lookup[Path(names[i]).stem] = i
    out, unknown = set(), []
    for f in frames:
        if isinstance(f, (int, np.integer)) and not isinstance(f, bool):
            if int(f) in names:
                out.add(int(f))
            else:
                unknown.append(str(f))
        elif str(f) in lookup:
            out.add(lookup[str(f)])
        else:
            unknown.append(str(f))
    if unknown:
        raise IdnError(f"frames not in this folder: {', '.join(unknown)}", root)
    return sorted(out)


# ------------------------------------------------------------------------------ reader


def read_mvsnet(
    root: str | Path,
    *,
    maps: str | Path | None = None,
    frames: Sequence[str | int] | None = None,
    intrinsics: str = "network",
) -> Scene:
    """Read MVSNet-family network outputs (layout and conventions in the module docstring).

    Args:
        root: the folder with ``images/``, ``cams/``, ``pair.txt`` (and, for CasMVSNet, the maps);
            or a TensorFlow MVSNet dense folder / its ``depths_mvsnet``.
        maps: the folder with ``depth_est/`` and ``confidence/`` when it is not ``root``
            (PatchmatchNet's and MVSNet_pytorch's ``--outdir``).
        frames: subset by view name (``"00000003.jpg"``), ``"00000003"`` or integer view id.
        intrinsics: ``"network"`` (default) or ``"resize"``: how ``K`` and the image are brought to
            a depth map smaller than its image (module docstring).
    Returns:
        Scene of the views that have a depth map, by id. Each View: ``name`` = the image file name,
        ``image`` and ``K`` at the depth map's resolution, ``cam_from_world``, ``depth``,
        ``confidence`` (None where no confidence file exists), ``meta`` = ``{"input": "network",
        "layout": "mvsnet", "variant", "view_id", "depth_min", "depth_max", "depth_range_source",
        "cam_depth_line", "pair_sources" (source names, best first), "pair_scores", "depth_file",
        "confidence_file", "confidence_files", "image_size"}``. ``Scene.meta``: ``{"layout":
        "mvsnet", "variant", "pairs": {name: [source names best first]}, "maps", "intrinsics"}``.
    Raises:
        IdnError: missing folder or files, corrupt maps or cams, a ``pair.txt`` naming a view that
            has no depth map, cam or image, maps whose size does not fit, unknown ``frames``.
    """
    root = Path(root)
    if intrinsics not in INTRINSICS_RULES:
        raise ValueError(f"intrinsics must be one of {INTRINSICS_RULES}, got {intrinsics!r}")
    if not root.is_dir():
        raise IdnError("MVSNet folder not found", root)
    maps_dir = Path(maps) if maps is not None else None
    if maps_dir is not None and not maps_dir.is_dir():
        raise IdnError("maps folder not found", maps_dir)
    lay = _Layout(root, maps_dir)
    depth_files = lay.depth_ids()
    if not depth_files:
        looked = "depths_mvsnet/NNNNNNNN_init.pfm" if lay.tf else "depth_est/NNNNNNNN.pfm"
        raise IdnError(f"no MVSNet depth maps ({looked})", lay.maps)
    ids = sorted(depth_files)
    stems = {i: lay.stem(depth_files[i]) for i in ids}
    images = {i: lay.image(stems[i]) for i in ids}
    names = {i: images[i].name for i in ids}

    pairs: dict[int, list[tuple[int, float]]] = {}
    if lay.pair.is_file():
        for ref, srcs in read_pair(lay.pair):
            if not srcs:
                continue  # the public readers skip views without sources
            for v in [ref] + [s for s, _ in srcs]:
                if v not in depth_files:
                    where = f"{lay.maps}/{v:08d}_init.pfm" if lay.tf else f"{lay.maps}/depth_est/{v:08d}.pfm"
                    raise IdnError(f"pair file names view {v}, which has no depth map ({where})", lay.pair)
            pairs[ref] = sorted(srcs, key=lambda t: -t[1])  # best first, file order among equals

    views = []
    for i in _select(ids, names, frames, root):
        T, K, line = read_cam(lay.cam(stems[i]))
        depth = _map_file(depth_files[i], "depth")
        h, w = depth.shape
        img_path = images[i]
        img = read_image(img_path)
        image_size = [int(img.shape[1]), int(img.shape[0])]
        img, Kd = _fit_image(img, K, (h, w), intrinsics, img_path)
        conf_path, conf_files = lay.confidence(stems[i])
        conf = None
        if conf_path is not None:
            conf = _map_file(conf_path, "confidence")
            if conf.shape != depth.shape:
                ch, cw = conf.shape
                if abs(ch * w / cw - h) > 1.0:
                    raise IdnError(
                        f"confidence map is {cw}x{ch}, its depth map {w}x{h}: not the same aspect", conf_path
                    )
                conf = cv2.resize(conf, (w, h), interpolation=cv2.INTER_NEAREST)
        d_min, d_max, source = _depth_range(line, depth)
        srcs = pairs.get(i, [])
        views.append(
            View(
                name=names[i],
                image=np.ascontiguousarray(img),
                K=Kd,
                cam_from_world=T,
                depth=depth,
                confidence=conf,
                image_path=img_path,
                meta={
                    "input": "network",
                    "layout": LAYOUT,
                    "variant": lay.variant,
                    "view_id": i,
                    "depth_min": d_min,
                    "depth_max": d_max,
                    "depth_range_source": source,
                    "cam_depth_line": line,
                    "pair_sources": [names[s] for s, _ in srcs],
                    "pair_scores": [float(sc) for _, sc in srcs],
                    "depth_file": str(depth_files[i]),
                    "confidence_file": None if conf_path is None else str(conf_path),
                    "confidence_files": conf_files,
                    "image_size": image_size,
                },
            )
        )
    return Scene(
        views=views,
        root=root,
        meta={
            "layout": LAYOUT,
            "variant": lay.variant,
            "pairs": {names[r]: [names[s] for s, _ in srcs] for r, srcs in pairs.items()},
            "maps": str(lay.maps),
            "intrinsics": intrinsics,
        },
    )


# ------------------------------------------------------------------------------ writer


def encode_pfm(a: np.ndarray) -> bytes:
    """The bytes the public ``save_pfm``/``write_pfm`` write for a float32 ``(H, W)`` map on a
    little-endian machine: ``Pf``, ``"W H"``, ``-1.000000``, rows bottom to top."""
    a = np.asarray(a, dtype="<f4")
    if a.ndim != 2:
        raise ValueError(f"a depth/confidence map must be (H, W), got {a.shape}")
    head = f"Pf\n{a.shape[1]} {a.shape[0]}\n{-1.0:f}\n"  # save_pfm: "%f\n" % scale
    return head.encode("utf-8") + np.ascontiguousarray(np.flipud(a)).tobytes()


def cam_text(cam_from_world: np.ndarray, K: np.ndarray, depth_line: Sequence[float]) -> str:
    """A cam file as MVSNet's/CasMVSNet's ``write_cam`` writes it (``str()`` of each float64)."""
    T = np.asarray(cam_from_world, np.float64)
    Kf = np.asarray(K, np.float64)
    out = ["extrinsic\n"]
    out += ["".join(str(float(v)) + " " for v in row) + "\n" for row in T]
    out.append("\nintrinsic\n")
    out += ["".join(str(float(v)) + " " for v in row) + "\n" for row in Kf]
    out.append("\n" + " ".join(str(float(v)) for v in depth_line) + "\n")
    return "".join(out)


def pair_text(pairs: Sequence[tuple[int, Sequence[tuple[int, float]]]]) -> str:
    """``pair.txt`` as MVSNet's ``colmap2mvsnet.py`` writes it."""
    out = [f"{len(pairs)}\n"]
    for ref, srcs in pairs:
        out.append(f"{int(ref)}\n{len(srcs)} ")
        out += [f"{int(s)} {float(sc):f} " for s, sc in srcs]
        out.append("\n")
    return "".join(out)


def _view_id(v: View, index: int) -> int:
    vid = v.meta.get("view_id")
    if isinstance(vid, (int, np.integer)) and not isinstance(vid, bool) and vid >= 0:
        return int(vid)
    stem = Path(v.name).stem
    return int(stem) if stem.isdigit() else index


def _encode_jpg(v: View, path: Path) -> bytes:
    img = np.ascontiguousarray(np.asarray(v.image, np.uint8))
    src = v.image_path
    if src is not None and Path(src).suffix.lower() in (".jpg", ".jpeg") and Path(src).is_file():
        data = Path(src).read_bytes()  # the file as it is, where it decodes to exactly this image
        dec = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
        if dec is not None and dec.shape == img.shape and np.array_equal(dec[..., ::-1], img):
            return data
    ok, buf = cv2.imencode(".jpg", img[..., ::-1])
    if not ok:
        raise IdnError("image encoding failed", path)
    return buf.tobytes()


def write_mvsnet(
    views: Scene | Sequence[View],
    root: str | Path,
    *,
    depth: Mapping[str, np.ndarray] | None = None,
    confidence: Mapping[str, np.ndarray] | None = None,
    pairs: Mapping[str, Sequence[str]] | None = None,
) -> Path:
    """Write views as MVSNet-family outputs that CasMVSNet's/PatchmatchNet's fusion read unchanged.

    ``ROOT/images/NNNNNNNN.jpg`` (the source JPEG copied where it decodes to the view's image, else
    encoded), ``cams/NNNNNNNN_cam.txt`` (``cam_from_world``, ``K``, the depth range: the view's
    ``cam_depth_line`` where it has one, else ``depth_min (max - min) / (192 - 1) 192 depth_max``),
    ``depth_est/NNNNNNNN.pfm``, ``confidence/NNNNNNNN.pfm`` (where the view has one) and ``pair.txt``
    (source scores as read, else ``n, n - 1, ...``). Ids: ``meta["view_id"]``, else the name's stem
    when it is a number, else the view's index. Every file is written atomically.

    Args:
        views: a Scene (its ``meta["pairs"]`` is the default for ``pairs``) or views.
        root: the output folder.
        depth: ``{view name: (H, W) depth}`` to write instead of ``View.depth`` (e.g. refined).
        confidence: ``{view name: (H, W) confidence in [0, 1]}`` instead of ``View.confidence``.
        pairs: ``{view name: [source names, best first]}``; default the Scene's or each view's
            ``meta["pair_sources"]``.
    Returns:
        ``root``.
    Raises:
        IdnError: a view without depth, maps whose size differs from the image, two views with one
            id, or a pair naming a view that is not written.
    """
    root = Path(root)
    scene_pairs: Mapping[str, Sequence[str]] = {}
    if isinstance(views, Scene):
        scene_pairs = views.meta.get("pairs") or {}
        views = views.views
    views = list(views)
    depth = depth or {}
    confidence = confidence or {}
    ids: dict[str, int] = {}
    for k, v in enumerate(views):
        i = _view_id(v, k)
        if i in ids.values():
            other = next(n for n, j in ids.items() if j == i)
            raise IdnError(f"views {other!r} and {v.name!r} would both be written as view {i:08d}", root)
        ids[v.name] = i
    pair_rows = []
    for v in views:
        i = ids[v.name]
        d = depth.get(v.name, v.depth)
        if d is None:
            raise IdnError(f"view {v.name!r} has no depth map to write", root)
        d = clean(np.asarray(d, np.float32), "depth")
        if d.shape != (v.height, v.width):
            raise IdnError(
                f"depth of view {v.name!r} is {d.shape[1]}x{d.shape[0]}, its image {v.width}x{v.height}", root
            )
        c = confidence.get(v.name, v.confidence)
        line = v.meta.get("cam_depth_line")
        if not (isinstance(line, list) and 2 <= len(line) <= 4):
            valid = d[d > 0]
            lo = float(v.meta.get("depth_min") or (valid.min() if valid.size else 0.0))
            hi = float(v.meta.get("depth_max") or (valid.max() if valid.size else 0.0))
            line = [lo, (hi - lo) / (DEPTH_NUM - 1), float(DEPTH_NUM), hi]
        write_bytes_atomic(root / "images" / f"{i:08d}.jpg", _encode_jpg(v, root / "images" / f"{i:08d}.jpg"))
        write_text_atomic(root / "cams" / f"{i:08d}_cam.txt", cam_text(v.cam_from_world, v.K, line))
        write_bytes_atomic(root / "depth_est" / f"{i:08d}.pfm", encode_pfm(d))
        if c is not None:
            c = clean(np.asarray(c, np.float32), "confidence")
            if c.shape != d.shape:
                raise IdnError(
                    f"confidence of view {v.name!r} is {c.shape[1]}x{c.shape[0]}, its depth {d.shape[1]}x{d.shape[0]}",
                    root,
                )
            write_bytes_atomic(root / "confidence" / f"{i:08d}.pfm", encode_pfm(c))
        srcs = (pairs or scene_pairs).get(v.name, v.meta.get("pair_sources") or [])
        scores = v.meta.get("pair_scores") or []
        known = pairs is None and list(srcs) == list(v.meta.get("pair_sources") or []) and len(scores) == len(srcs)
        row = []
        for rank, s in enumerate(srcs):
            if s not in ids:
                raise IdnError(f"pair of view {v.name!r} names {s!r}, which is not written", root)
            row.append((ids[s], float(scores[rank]) if known else float(len(srcs) - rank)))
        pair_rows.append((i, row))
    write_text_atomic(root / "pair.txt", pair_text(pair_rows))
    return root
