"""COLMAP sparse models and dense workspaces -> :class:`~idnrefine.records.Scene`.

Where things are looked for (``WORKSPACE`` is the folder given):

- the sparse model (``cameras``, ``images``, ``points3D`` as ``.bin`` or ``.txt``, read with
  ``pycolmap.Reconstruction``) in ``WORKSPACE/sparse/``, then ``WORKSPACE/sparse/0/``, then
  ``WORKSPACE`` itself;
- the images in ``WORKSPACE/images/``;
- dense maps, as COLMAP's ``image_undistorter`` + ``patch_match_stereo`` write them, in
  ``WORKSPACE/stereo/depth_maps/NAME.{geometric,photometric}.bin`` and
  ``WORKSPACE/stereo/normal_maps/NAME.{geometric,photometric}.bin``.

Cameras. The solver needs pinhole geometry: ``PINHOLE`` and ``SIMPLE_PINHOLE`` cameras (and any
model whose distortion parameters are all exactly zero) go straight through; ``K`` is built from
the parameters as they are. Models with distortion are **refused** with an :class:`IdnError` that
says how to undistort: ``colmap image_undistorter`` or :func:`undistort_workspace` (which calls
``pycolmap.undistort_images``); the undistorted folder is then a valid input.

Pixel convention. COLMAP's dense stereo and fusion use pixel centres at integer coordinates with
``K`` as stored, which is also our convention (``geometry.py``), so dense maps and ``K`` agree
exactly. COLMAP's SfM keypoints put pixel centres at ``+0.5``; :func:`sparse_depth` therefore
splats a point at the pixel whose centre (integer coordinates) is nearest to its projection, which
is consistent with how depth is unprojected downstream (a half-pixel offset from SfM is inherent
in COLMAP's own dense pipeline too).

Normals. COLMAP's normal maps are unit vectors in the camera frame that face the camera
(``n . r < 0``), the same convention as ours; any stored normal that does not face the camera is
flipped on reading and non-finite ones become the zero vector (missing).

Sparse depth confidence (per kept point, in [0, 1])::

    c = (1 - exp(-(track_len - 1) / 2)) * exp(-(reproj_error / 2 px)^2)

so a 2-view point counts 0.39, a 5-view point 0.86, and an error of 2 px divides by e.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import torch

from idnrefine.errors import IdnError
from idnrefine.geometry import face_camera, project_world
from idnrefine.io import colmap_dense
from idnrefine.io.maps import check_shape, clean
from idnrefine.io.names import safe_name
from idnrefine.records import Scene, View
from idnrefine.tensors import map_tensor, matrix_tensor

#: scale of the reprojection error in the sparse confidence, in pixels
ERROR_SCALE_PX = 2.0
#: scale of the track length in the sparse confidence (views beyond the first two)
TRACK_SCALE = 2.0
UNDISTORT_HINT = (
    "undistort it first: `colmap image_undistorter --image_path IMAGES --input_path MODEL "
    "--output_path OUT` or `idnrefine.io.colmap.undistort_workspace(MODEL_OR_WORKSPACE, OUT)` "
    "(pycolmap.undistort_images), then read OUT"
)


def _import_pycolmap():
    import pycolmap  # imported lazily: heavy, and only this module and workspace.py need it

    return pycolmap


def _has_model(folder: Path) -> bool:
    return any((folder / f"{n}{ext}").is_file() for n in ("cameras", "images") for ext in (".bin", ".txt"))


def find_model(workspace: str | Path) -> Path:
    """The folder holding the sparse model: ``sparse/``, ``sparse/0/`` or ``workspace`` itself.

    Raises:
        IdnError: missing folder or no model in any of the three places.
    """
    ws = Path(workspace)
    if not ws.is_dir():
        raise IdnError("COLMAP workspace not found", ws)
    for cand in (ws / "sparse", ws / "sparse" / "0", ws):
        if cand.is_dir() and _has_model(cand):
            return cand
    raise IdnError("no COLMAP sparse model (cameras/images/points3D .bin or .txt) in sparse/, sparse/0/ or here", ws)


def load_reconstruction(model_dir: str | Path):
    """``pycolmap.Reconstruction`` of a model folder, with corrupt files reported as IdnError."""
    pycolmap = _import_pycolmap()
    model_dir = Path(model_dir)
    for base in ("cameras", "images", "points3D"):
        if not any((model_dir / f"{base}{e}").is_file() for e in (".bin", ".txt")):
            raise IdnError(f"COLMAP model is missing {base}.bin / {base}.txt", model_dir)
    try:
        return pycolmap.Reconstruction(str(model_dir))
    except Exception as e:  # pycolmap raises ValueError/IndexError/RuntimeError on bad files
        raise IdnError(
            f"corrupt or truncated COLMAP model ({type(e).__name__}: {str(e).strip()[:120]})", model_dir
        ) from None


def camera_K(camera, model_dir: Path | None = None) -> np.ndarray:
    """``(3, 3)`` float64 pinhole ``K`` of a pycolmap camera; IdnError for distorted models."""
    name = camera.model.name
    params = np.asarray(camera.params, dtype=np.float64)
    if name == "PINHOLE":
        fx, fy, cx, cy = params
    elif name == "SIMPLE_PINHOLE":
        fx, cx, cy = params
        fy = fx
    else:
        idx = list(camera.extra_params_idxs())
        extra = params[idx] if idx else np.zeros(0)
        # fisheye models are not pinhole even with zero distortion parameters
        perspective = bool(camera.is_perspective()) and "FISHEYE" not in name
        if not perspective or np.any(extra != 0):
            raise IdnError(
                f"camera {camera.camera_id} has model {name} with distortion; the solver needs "
                f"PINHOLE cameras: {UNDISTORT_HINT}",
                model_dir,
            )
        return np.asarray(camera.calibration_matrix(), dtype=np.float64)
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def read_image(path: str | Path) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB; IdnError if missing or unreadable."""
    path = Path(path)
    if not path.is_file():
        raise IdnError("image not found", path)
    # pixels as stored: COLMAP ignores EXIF orientation, so must we for K and poses to fit
    img = cv2.imread(str(path), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if img is None:
        raise IdnError("cannot read image (corrupt or unsupported format)", path)
    return np.ascontiguousarray(img[..., ::-1])


def pose_matrix(image) -> np.ndarray:
    """``(4, 4)`` world-to-camera pose of a pycolmap image (``cam_from_world()`` in pycolmap 4)."""
    cfw = image.cam_from_world()
    T = np.eye(4)
    T[:3, :4] = np.asarray(cfw.matrix(), dtype=np.float64)
    return T


def sparse_confidence(track_len: np.ndarray, error: np.ndarray) -> np.ndarray:
    """Confidence of SfM points in [0, 1] from track length and reprojection error (px).

    ``c = (1 - exp(-(track_len - 1) / 2)) * exp(-(error / 2)^2)``; non-finite errors count as 0 px
    (pycolmap reports -1 for "unknown", which is treated as 0 as well).
    """
    t = np.asarray(track_len, dtype=np.float64)
    e = np.asarray(error, dtype=np.float64)
    e = np.where(np.isfinite(e) & (e > 0), e, 0.0)
    c = (1.0 - np.exp(-np.maximum(t - 1.0, 0.0) / TRACK_SCALE)) * np.exp(-((e / ERROR_SCALE_PX) ** 2))
    return np.clip(c, 0.0, 1.0).astype(np.float32)


def sparse_depth(view: View, scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Depth and confidence from the SfM points the view observes.

    Each point in ``view.point_ids`` is moved into the camera, projected with ``view.K`` and
    splatted at the nearest pixel centre; where several points land on one pixel the nearest one
    (smallest z) is kept. Points behind the camera or outside the image are dropped.

    Args:
        view: needs ``K``, ``cam_from_world``, ``point_ids`` and the image size.
        scene: needs ``points`` ``(N, 3)``, ``point_track_lengths`` and ``point_errors`` ``(N,)``.
    Returns:
        ``depth (H, W)`` float32 (camera z, 0 = none) and ``confidence (H, W)`` float32 in [0, 1]
        (see :func:`sparse_confidence`; 0 where there is no point).
    """
    h, w = view.height, view.width
    depth = np.zeros((h, w), np.float32)
    conf = np.zeros((h, w), np.float32)
    if view.point_ids is None or scene.points is None or len(view.point_ids) == 0:
        return depth, conf
    ids = np.asarray(view.point_ids, dtype=np.int64)
    X = np.asarray(scene.points, dtype=np.float64)[ids]
    uv, z = project_world(X, view.K, view.cam_from_world)
    front = z > 1e-9
    uv = uv[front]
    u = np.rint(uv[:, 0])
    v = np.rint(uv[:, 1])
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    sel = ids[front][inside]
    zs = z[front][inside]
    pix = v[inside].astype(np.int64) * w + u[inside].astype(np.int64)
    if pix.size == 0:
        return depth, conf
    # sort by pixel, then by depth: the first entry of each pixel run is its nearest point
    order = np.lexsort((zs, pix))
    pix_s = pix[order]
    first = np.ones(pix_s.size, bool)
    first[1:] = pix_s[1:] != pix_s[:-1]
    keep = order[first]
    tl = scene.point_track_lengths if scene.point_track_lengths is not None else np.full(len(scene.points), 2)
    er = scene.point_errors if scene.point_errors is not None else np.zeros(len(scene.points))
    depth.ravel()[pix[keep]] = zs[keep]
    conf.ravel()[pix[keep]] = sparse_confidence(np.asarray(tl)[sel[keep]], np.asarray(er)[sel[keep]])
    return depth, conf


def _dense_paths(ws: Path, name: str, map_type: str) -> tuple[Path, Path]:
    return (
        ws / "stereo" / "depth_maps" / f"{name}.{map_type}.bin",
        ws / "stereo" / "normal_maps" / f"{name}.{map_type}.bin",
    )


#: dense depth beyond [near / PLAUSIBLE_FACTOR, far x PLAUSIBLE_FACTOR] of the view's own SfM points
#: (1st / 99th percentile of their depths) is not a measurement of this scene: 1e30 or 1e-30 written
#: by a broken stereo run, or random data under a valid header. Such pixels are dropped (counted).
PLAUSIBLE_FACTOR = 10.0
#: a dense map keeping fewer usable pixels than this share cannot be refined
MIN_USABLE_SHARE = 1e-3
#: ... nor one where more than this share of its positive depths is implausible (it is not depth)
MAX_IMPLAUSIBLE_SHARE = 0.5


def plausible_range(view: View, scene: Scene) -> tuple[float, float] | None:
    """``(low, high)`` depth a dense map of ``view`` may hold, from the SfM points it sees.

    The view's own points where it has at least 10, else every model point in front of it and
    inside its image; None where fewer than 10 such points exist (then nothing is judged).
    """
    if scene.points is None or len(scene.points) == 0:
        return None
    ids = np.asarray(view.point_ids if view.point_ids is not None else [], np.int64)
    pts = scene.points[ids] if len(ids) >= 10 else scene.points
    uv, z = project_world(pts, view.K, view.cam_from_world)
    with np.errstate(invalid="ignore"):
        ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < view.width) & (uv[:, 1] >= 0) & (uv[:, 1] < view.height)
    if ok.sum() < 10:
        return None
    lo, hi = np.percentile(z[ok], [1, 99])
    return float(lo) / PLAUSIBLE_FACTOR, float(hi) * PLAUSIBLE_FACTOR


def _dense_depth(view: View, scene: Scene, path: Path) -> tuple[np.ndarray, str | None, int]:
    """A dense depth map checked for this view: ``(depth, problem or None, implausible pixels)``."""
    raw = colmap_dense.read_array(path)
    if raw.ndim != 2:
        raise IdnError(f"depth map has {raw.shape[2]} channels, expected 1", path)
    depth = clean(raw, "depth")
    check_shape(depth, view.image.shape[:2], path, "depth map")
    positive = depth > 0
    n_pos = int(positive.sum())
    rng = plausible_range(view, scene)
    n_bad = 0
    if rng is not None and n_pos:
        bad = positive & ((depth < rng[0]) | (depth > rng[1]))
        n_bad = int(bad.sum())
        depth[bad] = 0.0
        if n_bad > MAX_IMPLAUSIBLE_SHARE * n_pos:
            return (
                depth,
                (
                    f"{100 * n_bad / n_pos:.0f} % of its depths lie outside the scene's range "
                    f"[{rng[0]:.3g}, {rng[1]:.3g}] (from its SfM points): not a depth map of this view"
                ),
                n_bad,
            )
    usable = float((depth > 0).mean())
    if usable < MIN_USABLE_SHARE:
        return depth, f"has almost no valid depth ({100 * usable:.2f} % of pixels)", n_bad
    return depth, None, n_bad


def _model_views(ws: Path, images: Sequence[str] | None, *, require_points: bool = True) -> tuple[Scene, Path]:
    """Views (image, K, pose, point_ids) and points of the model in ``ws``; maps not read."""
    model_dir = find_model(ws)
    rec = load_reconstruction(model_dir)
    reg = [im for im in rec.images.values() if im.has_pose]
    if not reg:
        raise IdnError("COLMAP model has no registered images", model_dir)
    if require_points and rec.num_points3D() == 0:
        raise IdnError("COLMAP model has no 3D points", model_dir)
    by_name = {safe_name(im.name, model_dir): im for im in reg}
    if images is not None:
        unknown = [n for n in images if n not in by_name]
        if unknown:
            raise IdnError(f"images not in the COLMAP model: {', '.join(map(str, unknown))}", model_dir)
        names = sorted(set(images))
    else:
        names = sorted(by_name)

    # points: COLMAP ids -> 0..N-1 (ascending id, so the order is reproducible)
    pids = np.array(sorted(rec.points3D.keys()), dtype=np.int64)
    pts = rec.points3D
    points = np.array([pts[i].xyz for i in pids], dtype=np.float64).reshape(-1, 3)
    errors = np.array([pts[i].error for i in pids], dtype=np.float64)
    # Scene.point_track_lengths counts images; a COLMAP track can hold two keypoints of one image
    tracks = np.array([len({e.image_id for e in pts[i].track.elements}) for i in pids], dtype=np.int64)

    image_dir = ws / "images"
    if not image_dir.is_dir():
        raise IdnError("images/ folder not found beside the sparse model", image_dir)
    Ks: dict[int, np.ndarray] = {}
    scene = Scene(
        views=[],
        points=points,
        point_errors=errors,
        point_track_lengths=tracks,
        root=ws,
        meta={"source": "colmap", "model": str(model_dir)},
    )
    for name in names:
        im = by_name[name]
        cam = rec.cameras[im.camera_id]
        if im.camera_id not in Ks:
            Ks[im.camera_id] = camera_K(cam, model_dir)
        path = image_dir / name
        img = read_image(path)
        check_shape(img, (cam.height, cam.width), path, "image", f"its camera (id {im.camera_id}) in the model")
        obs = np.array([p.point3D_id for p in im.points2D if p.has_point3D()], dtype=np.int64)
        point_ids = np.unique(np.searchsorted(pids, obs)) if obs.size else np.zeros(0, np.int64)
        scene.views.append(
            View(
                name=name,
                image=img,
                K=Ks[im.camera_id].copy(),
                cam_from_world=pose_matrix(im),
                point_ids=point_ids,
                image_path=path,
                meta={},
            )
        )
    return scene, model_dir


def read_normal_map(path: Path, K: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """A COLMAP normal map, checked against the image size, cleaned and turned to face the camera."""
    n = colmap_dense.read_array(path)
    if n.ndim != 3 or n.shape[2] != 3:
        raise IdnError(f"normal map must have 3 channels, has shape {n.shape}", path)
    check_shape(n, hw, path, "normal map")
    # flip normals that point away from the camera (the one rule: geometry.face_camera)
    nt = face_camera(map_tensor(clean(n, "normal"), dtype=torch.float64), matrix_tensor(K, dtype=torch.float64))
    return nt[0].permute(1, 2, 0).numpy().astype(np.float32)


def read_colmap(workspace: str | Path, input: str = "auto", images: Sequence[str] | None = None) -> Scene:
    """Read a COLMAP workspace (sparse model, optionally dense maps) into a Scene.

    Args:
        workspace: a dense workspace (``images/``, ``sparse/``, ``stereo/``) or a folder with
            ``images/`` and a sparse model (see the module docstring for where it is looked for).
        input: ``"dense"`` (COLMAP depth/normal maps, geometric preferred, else photometric),
            ``"sparse"`` (depth + confidence projected from the SfM points, :func:`sparse_depth`)
            or ``"auto"``: per view, its dense map where it has a usable one, else its SfM points
            (``View.meta["fallback"]`` and ``Scene.meta["fallback"]`` say why).
        images: image names to keep (default: all registered images).
    Returns:
        Scene with views sorted by name: ``image`` uint8 RGB, ``K``, ``cam_from_world``,
        ``point_ids`` (indices into ``Scene.points``, 0..N-1 in ascending COLMAP point id) and
        ``depth``/``normal`` (dense; NaN/inf/negative depth set to 0 = missing) or
        ``depth``/``confidence`` (sparse). ``Scene.points`` ``(N, 3)``, ``point_track_lengths``,
        ``point_errors`` (px) are filled; each ``View.meta`` carries ``"input"`` (``dense`` or
        ``sparse``) and, for dense, ``"map_type"``; ``Scene.meta["input"]`` is ``dense``, ``sparse``
        or ``mixed``. Dense depth outside the view's plausible range (:func:`plausible_range`) is
        dropped and counted in ``Scene.meta["implausible"]``. A missing normal map leaves ``normal`` None.
    Raises:
        IdnError: missing folder/model/image/map, corrupt model or map, a model with no images
            or no points, distorted cameras, unknown image names, maps whose size differs from
            the image; with ``input="dense"`` also a missing, corrupt or unusable dense map.
    """
    if input not in ("auto", "dense", "sparse"):
        raise ValueError(f"input must be 'auto', 'dense' or 'sparse', got {input!r}")
    ws = Path(workspace)
    scene, _ = _model_views(ws, images)
    fallback: dict[str, str] = {}
    implausible: dict[str, int] = {}
    for view in scene.views:
        reason = None
        if input != "sparse":
            # geometric (filtered by COLMAP) where it exists, else photometric
            found = next((t for t in ("geometric", "photometric") if _dense_paths(ws, view.name, t)[0].is_file()), None)
            if found is None:
                if input == "dense":
                    raise IdnError(
                        f"no dense depth map (geometric or photometric) for image {view.name!r}",
                        ws / "stereo" / "depth_maps",
                    )
                reason = "no dense depth map"
            else:
                dpath, npath = _dense_paths(ws, view.name, found)
                try:
                    depth, problem, n_bad = _dense_depth(view, scene, dpath)
                except IdnError as exc:
                    if input == "dense":
                        raise
                    depth, problem, n_bad = None, str(exc), 0
                if problem is not None and input == "dense":
                    raise IdnError(problem, dpath)
                if problem is not None:
                    reason = problem if depth is None else f"{dpath.name} {problem}"
                else:
                    view.depth = depth
                    if n_bad:
                        implausible[view.name] = n_bad
                    if npath.is_file():
                        view.normal = read_normal_map(npath, view.K, view.image.shape[:2])
                    view.meta.update(input="dense", map_type=found)
        if input == "sparse" or reason is not None:
            view.depth, view.confidence = sparse_depth(view, scene)
            view.meta["input"] = "sparse"
            if reason is not None:
                view.meta["fallback"] = reason
                fallback[view.name] = reason
    kinds = {v.meta["input"] for v in scene.views}
    scene.meta["input"] = kinds.pop() if len(kinds) == 1 else "mixed"
    types = sorted({v.meta["map_type"] for v in scene.views if "map_type" in v.meta})
    if types:
        scene.meta["map_type"] = types[0] if len(types) == 1 else "mixed"
    scene.meta["fallback"] = fallback
    scene.meta["implausible"] = implausible
    return scene


def undistort_workspace(
    src: str | Path, dst: str | Path, *, image_dir: str | Path | None = None, max_image_size: int = -1
) -> Path:
    """Undistort a COLMAP model and its images into a dense-workspace folder with PINHOLE cameras.

    Calls ``pycolmap.undistort_images`` (COLMAP's ``image_undistorter``); ``dst`` then has
    ``images/``, ``sparse/`` and ``stereo/`` (with ``patch-match.cfg`` / ``fusion.cfg``) and is a
    valid input for :func:`read_colmap`. The source is not modified.

    Args:
        src: workspace or model folder (model looked for as in :func:`find_model`).
        dst: output folder (created; must differ from ``src``).
        image_dir: the distorted images (default ``src/images``).
        max_image_size: optional downscaling of the undistorted images (-1: keep the size).
    Returns:
        ``dst``.
    """
    pycolmap = _import_pycolmap()
    src, dst = Path(src), Path(dst)
    model_dir = find_model(src)
    load_reconstruction(model_dir)  # fail early, with our message, on a corrupt model
    images = Path(image_dir) if image_dir is not None else src / "images"
    if not images.is_dir():
        raise IdnError("image folder not found", images)
    if dst.resolve() == src.resolve():
        raise IdnError("the undistorted workspace must be a different folder from the input", dst)
    dst.mkdir(parents=True, exist_ok=True)
    opts = pycolmap.UndistortCameraOptions()
    opts.max_image_size = int(max_image_size)
    try:
        pycolmap.undistort_images(str(dst), str(model_dir), str(images), output_type="COLMAP", undistort_options=opts)
    except Exception as e:
        raise IdnError(f"undistortion failed: {e}", src) from None
    return dst
