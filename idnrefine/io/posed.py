"""Posed-image folders -> :class:`~idnrefine.records.Scene` (for ``mvs``, training, evaluation).

Depth that comes with these layouts is ground truth (a depth sensor), so it goes to
``View.gt_depth`` in metres (0 = none; NaN/inf/negative also become 0); ``View.depth`` stays None.
View names are image file names (``"00003.png"``), so output files are named as COLMAP would.

Layouts (``read_posed(..., layout=...)``; ``"auto"`` tries them in this order):

``idn`` (ours; written by :func:`write_idn_folder`)::

    images/NAME.png|.jpg
    depth/STEM.png (uint16, metres = value / depth_scale) | STEM.npy | STEM.exr (metres)   optional
    cameras.json  {"format": "idn", "version": 1, "depth_scale": 1000.0,
                   "frames": [{"name": "NAME.png",
                               "K": [[fx,0,cx],[0,fy,cy],[0,0,1]]  (or "fx","fy","cx","cy"),
                               "cam_from_world": 4x4 row-major, WORLD-TO-CAMERA
                                   (or "world_from_cam": 4x4 camera-to-world),
                               "depth": "depth/STEM.png"  (optional)}, ...]}

``deepvideomvs`` (DeepVideoMVS, e.g. ``hololens-000``): ``images/*.png``, ``depth/*.png`` (uint16
millimetres), ``poses.txt`` (line i = i-th image in sorted order, 16 numbers, camera-to-world,
row-major), ``K.txt`` (3x3).

``scannet`` (ScanNet SensReader export): ``color/N.jpg``, ``depth/N.png`` (uint16 mm),
``pose/N.txt`` (4x4 camera-to-world), ``intrinsic/intrinsic_color.txt`` (4x4). ScanNet depth is
smaller than colour (640x480 vs 1296x968): we work at the **depth resolution**: the colour image is
resized to it (INTER_AREA) and the colour ``K`` scaled to match (pixel centres at integers,
``u' = (u + 0.5) s - 0.5``). Frames whose pose is not finite (ScanNet marks lost tracking with
``-inf``) are skipped; ``Scene.meta["skipped"]`` lists them.

``tum`` (TUM RGB-D): ``rgb.txt``, ``depth.txt``, ``groundtruth.txt`` (``timestamp tx ty tz qx qy
qz qw``, camera-to-world). Each rgb frame takes the depth frame and the pose with the nearest
timestamp; frames with no depth or pose within 0.02 s are skipped. Depth png / 5000 = metres.
Intrinsics: ``K.txt`` (3x3) or ``calibration.txt`` (``fx fy cx cy``) in the folder override the
defaults; otherwise the standard ones chosen by ``freiburg1``/``freiburg2``/``freiburg3`` in the
folder name, else the ROS default (525, 525, 319.5, 239.5).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from idnrefine.errors import IdnError
from idnrefine.geometry import scale_intrinsics
from idnrefine.io.atomic import write_bytes_atomic, write_text_atomic
from idnrefine.io.colmap import read_image
from idnrefine.io.maps import check_shape, load_map, save_map
from idnrefine.io.names import safe_name
from idnrefine.records import Scene, View

LAYOUTS = ("idn", "deepvideomvs", "scannet", "tum")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
#: TUM RGB-D standard intrinsics (fx, fy, cx, cy), https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats
TUM_INTRINSICS = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
    "default": (525.0, 525.0, 319.5, 239.5),
}
TUM_DEPTH_SCALE = 5000.0
TUM_MAX_DT = 0.02
MM = 1000.0

_LOOKED_FOR = (
    "cameras.json (idn), images/ + poses.txt + K.txt (deepvideomvs), "
    "color/ + pose/ + intrinsic/ (scannet), rgb.txt + depth.txt + groundtruth.txt (tum)"
)


def detect_layout(folder: str | Path) -> str:
    """Which layout a folder has; IdnError naming what was looked for if none."""
    f = Path(folder)
    if not f.is_dir():
        raise IdnError("posed-image folder not found", f)
    if (f / "cameras.json").is_file():
        return "idn"
    if (f / "poses.txt").is_file() and (f / "K.txt").is_file() and (f / "images").is_dir():
        return "deepvideomvs"
    if (f / "color").is_dir() and (f / "pose").is_dir() and (f / "intrinsic").is_dir():
        return "scannet"
    if all((f / n).is_file() for n in ("rgb.txt", "depth.txt", "groundtruth.txt")):
        return "tum"
    raise IdnError(f"unknown posed-image layout; looked for {_LOOKED_FOR}", f)


def _number_lines(path: Path) -> list[tuple[int, list[float]]]:
    """The numbers of a text file, per line: ``[(line number, numbers)]``; blank and ``#`` lines
    skipped. IdnError naming the line and the text that is not a number (never numpy's words)."""
    if not path.is_file():
        raise IdnError("file not found", path)
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise IdnError("not a text file of numbers", path) from None
    rows = []
    for k, line in enumerate(text.splitlines(), start=1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        try:
            rows.append((k, [float(x) for x in parts]))
        except ValueError:
            bad = next(x for x in parts if not _is_number(x))
            raise IdnError(f"line {k}: {bad[:40]!r} is not a number", path) from None
    return rows


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _load_matrix(path: Path, shape: tuple[int, int]) -> np.ndarray:
    """A ``shape`` matrix written as numbers in a text file (any line layout, e.g. one row a line)."""
    rows = _number_lines(path)
    values = [x for _, r in rows for x in r]
    need = shape[0] * shape[1]
    if len(values) != need:
        raise IdnError(
            f"expected a {shape[0]}x{shape[1]} matrix ({need} numbers), found {len(values)} numbers "
            f"on {len(rows)} lines",
            path,
        )
    return np.asarray(values, dtype=np.float64).reshape(shape)


def _matrix(value: object, shape: tuple[int, int], what: str, path: Path) -> np.ndarray:
    """A ``shape`` matrix from a JSON value (nested lists or a flat list of numbers)."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise IdnError(f"{what} must be {shape[0]}x{shape[1]} numbers, found {_short(value)}", path) from None
    if a.size != shape[0] * shape[1]:
        raise IdnError(f"{what} must be {shape[0]}x{shape[1]} numbers, found {a.size}", path)
    return a.reshape(shape)


def _short(value: object) -> str:
    text = json.dumps(value) if isinstance(value, (list, dict, str, int, float, bool)) or value is None else repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _images_in(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise IdnError("image folder not found", folder)
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith("."))


def _select(names: list[str], frames: Sequence[str | int] | None, folder: Path) -> list[int]:
    """Indices into ``names`` chosen by ``frames`` (names, stems or integer indices)."""
    if frames is None:
        return list(range(len(names)))
    lookup = {n: i for i, n in enumerate(names)}
    lookup.update({Path(n).stem: i for i, n in enumerate(names) if Path(n).stem not in lookup})
    out, unknown = [], []
    for f in frames:
        if isinstance(f, (int, np.integer)) and not isinstance(f, bool):
            if -len(names) <= f < len(names):
                out.append(int(f) % len(names))
            else:
                unknown.append(str(f))
        elif str(f) in lookup:
            out.append(lookup[str(f)])
        else:
            unknown.append(str(f))
    if unknown:
        raise IdnError(f"frames not in this folder: {', '.join(unknown)}", folder)
    return sorted(set(out))


def _pose_c2w(m: np.ndarray, path: Path, where: str = "") -> np.ndarray:
    """World-to-camera from a camera-to-world 4x4; IdnError if it is not a rigid transform.

    ``where`` (e.g. ``"line 3: "``) says which pose of the file it is.
    """
    if not np.all(np.isfinite(m)):
        raise IdnError(f"{where}pose is not finite", path)
    R = m[:3, :3]
    if abs(np.linalg.det(R) - 1.0) > 1e-2:
        raise IdnError(
            f"{where}pose rotation has determinant {np.linalg.det(R):.3f}, expected 1 "
            "(a camera-to-world rotation, row-major)",
            path,
        )
    if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], atol=1e-4):
        raise IdnError(f"{where}pose's last row is {_short(m[3].tolist())}, expected 0 0 0 1", path)
    return np.linalg.inv(m)


def _gt(path: Path, hw: tuple[int, int], depth_scale: float) -> np.ndarray:
    d = load_map(path, kind="depth", depth_scale=depth_scale)
    check_shape(d, hw, path, "depth")
    return d


# -------------------------------------------------------------------------------------- idn


def _read_idn(folder: Path, frames) -> Scene:
    cj = folder / "cameras.json"
    if not cj.is_file():
        raise IdnError("cameras.json not found", cj)
    try:
        meta = json.loads(cj.read_text())
        entries = meta["frames"]
        scale = float(meta.get("depth_scale", MM))
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as ex:
        raise IdnError(f"not a valid idn cameras.json ({type(ex).__name__}: {ex})", cj) from None
    names = [str(e.get("name", "")) for e in entries]
    views = []
    for i in _select(names, frames, folder):
        e = entries[i]
        where = f"frame {names[i]!r}"
        if not isinstance(e, dict):
            raise IdnError(f"{where}: bad camera entry (expected an object, found {_short(e)})", cj)
        if "K" in e:
            K = _matrix(e["K"], (3, 3), f'{where}: "K"', cj)
        elif all(k in e for k in ("fx", "fy", "cx", "cy")):
            f = _matrix([e["fx"], e["fy"], e["cx"], e["cy"]], (1, 4), f'{where}: "fx", "fy", "cx", "cy"', cj)[0]
            K = np.array([[f[0], 0, f[2]], [0, f[1], f[3]], [0, 0, 1]], dtype=np.float64)
        else:
            raise IdnError(f'{where}: bad camera entry (expected "K" or "fx", "fy", "cx", "cy")', cj)
        if "cam_from_world" in e:
            T = _matrix(e["cam_from_world"], (4, 4), f'{where}: "cam_from_world"', cj)
        elif "world_from_cam" in e:
            T = _pose_c2w(_matrix(e["world_from_cam"], (4, 4), f'{where}: "world_from_cam"', cj), cj, f"{where}: ")
        else:
            raise IdnError(f'{where}: bad camera entry (expected "cam_from_world" or "world_from_cam")', cj)
        if not np.all(np.isfinite(T)) or not np.all(np.isfinite(K)):
            raise IdnError(f"frame {names[i]!r}: non-finite K or pose", cj)
        ipath = folder / e.get("image", f"images/{names[i]}")
        img = read_image(ipath)
        view = View(name=names[i], image=img, K=K, cam_from_world=T, image_path=ipath, meta={"layout": "idn"})
        dpath = e.get("depth")
        if dpath is None:
            for suf in (".png", ".npy", ".exr"):
                cand = folder / "depth" / f"{Path(names[i]).stem}{suf}"
                if cand.is_file():
                    dpath = cand
                    break
        if dpath is not None:
            view.gt_depth = _gt(folder / dpath, img.shape[:2], scale)
        views.append(view)
    return Scene(views=views, root=folder, meta={"layout": "idn", "depth_scale": scale})


def write_idn_folder(folder: str | Path, views: Sequence[View], depth_scale: float = 1000.0) -> Path:
    """Write views as an ``idn`` folder (see the module docstring); every file atomically.

    Images go to ``images/NAME`` (PNG unless the name ends in .jpg/.jpeg; a name without an
    image suffix gets ``.png``); ``gt_depth`` (else ``depth``) to ``depth/STEM.png`` as uint16
    with ``depth_scale`` (metres = value / depth_scale); poses as ``cam_from_world``.

    Returns:
        ``folder``.
    """
    folder = Path(folder)
    frames = []
    for v in views:
        name = v.name if Path(v.name).suffix.lower() in IMAGE_SUFFIXES else f"{v.name}.png"
        ext = Path(name).suffix.lower()
        ok, buf = cv2.imencode(ext, np.ascontiguousarray(np.asarray(v.image, np.uint8)[..., ::-1]))
        if not ok:
            raise IdnError("image encoding failed", folder / "images" / name)
        write_bytes_atomic(folder / "images" / name, buf.tobytes())
        entry = {
            "name": name,
            "image": f"images/{name}",
            "K": np.asarray(v.K, float).tolist(),
            "cam_from_world": np.asarray(v.cam_from_world, float).tolist(),
        }
        d = v.gt_depth if v.gt_depth is not None else v.depth
        if d is not None:
            rel = f"depth/{Path(name).stem}.png"
            save_map(folder / rel, d, kind="depth", depth_scale=depth_scale)
            entry["depth"] = rel
        frames.append(entry)
    doc = {
        "format": "idn",
        "version": 1,
        "pose": "cam_from_world (world-to-camera), 4x4 row-major",
        "depth_scale": float(depth_scale),
        "frames": frames,
    }
    write_text_atomic(folder / "cameras.json", json.dumps(doc, indent=1))
    return folder


# ------------------------------------------------------------------------------ deepvideomvs


def _read_deepvideomvs(folder: Path, frames) -> Scene:
    paths = _images_in(folder / "images")
    if not paths:
        raise IdnError("no images", folder / "images")
    K = _load_matrix(folder / "K.txt", (3, 3))
    pose_path = folder / "poses.txt"
    rows = _number_lines(pose_path)
    for k, r in rows:
        if len(r) != 16:
            raise IdnError(f"line {k}: expected 16 numbers (a 4x4 camera-to-world pose), found {len(r)}", pose_path)
    if len(rows) != len(paths):
        raise IdnError(f"expected {len(paths)} lines of 16 numbers (one per image), found {len(rows)} lines", pose_path)
    names = [p.name for p in paths]
    views = []
    for i in _select(names, frames, folder):
        img = read_image(paths[i])
        line, pose = rows[i]
        T = _pose_c2w(np.asarray(pose, np.float64).reshape(4, 4), pose_path, f"line {line} ({names[i]}): ")
        v = View(
            name=names[i], image=img, K=K.copy(), cam_from_world=T, image_path=paths[i], meta={"layout": "deepvideomvs"}
        )
        dp = folder / "depth" / f"{paths[i].stem}.png"
        if dp.is_file():
            v.gt_depth = _gt(dp, img.shape[:2], MM)
        views.append(v)
    return Scene(views=views, root=folder, meta={"layout": "deepvideomvs", "depth_scale": MM})


# ----------------------------------------------------------------------------------- scannet


def _read_scannet(folder: Path, frames) -> Scene:
    paths = _images_in(folder / "color")
    if not paths:
        raise IdnError("no colour images", folder / "color")
    # ScanNet frame ids are integers: sort numerically, not as text
    paths.sort(key=lambda p: (int(p.stem) if p.stem.isdigit() else 1 << 62, p.stem))
    Kc = _load_matrix(folder / "intrinsic" / "intrinsic_color.txt", (4, 4))[:3, :3]
    names = [p.name for p in paths]
    views, skipped = [], []
    for i in _select(names, frames, folder):
        ppath = folder / "pose" / f"{paths[i].stem}.txt"
        T = _load_matrix(ppath, (4, 4))
        if not np.all(np.isfinite(T)):
            skipped.append(names[i])
            continue
        img = read_image(paths[i])
        K = Kc.copy()
        dp = folder / "depth" / f"{paths[i].stem}.png"
        gt = None
        if dp.is_file():
            gt = load_map(dp, kind="depth", depth_scale=MM)
            h, w = gt.shape
            if (h, w) != img.shape[:2]:
                K = scale_intrinsics(Kc, w / img.shape[1], h / img.shape[0])
                img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        views.append(
            View(
                name=names[i],
                image=img,
                K=K,
                cam_from_world=_pose_c2w(T, ppath),
                image_path=paths[i],
                gt_depth=gt,
                meta={"layout": "scannet"},
            )
        )
    return Scene(views=views, root=folder, meta={"layout": "scannet", "depth_scale": MM, "skipped": skipped})


# --------------------------------------------------------------------------------------- tum


def _tum_list(path: Path, ncols: int, numbers: bool = False) -> tuple[np.ndarray, list[list[str]]]:
    """A TUM list: timestamps and the other fields per line; with ``numbers`` the first ``ncols``
    fields must be numbers (``groundtruth.txt``), checked here where the line is known."""
    if not path.is_file():
        raise IdnError("file not found", path)
    stamps, rows = [], []
    for k, line in enumerate(path.read_text().splitlines()):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) < ncols:
            raise IdnError(f"line {k + 1}: expected {ncols} fields, found {len(parts)}", path)
        try:
            stamps.append(float(parts[0]))
        except ValueError:
            raise IdnError(f"line {k + 1}: bad timestamp {parts[0][:40]!r}", path) from None
        if numbers:
            bad = next((x for x in parts[1:ncols] if not _is_number(x)), None)
            if bad is not None:
                raise IdnError(f"line {k + 1}: {bad[:40]!r} is not a number (expected {ncols} numbers)", path)
        rows.append(parts[1:])
    return np.asarray(stamps, dtype=np.float64), rows


def _nearest(query: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the nearest ``ref`` stamp for each query and the absolute time difference."""
    if ref.size == 0:
        return np.zeros(query.size, np.int64), np.full(query.size, np.inf)
    order = np.argsort(ref)
    rs = ref[order]
    j = np.clip(np.searchsorted(rs, query), 1, max(rs.size - 1, 1)) if rs.size > 1 else np.zeros(query.size, np.int64)
    lo = np.maximum(j - 1, 0)
    pick = np.where(np.abs(rs[lo] - query) <= np.abs(rs[j] - query), lo, j)
    return order[pick], np.abs(rs[pick] - query)


def _quat_to_R(q: np.ndarray) -> np.ndarray:
    """``(N, 4)`` quaternions ``(qx, qy, qz, qw)`` -> ``(N, 3, 3)`` rotations."""
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    return np.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - z * w),
            2 * (x * z + y * w),
            2 * (x * y + z * w),
            1 - 2 * (x * x + z * z),
            2 * (y * z - x * w),
            2 * (x * z - y * w),
            2 * (y * z + x * w),
            1 - 2 * (x * x + y * y),
        ],
        -1,
    ).reshape(-1, 3, 3)


