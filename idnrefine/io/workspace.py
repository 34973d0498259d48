"""The output workspace: a valid COLMAP dense workspace plus our extras (``docs/formats.md``).

::

    ROOT/
      images/NAME                          the (pinhole) images, written once
      sparse/{cameras,images,points3D,rigs,frames}.bin   PINHOLE model built from the Scene
      stereo/patch-match.cfg, fusion.cfg   the image list, as COLMAP's image_undistorter writes it
      stereo/depth_maps/NAME.geometric.bin   refined depth (camera z), COLMAP array
      stereo/normal_maps/NAME.geometric.bin  refined normals (camera frame, facing the camera)
      stereo/confidence_maps/NAME.bin        confidence in [0, 1]
      stereo/{depth,normal,confidence}_maps/NAME.photometric.bin   ``idnrefine mvs``: the predictor's
                                           raw maps before refinement (COLMAP's photometric maps)
      maps/NAME.{depth,normal,confidence}.{png,exr,npy,pfm}   optional copies (``formats=``)
      maps/format.json                     the PNG depth scale
      previews/NAME.png                    strip: image | input depth | depth | normal | confidence
      previews/NAME.{depth,normal,confidence}.png
      mvs/initial/NAME.npz                 ``idnrefine mvs``: the predictor's maps (resume cache)
      mvs/geometric/NAME.npz               ... its geometric pass (``MvsOptions.geometric``)
      summary.json                         docs/formats.md: one schema for ``colmap`` and ``mvs``

:class:`WorkspaceLayout` names every one of these paths and reads back what the workspace itself
wrote (the format note, the summary, cached predictions); :class:`OutputWorkspace` writes them.

``pycolmap.stereo_fusion(out, ROOT, input_type="geometric")`` runs on it unchanged (on the refined
maps; ``input_type="photometric"`` fuses an ``mvs`` run's raw predictions). COLMAP's
fusion picks the neighbours of each image from the sparse points they share, so ``sparse/``
carries the Scene's points with their tracks (observations are the projections of the points);
a Scene without points (posed folders) gets points made from the views' input ``depth``
(:func:`points_from_depth`); if it has none either, call
:meth:`OutputWorkspace.add_points_from_maps` once the refined maps are written.

Every file is written atomically (temporary name, then rename), so a view whose files all exist
is complete: :meth:`OutputWorkspace.is_done` is the resume test, and the preview strip, written
last, marks a finished view.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np

from idnrefine.errors import IdnError
from idnrefine.geometry import camera_to_world, project_world, unproject_pixels
from idnrefine.io import colmap_dense
from idnrefine.io.atomic import write_bytes_atomic, write_text_atomic
from idnrefine.io.colmap import _model_views, read_normal_map
from idnrefine.io.maps import check_shape, clean, save_map
from idnrefine.io.names import inside
from idnrefine.io.preview import (
    STRIP_MAX_WIDTH,
    colorize_confidence,
    colorize_depth,
    colorize_normal,
    preview_strip,
    save_png,
    strip_range,
)
from idnrefine.options import MAP_FORMATS
from idnrefine.records import Scene

#: what produced the workspace: input identity, shaping options, per-view input fingerprints
MANIFEST = "manifest.json"
#: held (flock) while a run writes the workspace
LOCK = ".idnrefine.lock"
_KIND_SUFFIX = {"png": ".png", "exr": ".exr", "npy": ".npy", "pfm": ".pfm"}
#: cached ``mvs`` predictions of every planned view: the predictor's own, and its geometric pass
PREDICTION_KINDS = ("initial", "geometric")


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


def points_from_depth(
    scene: Scene, max_per_view: int = 1000, rel_tol: float = 0.05
) -> tuple[np.ndarray | None, list[np.ndarray | None]]:
    """Sparse world points made from the views' ``depth`` (never ``gt_depth``: ground truth must
    not leak into an output).

    Each view contributes about ``max_per_view`` pixels on a regular grid, unprojected to the
    world. A point is observed by every view it projects into, in front of the camera and, where
    that view has depth, within ``rel_tol`` (relative) of the depth there (a cheap occlusion test).

    Returns:
        ``points (N, 3)`` (None when no view has depth) and per view the ``(M,)`` indices of the
        points it observes.
    """
    chunks = []
    for v in scene.views:
        d = v.depth
        if d is None:
            continue
        h, w = d.shape
        step = max(1, int(np.ceil(np.sqrt(h * w / max(max_per_view, 1)))))
        vv, uu = np.mgrid[step // 2 : h : step, step // 2 : w : step]
        z = np.asarray(d, np.float64)[vv, uu]
        ok = np.isfinite(z) & (z > 0)
        Pc = unproject_pixels(uu[ok], vv[ok], z[ok], v.K)
        chunks.append(camera_to_world(Pc, v.cam_from_world))
    if not chunks:
        return None, [None] * len(scene.views)
    pts = np.concatenate(chunks)
    ids: list[np.ndarray | None] = []
    for v in scene.views:
        uv, z = project_world(pts, v.K, v.cam_from_world)
        front = z > 1e-9
        u, r = np.rint(uv[:, 0]), np.rint(uv[:, 1])
        with np.errstate(invalid="ignore"):  # NaN behind the camera
            ok = front & (u >= 0) & (u < v.width) & (r >= 0) & (r < v.height)
        d = v.depth
        if d is not None:
            sel = np.flatnonzero(ok)
            dz = np.asarray(d, np.float64)[r[sel].astype(int), u[sel].astype(int)]
            good = np.isfinite(dz) & (dz > 0) & (np.abs(dz - z[sel]) <= rel_tol * z[sel])
            ok[sel[~good]] = False
        ids.append(np.flatnonzero(ok))
    return pts, ids


#: the map types of an output workspace: ``geometric`` (refined), ``photometric`` (``mvs``'s raw maps)
MAP_TYPES = ("geometric", "photometric")


def _map_type(map_type: str) -> str:
    if map_type not in MAP_TYPES:
        raise ValueError(f"map_type must be one of {MAP_TYPES}, got {map_type!r}")
    return map_type


def _view_maps(depth: np.ndarray, normal: np.ndarray, confidence: np.ndarray) -> tuple[np.ndarray, ...]:
    """One view's depth, normal and confidence cleaned (``io.maps.clean``), their shapes checked."""
    d, n, c = clean(depth, "depth"), clean(normal, "normal"), clean(confidence, "confidence")
    if d.ndim != 2 or n.shape != d.shape + (3,) or c.shape != d.shape:
        raise ValueError(f"maps must be (H,W), (H,W,3), (H,W); got {d.shape}, {n.shape}, {c.shape}")
    return d, n, c