def tum_intrinsics(folder: Path) -> np.ndarray:
    """``K`` of a TUM sequence: ``K.txt`` / ``calibration.txt`` override, else by freiburg name."""
    if (folder / "K.txt").is_file():
        return _load_matrix(folder / "K.txt", (3, 3))
    if (folder / "calibration.txt").is_file():
        fx, fy, cx, cy = _load_matrix(folder / "calibration.txt", (1, 4))[0]
    else:
        name = folder.resolve().name.lower()
        key = next((k for k in ("freiburg1", "freiburg2", "freiburg3") if k in name), "default")
        fx, fy, cx, cy = TUM_INTRINSICS[key]
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def _read_tum(folder: Path, frames) -> Scene:
    t_rgb, rgb = _tum_list(folder / "rgb.txt", 2)
    t_dep, dep = _tum_list(folder / "depth.txt", 2)
    t_gt, gt = _tum_list(folder / "groundtruth.txt", 8, numbers=True)
    if t_rgb.size == 0:
        raise IdnError("no frames listed", folder / "rgb.txt")
    K = tum_intrinsics(folder)
    jd, dtd = _nearest(t_rgb, t_dep)
    jp, dtp = _nearest(t_rgb, t_gt)
    ok = (dtd <= TUM_MAX_DT) & (dtp <= TUM_MAX_DT)
    keep = np.flatnonzero(ok)
    names = [Path(rgb[i][0]).name for i in keep]
    gtv = np.asarray([[float(x) for x in r[:7]] for r in gt], dtype=np.float64).reshape(-1, 7)
    views = []
    for k in _select(names, frames, folder):
        i = keep[k]
        p = gtv[jp[i]]
        c2w = np.eye(4)
        c2w[:3, :3] = _quat_to_R(p[None, 3:7])[0]
        c2w[:3, 3] = p[:3]
        ipath = folder / rgb[i][0]
        img = read_image(ipath)
        v = View(
            name=names[k],
            image=img,
            K=K.copy(),
            cam_from_world=np.linalg.inv(c2w),
            image_path=ipath,
            meta={"layout": "tum", "timestamp": float(t_rgb[i])},
        )
        v.gt_depth = _gt(folder / dep[jd[i]][0], img.shape[:2], TUM_DEPTH_SCALE)
        views.append(v)
    skipped = [Path(rgb[i][0]).name for i in np.flatnonzero(~ok)]
    return Scene(views=views, root=folder, meta={"layout": "tum", "depth_scale": TUM_DEPTH_SCALE, "skipped": skipped})


def read_posed(folder: str | Path, layout: str = "auto", frames: Sequence[str | int] | None = None) -> Scene:
    """Read a posed-image folder (layouts in the module docstring).

    Args:
        folder: the folder.
        layout: ``"auto"`` (detect), ``"idn"``, ``"deepvideomvs"``, ``"scannet"`` or ``"tum"``.
        frames: subset by view name, file stem or index into the layout's frame order.
    Returns:
        Scene whose views have ``image``, ``K``, ``cam_from_world`` and, where the layout has
        depth, ``gt_depth`` in metres (0 = none). ``Scene.meta["layout"]`` names the layout.
    Raises:
        IdnError: missing folder or file, unknown layout, corrupt files, unknown frames, depth
            whose size differs from the image.
    """
    folder = Path(folder)
    if layout == "auto":
        layout = detect_layout(folder)
    elif layout not in LAYOUTS:
        raise IdnError(f"unknown layout {layout!r}; choose auto or one of {', '.join(LAYOUTS)}", folder)
    elif not folder.is_dir():
        raise IdnError("posed-image folder not found", folder)
    reader = {"idn": _read_idn, "deepvideomvs": _read_deepvideomvs, "scannet": _read_scannet, "tum": _read_tum}[layout]
    scene = reader(folder, frames)
    for v in scene.views:  # output files are named after the views
        v.name = safe_name(v.name, folder)
    return scene