class WorkspaceLayout:
    """The paths of an output workspace (module docstring) and what it reads back of its own.

    Creates nothing: readers (``read_output_workspace``, resume) use it on existing folders.
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    # --------------------------------------------------------------------------- paths
    # every path named after a view goes through _at: a view name can never leave the workspace
    def _at(self, *parts: str) -> Path:
        return inside(self.root, self.root.joinpath(*parts))

    def image_path(self, name: str) -> Path:
        return self._at("images", name)

    # COLMAP's names: "geometric" maps are the refined ones, "photometric" the predictor's raw ones
    def depth_path(self, name: str, map_type: str = "geometric") -> Path:
        return self._at("stereo", "depth_maps", f"{name}.{_map_type(map_type)}.bin")

    def normal_path(self, name: str, map_type: str = "geometric") -> Path:
        return self._at("stereo", "normal_maps", f"{name}.{_map_type(map_type)}.bin")

    def confidence_path(self, name: str, map_type: str = "geometric") -> Path:
        suffix = "" if _map_type(map_type) == "geometric" else ".photometric"
        return self._at("stereo", "confidence_maps", f"{name}{suffix}.bin")

    def preview_path(self, name: str, what: str | None = None) -> Path:
        return self._at("previews", f"{name}.png" if what is None else f"{name}.{what}.png")

    def map_path(self, name: str, kind: str, fmt: str) -> Path:
        return self._at("maps", f"{name}.{kind}{_KIND_SUFFIX[fmt]}")

    def format_note_path(self) -> Path:
        return self.root / "maps" / "format.json"

    def summary_path(self) -> Path:
        return self.root / "summary.json"

    def manifest_path(self) -> Path:
        return self.root / MANIFEST

    def lock_path(self) -> Path:
        return self.root / LOCK

    def prediction_path(self, name: str, kind: str = "initial") -> Path:
        """``initial``: the predictor's maps; ``geometric``: the view's geometric pass of them."""
        if kind not in PREDICTION_KINDS:
            raise ValueError(f"prediction kind must be one of {PREDICTION_KINDS}, got {kind!r}")
        return self._at("mvs", kind, f"{name}.npz")

    # ----------------------------------------------------------------- reading back its own files
    def is_done(self, name: str) -> bool:
        """True when all maps of the view and its preview strip (written last) exist."""
        return all(
            p.is_file()
            for p in (
                self.depth_path(name),
                self.normal_path(name),
                self.confidence_path(name),
                self.preview_path(name),
            )
        )

    @staticmethod
    def _read_json(path: Path) -> dict | None:
        """A JSON object the workspace wrote, or None (absent, unreadable or not an object)."""
        try:
            d = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            return None
        return d if isinstance(d, dict) else None

    def read_depth_scale(self) -> float | None:
        """The PNG depth scale stated in ``maps/format.json``, or None (absent or unreadable)."""
        try:
            return float((self._read_json(self.format_note_path()) or {})["depth_scale"])
        except (KeyError, TypeError, ValueError):
            return None

    def read_manifest(self) -> dict | None:
        """``manifest.json`` (what produced this workspace: ``pipeline.check_output``), or None."""
        m = self._read_json(self.manifest_path())
        return m if m is not None and m.get("tool") == "idnrefine" else None

    def read_summary(self) -> dict | None:
        """``summary.json`` as a dict, or None (absent or unreadable)."""
        return self._read_json(self.summary_path())

    def load_prediction(self, name: str, kind: str = "initial") -> dict[str, np.ndarray] | None:
        """A cached ``mvs`` prediction (``depth``, ``normal``, ``confidence``, ...), or None."""
        p = self.prediction_path(name, kind)
        if not p.is_file():
            return None
        try:
            with np.load(p, allow_pickle=False) as z:
                return {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError):  # a corrupt cache is recomputed
            return None


class OutputWorkspace(WorkspaceLayout):
    """Writer of the output workspace (layout in the module docstring).

    Args:
        root: the workspace folder (created).
        overwrite: rewrite views that are already done (default: keep them, for resume).
        depth_scale: depth scale of the PNG copies in ``maps/`` (metres = value / depth_scale).
    """

    def __init__(self, root: str | Path, *, overwrite: bool = False, depth_scale: float = 1000.0) -> None:
        super().__init__(root)
        self.overwrite = bool(overwrite)
        self.depth_scale = float(depth_scale)
        if self.root.exists() and not self.root.is_dir():
            raise IdnError("output workspace exists and is not a folder", self.root)
        self.root.mkdir(parents=True, exist_ok=True)

    def save_prediction(self, name: str, arrays: dict[str, np.ndarray], kind: str = "initial") -> Path:
        """Cache an ``mvs`` prediction (compressed ``.npz``, atomically)."""
        from idnrefine.io.atomic import atomic_path

        path = self.prediction_path(name, kind)
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez_compressed(f, **arrays)  # type: ignore[arg-type]  # numpy's stub types **kwds as bool
        return path

    # --------------------------------------------------------------------------- scene
    def init_from_scene(self, scene: Scene) -> int:
        """Write ``images/`` (once per image), ``sparse/`` (PINHOLE) and the stereo config files.

        Images are copied byte for byte from ``View.image_path`` when that file has the same
        format and decodes to exactly ``View.image``, else encoded from ``View.image`` (PNG
        lossless, JPEG quality 95).

        Returns:
            the number of points in ``sparse/`` (0: neither SfM points nor input depth to make
            them from; :meth:`add_points_from_maps` once maps are written).
        """
        if not scene.views:
            raise IdnError("the scene has no views to write", self.root)
        for v in scene.views:
            dst = self.image_path(v.name)
            if dst.is_file() and not self.overwrite:
                continue
            self._write_image(dst, v)
        points = self._write_sparse(scene)
        names = [v.name for v in scene.views]
        write_text_atomic(self.root / "stereo" / "patch-match.cfg", "".join(f"{n}\n__auto__, 20\n" for n in names))
        write_text_atomic(self.root / "stereo" / "fusion.cfg", "".join(f"{n}\n" for n in names))
        for sub in ("depth_maps", "normal_maps", "confidence_maps"):
            (self.root / "stereo" / sub).mkdir(parents=True, exist_ok=True)
        return points

    @staticmethod
    def _write_image(dst: Path, v) -> None:
        src = v.image_path
        if src is not None and Path(src).is_file() and Path(src).suffix.lower() == dst.suffix.lower():
            im = cv2.imread(str(src), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
            if im is not None and np.array_equal(im[..., ::-1], v.image):  # same pixels: copy the bytes
                write_bytes_atomic(dst, Path(src).read_bytes())
                return
        ext = dst.suffix.lower() if dst.suffix.lower() in (".png", ".jpg", ".jpeg") else ".png"
        params = [cv2.IMWRITE_JPEG_QUALITY, 95] if ext in (".jpg", ".jpeg") else []
        ok, buf = cv2.imencode(ext, np.ascontiguousarray(np.asarray(v.image, np.uint8)[..., ::-1]), params)
        if not ok:
            raise IdnError("image encoding failed", dst)
        write_bytes_atomic(dst, buf.tobytes())

    def _write_sparse(self, scene: Scene) -> int:
        """Write ``sparse/`` (atomically, read back before it replaces the old one); its point count."""
        import pycolmap

        points, point_ids = scene.points, [v.point_ids for v in scene.views]
        errs = scene.point_errors
        if points is None or len(points) == 0:
            # COLMAP fusion needs shared points to find neighbours: make some from the depth
            points, point_ids = points_from_depth(scene)
            errs = None
        rec = pycolmap.Reconstruction()
        cam_ids: dict[tuple, int] = {}
        obs: list[np.ndarray] = []  # rows (image_id, point2D_idx, point index)
        for iid, (v, vids) in enumerate(zip(scene.views, point_ids), start=1):
            K = np.asarray(v.K, dtype=np.float64)
            key = (v.width, v.height, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
            if key not in cam_ids:
                cid = len(cam_ids) + 1
                cam_ids[key] = cid
                cam = pycolmap.Camera(
                    camera_id=cid,
                    model="PINHOLE",
                    width=v.width,
                    height=v.height,
                    params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
                )
                rec.add_camera_with_trivial_rig(cam)
            kp = np.zeros((0, 2))
            ids = np.zeros(0, np.int64)
            if points is not None and vids is not None and len(vids):
                ids = np.asarray(vids, np.int64)
                uv, z = project_world(points[ids], K, v.cam_from_world)
                front = z > 1e-9
                ids = ids[front]
                kp = uv[front] + 0.5  # COLMAP keypoints put pixel centres at +0.5
                inside = (kp[:, 0] >= 0) & (kp[:, 0] <= v.width) & (kp[:, 1] >= 0) & (kp[:, 1] <= v.height)
                ids, kp = ids[inside], kp[inside]
            im = pycolmap.Image(name=v.name, keypoints=kp, camera_id=cam_ids[key], image_id=iid)
            pose = pycolmap.Rigid3d(np.asarray(v.cam_from_world, np.float64)[:3, :4])
            rec.add_image_with_trivial_frame(im, pose)
            obs.append(np.stack([np.full(len(ids), iid), np.arange(len(ids)), ids], 1).astype(np.int64))
        arr = np.concatenate(obs) if obs else np.zeros((0, 3), np.int64)
        if len(arr):
            order = np.argsort(arr[:, 2], kind="stable")
            arr = arr[order]
            starts = np.flatnonzero(np.r_[True, arr[1:, 2] != arr[:-1, 2]])
            ends = np.r_[starts[1:], len(arr)]
            for s, e in zip(starts, ends):
                p = int(arr[s, 2])
                track = pycolmap.Track()
                for iid, k, _ in arr[s:e]:
                    track.add_element(int(iid), int(k))
                assert points is not None  # observations exist only where points do
                pid = rec.add_point3D(np.asarray(points[p], np.float64), track)
                if errs is not None and np.isfinite(errs[p]):
                    rec.points3D[pid].error = float(errs[p])
        # write into a temporary folder beside sparse/, then rename file by file
        sparse = self.root / "sparse"
        sparse.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=".sparse.", dir=self.root))
        try:
            rec.write(str(tmp))
            # pycolmap truncates files silently on a full disk: read the model back before it
            # replaces the old one
            try:
                back = pycolmap.Reconstruction(str(tmp))
                same = back.num_images() == rec.num_images() and back.num_points3D() == rec.num_points3D()
            except Exception:
                same = False
            if not same:
                import errno

                raise OSError(errno.ENOSPC, "the sparse model could not be written in full (disk full?)", str(sparse))
            for f in tmp.iterdir():
                os.replace(f, sparse / f.name)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        return int(rec.num_points3D())

    def add_points_from_maps(self) -> int:
        """Rebuild ``sparse/`` with points made from the refined depth maps written so far.

        For Scenes without SfM points (posed folders): COLMAP's fusion needs shared sparse points
        to choose neighbours. Views without a refined map yet are kept, without points.

        Returns:
            The number of points written.
        """
        done = read_output_workspace(self.root)
        everything = _model_views(self.root, None, require_points=False)[0]
        by_name = {v.name: v for v in done.views}
        views = [by_name.get(v.name, v) for v in everything.views]
        for v in views:
            if v.name not in by_name:
                v.depth = None
        return self._write_sparse(Scene(views=views, root=self.root))

    # --------------------------------------------------------------------------- views
    def write_raw(self, name: str, depth: np.ndarray, normal: np.ndarray, confidence: np.ndarray) -> dict:
        """Write an ``mvs`` prediction's raw maps as COLMAP photometric maps (before ``write_view``,
        whose preview marks the view done), so COLMAP's ``stereo_fusion --input_type photometric``
        and ``idnrefine fuse --maps raw`` run on the unrefined depth too.

        Args:
            name: the view name; depth ``(H, W)``, normal ``(H, W, 3)``, confidence ``(H, W)`` at the
                image's size (conventions of :meth:`write_view`).
        Returns:
            ``{"depth", "normal", "confidence": Path}``.
        """
        d, n, c = _view_maps(depth, normal, confidence)
        paths = {
            "depth": self.depth_path(name, "photometric"),
            "normal": self.normal_path(name, "photometric"),
            "confidence": self.confidence_path(name, "photometric"),
        }
        for key, arr in (("depth", d), ("normal", n), ("confidence", c)):
            colmap_dense.write_array(paths[key], arr)
        return paths

    def write_view(
        self,
        name: str,
        depth: np.ndarray,
        normal: np.ndarray,
        confidence: np.ndarray,
        *,
        formats: Sequence[str] = ("png",),
        input_depth: np.ndarray | None = None,
        image: np.ndarray | None = None,
    ) -> dict:
        """Write one view's refined maps, extras and previews, each file atomically.

        Args:
            name: the view name (an image name in ``images/``).
            depth: ``(H, W)`` float32 camera z (0 = missing; NaN/negative are written as 0).
            normal: ``(H, W, 3)`` unit normals, camera frame, facing the camera.
            confidence: ``(H, W)`` in [0, 1].
            formats: extra copies in ``maps/``: any of ``"png"``, ``"exr"``, ``"npy"``, ``"pfm"``.
            input_depth: the input depth for the preview strip (same colour range as ``depth``).
            image: ``(H, W, 3)`` uint8 RGB for the strip (default: read ``images/NAME`` if any).
        Returns:
            ``{"depth", "normal", "confidence", "preview", "preview_depth", "preview_normal",
            "preview_confidence", "<kind>_<fmt>"...: Path}``. When the view is done and
            ``overwrite`` is False nothing is written and the existing core paths are returned.
        """
        paths = {
            "depth": self.depth_path(name),
            "normal": self.normal_path(name),
            "confidence": self.confidence_path(name),
            "preview": self.preview_path(name),
        }
        if not self.overwrite and self.is_done(name):
            return paths
        bad = [f for f in formats if f not in MAP_FORMATS]
        if bad:
            raise ValueError(f"unknown map formats {bad}; use {MAP_FORMATS}")
        d, n, c = _view_maps(depth, normal, confidence)
        if image is None:
            ipath = self.image_path(name)
            im = cv2.imread(str(ipath), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION) if ipath.is_file() else None
            image = None if im is None or im.shape[:2] != d.shape else im[..., ::-1]
        # extras first, the COLMAP maps next, the preview strip last: it marks the view done
        if formats:
            self._write_format_note()
        for fmt in formats:
            for kind, arr in (("depth", d), ("normal", n), ("confidence", c)):
                p = self.map_path(name, kind, fmt)
                save_map(p, arr, kind=kind, depth_scale=self.depth_scale, png_far_missing=True)
                paths[f"{kind}_{fmt}"] = p
        rng = strip_range(d, input_depth)
        coloured = (colorize_depth(d, *rng), colorize_normal(n), colorize_confidence(c))
        # the confidence preview as one grey channel: the same picture, a third of the bytes to
        # encode (640x480: 8.7 -> 3 ms)
        singles = (coloured[0], coloured[1], coloured[2][..., 0])
        for what, rgb in zip(("depth", "normal", "confidence"), singles):
            paths[f"preview_{what}"] = save_png(self.preview_path(name, what), rgb)
        colmap_dense.write_array(paths["depth"], d)
        colmap_dense.write_array(paths["normal"], n)
        colmap_dense.write_array(paths["confidence"], c)
        save_png(
            paths["preview"],
            preview_strip(image, input_depth, d, n, c, max_width=STRIP_MAX_WIDTH, coloured=coloured, rng=rng),
        )
        return paths

    def _write_format_note(self) -> None:
        note = self.format_note_path()
        text = json.dumps(
            {
                "depth_scale": self.depth_scale,
                "depth_png": "metres = value / depth_scale, 0 = missing (also where the depth exceeds "
                "65535 / depth_scale: the .bin map keeps it)",
                "confidence_png": "value / 65535",
                "normal_png": "n = value / 65535 * 2 - 1",
            },
            indent=1,
        )
        if not note.is_file() or note.read_text() != text:
            write_text_atomic(note, text)

    def write_summary(self, summary: dict) -> Path:
        """Write ``summary.json`` atomically (numpy scalars/arrays and Paths are converted)."""
        return write_text_atomic(
            self.summary_path(), json.dumps(summary, indent=1, default=_json_default, sort_keys=True)
        )

    def write_manifest(self, manifest: dict) -> Path:
        """Write ``manifest.json`` atomically."""
        return write_text_atomic(
            self.manifest_path(), json.dumps(manifest, indent=1, default=_json_default, sort_keys=True)
        )

    @contextmanager
    def lock(self) -> Iterator[None]:
        """Hold the workspace's run lock: a second concurrent run into it is refused.

        ``flock`` on ``.idnrefine.lock``: the kernel drops it when the process dies, so a killed run
        leaves no stale lock behind.
        """
        import fcntl

        path = self.lock_path()
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise IdnError(
                    "another idnrefine run is writing this output workspace; wait for it to finish or use another -o",
                    self.root,
                ) from None
            yield
        finally:
            os.close(fd)


def read_output_workspace(root: str | Path, images: Sequence[str] | None = None, map_type: str = "geometric") -> Scene:
    """Read an output workspace back: views with refined ``depth``, ``normal``, ``confidence``.

    Args:
        root: a folder written by :class:`OutputWorkspace`.
        images: names to read (default: every image in the model that has a depth map).
        map_type: ``geometric`` (the refined maps) or ``photometric`` (an ``mvs`` run's raw
            predictions, :meth:`OutputWorkspace.write_raw`).
    Returns:
        Scene (views sorted by name with image, K, pose, point_ids, maps); ``meta["input"]`` is
        ``"output"``. A view without a confidence map gets ``confidence`` None.
    Raises:
        IdnError: missing/corrupt files, unknown names, maps of the wrong size.
    """
    root = Path(root)
    ws = WorkspaceLayout(root)  # paths only; never creates folders
    if images is None:
        from idnrefine.io.colmap import find_model, load_reconstruction

        rec = load_reconstruction(find_model(root))
        images = sorted(im.name for im in rec.images.values() if ws.depth_path(im.name, map_type).is_file())
        if not images:
            what = "refined" if map_type == "geometric" else f"{map_type} (raw mvs)"
            raise IdnError(f"no {what} depth maps in stereo/depth_maps", root / "stereo" / "depth_maps")
    scene, _ = _model_views(root, images, require_points=False)
    scene.meta.update({"input": "output", "map_type": map_type})
    for v in scene.views:
        hw = v.image.shape[:2]
        dp = ws.depth_path(v.name, map_type)
        if not dp.is_file():
            raise IdnError(f"no {map_type} depth map for image {v.name!r}", dp)
        v.depth = clean(colmap_dense.read_array(dp), "depth")
        check_shape(v.depth, hw, dp, "depth map")
        v.normal = read_normal_map(ws.normal_path(v.name, map_type), v.K, hw)
        cp = ws.confidence_path(v.name, map_type)
        if cp.is_file():
            v.confidence = clean(colmap_dense.read_array(cp), "confidence")
            check_shape(v.confidence, hw, cp, "confidence map")
        v.meta.update({"input": "output", "map_type": map_type})
    return scene


def file_fingerprint(*paths: str | Path | None) -> str:
    """SHA-1 over the bytes of the given files (missing or None ones count as absent)."""
    h = hashlib.sha1()
    for p in paths:
        if p is None:
            h.update(b"\x00none")
            continue
        p = Path(p)
        h.update(p.name.encode())
        if not p.is_file():
            h.update(b"\x00missing")
            continue
        with open(p, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()


def is_workspace_like(root: str | Path) -> bool:
    """True for a folder that is absent, empty or written by idnrefine (it has our manifest)."""
    root = Path(root)
    if not root.exists():
        return True
    if not root.is_dir():
        return False
    entries = [p for p in root.iterdir() if p.name != LOCK]
    return not entries or (root / MANIFEST).is_file()
