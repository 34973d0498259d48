"""Real inputs with dense ground truth, peers side by side (issue 14): hololens-000 against its sensor depth.

Builds, from ``../shared/data/hololens-000`` into a cache folder (never into the repo), the inputs a user
would bring, each as a real COLMAP dense workspace (``images/`` linked to the data, ``sparse/`` PINHOLE
model with the known poses, ``stereo/{depth,normal}_maps/*.bin``, ``patch-match.cfg``, ``fusion.cfg``):

- (a) ``stereo``: OpenCV StereoSGBM on pairs rectified with the given relative poses, left-right check and
  speckle filter on, written as ``.geometric.bin`` with plane-fit normals;
- (b) ``sparse``: pycolmap SIFT, sequential matching, triangulated with the known poses held fixed; no maps;
- (c) ``mvs``: ``idnrefine mvs`` on the sparse workspace (its own prediction, PatchMatch by default, then its solver);
- (d) ``speckled``: SGBM without left-right check, speckle filter or uniqueness test, ``.photometric.bin``;
- (f) ``network``: case (c)'s command with the plane sweep and 3 matching views pinned (``NETWORK_STAND_IN``): its prediction
  (depth, confidence) of the references and their source
  views, every 4th pixel (1/4 resolution, as MVSNet writes ``depth_est``), written in the MVSNet layout by
  ``idnrefine.io.mvsnet`` (full-size cams and images, ``pair.txt``); run with ``idnrefine refine`` and scored
  at the image's resolution beside the field's probability + geometric filter (MVSNet_pytorch ``eval.py``).

Each case runs the real CLI (``idnrefine colmap WS -o OUT --device cpu``, defaults otherwise; case (c)
``idnrefine mvs``, case (f) ``idnrefine refine``), reads ``OUT`` back with ``read_output_workspace`` and scores
it with its peers on the same input maps and the same pixels: the input itself, nearest-valid fill, a
confidence-normalised guided filter, the Fast Bilateral Solver (``../shared/tools/fbs.py``) and the paper-style
single-scale solver.

    python benchmarks/realdata.py [--split check|tuning] [--cases a,b,c,d,f] [--views 12] [--cache DIR]
                                  [--json PATH] [--skip-mvs] [--rebuild] [--sfm-window 0]
                                  [--plan-from poses|points] [--matching-views N] [--no-geometric]

Split: ``tuning`` = the first three quarters of the sequence, ``check`` = the last quarter (the rule of
``benchmarks/mvs.py``); the SfM model, the stereo partners and idnrefine's source views all come from the
split's own frames. Prints one markdown table per case (means over the reference views) and build details;
``--json`` keeps every number (per view too). Preview strips per view go to ``CACHE/.../previews/``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.mvs import held_back, tuning  # noqa: E402
from idnrefine.evaluation.metrics import depth_metrics, gt_normals_from_depth, normal_metrics  # noqa: E402
from idnrefine.io import colmap_dense  # noqa: E402
from idnrefine.io.colmap import read_image  # noqa: E402
from idnrefine.io.maps import load_map  # noqa: E402
from idnrefine.io.preview import colorize_depth, strip_range  # noqa: E402
from idnrefine.mvs.depth_range import FAR_MARGIN, NEAR_MARGIN, RANGE_PERCENTILE  # noqa: E402
from idnrefine.options import PLAN_SOURCES  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "hololens-000"
TUM = ROOT.parent / "shared" / "data" / "tum-frame"
#: the TUM frame's freiburg3 intrinsics (its README), depth in metres = value / 5000
K_TUM, TUM_SCALE = np.array([[535.4, 0, 320.1], [0, 539.2, 247.6], [0, 0, 1]]), 5000.0
TOOLS = ROOT.parent / "shared" / "tools"
CACHE = ROOT / ".cache" / "realdata"
#: ground truth counts where the sensor measured a depth in this range (metres)
GT_RANGE = (0.1, 10.0)
#: reference views keep this many frames from the split's ends (stereo partners and sources both sides)
REF_MARGIN = 5
CASES = {
    "a": "stereo (SGBM, filtered)",
    "b": "sparse (SfM points)",
    "c": "idnrefine mvs",
    "d": "speckled (SGBM, unfiltered)",
    "e": "TUM frame, 30 % of its depth hidden in blobs (single view, no pose, no split; extra)",
    "f": "network-style (plane-sweep depth + confidence in the MVSNet layout, 1/4 resolution)",
}
FRACTIONS = np.arange(1, 11) / 10.0  # sparsification: the most confident 10 %, 20 %, ..., 100 %


# ================================================================================ metrics (pure)


def gt_mask(gt: np.ndarray) -> np.ndarray:
    """Pixels scored for every method: the sensor has a depth within :data:`GT_RANGE`."""
    return np.isfinite(gt) & (gt >= GT_RANGE[0]) & (gt <= GT_RANGE[1])


def valid(d: np.ndarray) -> np.ndarray:
    """A method's pixels with a prediction (NaN, inf and 0 count as holes)."""
    return np.isfinite(d) & (d > 0)


def _tie_mean(err: np.ndarray, conf: np.ndarray) -> np.ndarray:
    """Each error replaced by the mean error of the pixels sharing its confidence.

    A ranking says nothing inside a tie, so the curve is the expected one under random tie-breaking
    (a constant confidence gives a flat curve at the overall mean, not an arbitrary pixel order)."""
    _, inv = np.unique(conf, return_inverse=True)
    return (np.bincount(inv, weights=err) / np.bincount(inv))[inv]


def sparsification(err: np.ndarray, conf: np.ndarray | None = None) -> np.ndarray:
    """Mean error of the most confident x % of the pixels, x in :data:`FRACTIONS`.

    ``conf`` None: the oracle (pixels ranked by their true error, smallest first)."""
    err = np.asarray(err, np.float64).ravel()
    if err.size == 0:
        return np.full(len(FRACTIONS), math.nan)
    if conf is None:
        ranked = np.sort(err)
    else:
        conf = np.asarray(conf, np.float64).ravel()
        order = np.argsort(-conf, kind="stable")
        ranked = _tie_mean(err, conf)[order]
    csum = np.cumsum(ranked)
    k = np.maximum(1, np.round(FRACTIONS * err.size).astype(int))
    return csum[k - 1] / k


def ause(err: np.ndarray, conf: np.ndarray) -> float:
    """Area between the sparsification curve and the oracle's, the mean of their gap over :data:`FRACTIONS`."""
    return float(np.mean(sparsification(err, conf) - sparsification(err)))


def half_ratio(err: np.ndarray, conf: np.ndarray) -> float:
    """Mean error of the most confident half over that of the other half (<= 0.5: "at most half the error")."""
    err = np.asarray(err, np.float64).ravel()
    if err.size < 2:
        return math.nan
    curve_half = sparsification(err, conf)[4]  # the most confident 50 %
    k = max(1, round(0.5 * err.size))
    rest = (err.sum() - curve_half * k) / max(1, err.size - k)
    return float(curve_half / rest) if rest > 0 else math.nan


#: texture-less: the grey image's standard deviation over a 7x7 window below 2 (of 255)
FLAT_WINDOW, FLAT_STD = 7, 2.0


def textureless(image: np.ndarray, window: int = FLAT_WINDOW, std: float = FLAT_STD) -> np.ndarray:
    """Pixels without texture (walls, floors, ceilings): local grey-level std below ``std``."""
    g = cv2.cvtColor(np.asarray(image, np.uint8), cv2.COLOR_RGB2GRAY).astype(np.float64)
    mu = cv2.blur(g, (window, window))
    return np.sqrt(np.maximum(cv2.blur(g * g, (window, window)) - mu * mu, 0.0)) < std


def view_scores(pred: np.ndarray, gt: np.ndarray, input_valid: np.ndarray, K: np.ndarray,
                normal: np.ndarray | None = None, conf: np.ndarray | None = None,
                gt_normal: tuple[np.ndarray, np.ndarray] | None = None, flat: np.ndarray | None = None) -> dict:
    """Every number of one method on one view (NaN where it does not apply).

    Depth metrics on :func:`gt_mask` pixels; ``own``/``filled``: Abs Rel where the input had depth / had not;
    ``filled_flat``: on the filled pixels that are texture-less (``flat``, :func:`textureless`);
    normals against plane fits of the ground truth (``normal`` None: plane fits of ``pred``); confidence:
    sparsification curve, AUSE and half ratio of Abs Rel on the pixels the method predicts."""
    pred = np.where(valid(pred), pred, 0.0).astype(np.float32)
    m = gt_mask(gt)
    g = np.where(m, gt, 0.0)
    dm = depth_metrics(pred, g)
    out = {k: dm[k] for k in ("abs_rel", "delta1", "rmse", "completeness")}
    out["own_abs_rel"] = depth_metrics(np.where(input_valid, pred, 0), g)["abs_rel"]
    out["filled_abs_rel"] = depth_metrics(np.where(input_valid, 0, pred), g)["abs_rel"]
    out["filled_flat_abs_rel"] = math.nan
    if flat is not None and (m & flat & ~input_valid).sum() >= 10:
        out["filled_flat_abs_rel"] = depth_metrics(np.where(flat & ~input_valid, pred, 0), g)["abs_rel"]
    gn, gn_ok = gt_normal if gt_normal is not None else gt_normals_from_depth(g, K)
    if normal is None:
        normal, ok = gt_normals_from_depth(pred, K)
    else:
        ok = np.ones(pred.shape, bool)
    out["normal_median"] = normal_metrics(normal, gn, gn_ok & ok & m & (pred > 0))["normal_median"]
    e = m & (pred > 0)
    out["sparsification"] = out["oracle"] = [math.nan] * len(FRACTIONS)
    out["ause"] = out["half_ratio"] = math.nan
    if conf is not None and e.sum() >= 10:
        err = np.abs(pred[e] - gt[e]) / gt[e]
        c = np.nan_to_num(np.asarray(conf, np.float64)[e])
        out["sparsification"] = sparsification(err, c).tolist()
        out["oracle"] = sparsification(err).tolist()
        out["ause"] = ause(err, c)
        out["half_ratio"] = half_ratio(err, c)
    return out


def mean_scores(rows: list[dict]) -> dict:
    """Plain mean over views of every number (NaNs skipped); curves averaged point by point."""
    out: dict = {}
    for k in rows[0]:
        v = np.array([r.get(k, math.nan) for r in rows], dtype=np.float64)
        if v.ndim == 1:
            out[k] = float(np.nanmean(v)) if np.isfinite(v).any() else math.nan
        else:
            out[k] = [float(np.nanmean(c)) if np.isfinite(c).any() else math.nan for c in v.T]
    return out


# ================================================================================== peers (pure)


def nearest_fill(depth: np.ndarray) -> np.ndarray:
    """Every hole takes the depth of the nearest valid pixel (``cv2.distanceTransformWithLabels``)."""
    ok = valid(depth)
    if not ok.any():
        return np.zeros_like(depth, np.float32)
    # distances to the nearest zero pixel of src: make the valid pixels the zeros, each its own label
    _, labels = cv2.distanceTransformWithLabels((~ok).astype(np.uint8), cv2.DIST_L2, 5,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    lut = np.zeros(labels.max() + 1, np.float32)
    lut[labels[ok]] = depth[ok]
    return lut[labels]


def guided_filter(guide: np.ndarray, src: np.ndarray, radius: int, eps: float) -> np.ndarray:
    """He et al.'s guided filter with a colour (or grey) guide in [0, 1], from ``cv2.boxFilter``.

    Same maths as ``cv2.ximgproc.guidedFilter`` (opencv-contrib is not a dependency)."""
    ksize = (2 * radius + 1, 2 * radius + 1)
    box = lambda x: cv2.boxFilter(x, cv2.CV_64F, ksize, normalize=True, borderType=cv2.BORDER_REFLECT)
    I = np.asarray(guide, np.float64)
    p = np.asarray(src, np.float64)
    if I.ndim == 2:
        mI, mp = box(I), box(p)
        a = (box(I * p) - mI * mp) / (box(I * I) - mI * mI + eps)
        return (box(a) * I + box(mp - a * mI)).astype(np.float32)
    c = I.shape[2]
    mI = np.stack([box(I[..., k]) for k in range(c)], -1)
    mp = box(p)
    cov_Ip = np.stack([box(I[..., k] * p) for k in range(c)], -1) - mI * mp[..., None]
    S = np.empty(I.shape[:2] + (c, c))
    for i in range(c):
        for j in range(i, c):
            S[..., i, j] = S[..., j, i] = box(I[..., i] * I[..., j]) - mI[..., i] * mI[..., j]
    S += eps * np.eye(c)
    a = np.linalg.solve(S, cov_Ip[..., None])[..., 0]  # (H, W, c) per-pixel linear model
    b = mp - (a * mI).sum(-1)
    ma = np.stack([box(a[..., k]) for k in range(c)], -1)
    return ((ma * I).sum(-1) + box(b)).astype(np.float32)


#: the guided filter peer: window radius (px), regulariser (guide in [0, 1]), least normalised support
GUIDED_RADIUS, GUIDED_EPS, GUIDED_MIN_SUPPORT = 8, 1e-2, 1e-3


def confidence_filter(image: np.ndarray, depth: np.ndarray, conf: np.ndarray, radius: int = GUIDED_RADIUS,
                      eps: float = GUIDED_EPS, min_support: float = GUIDED_MIN_SUPPORT) -> np.ndarray:
    """Confidence-normalised joint filter: ``GF(depth * conf) / GF(conf)``, NaN where the support is too small.

    Uses ``cv2.ximgproc.guidedFilter`` where opencv-contrib is present, else :func:`guided_filter`."""
    c = np.where(valid(depth), np.clip(conf, 0, 1), 0).astype(np.float32)
    dc = (np.where(c > 0, depth, 0) * c).astype(np.float32)
    guide = np.asarray(image, np.float32) / 255.0
    if hasattr(cv2, "ximgproc"):
        num = cv2.ximgproc.guidedFilter(guide, dc, radius, eps)
        den = cv2.ximgproc.guidedFilter(guide, c, radius, eps)
    else:
        num, den = guided_filter(guide, dc, radius, eps), guided_filter(guide, c, radius, eps)
    out = num / np.where(den > min_support, den, 1.0)
    return np.where((den > min_support) & (out > 0), out, np.nan).astype(np.float32)


def fbs_fill(image: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """The Fast Bilateral Solver of ``../shared/tools`` with its README's parameters (confidence = validity)."""
    if str(TOOLS) not in sys.path:
        sys.path.insert(0, str(TOOLS))
    import fbs

    ok = valid(depth)
    return fbs.fbs_solve(image, np.where(ok, depth, 0).astype(np.float32), ok.astype(np.float32),
                         sigma_spatial=8.0, sigma_luma=8.0, sigma_chroma=8.0, lam=128.0, num_iter=200, max_tol=1e-5)


def single_scale(image: np.ndarray, depth: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The paper-style solver: ``solve(levels=1, anchor="initial")``, validity as confidence, plane-fit normals."""
    from idnrefine.solver import solve

    ok = valid(depth)
    r = solve(np.where(ok, depth, 0).astype(np.float32), None, image, K, ok.astype(np.float32),
              levels=1, anchor="initial")
    return r.depth, r.normal


def plane_normals(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Plane-fit normals of a depth map (as the stereo inputs carry them); 0 where no depth."""
    n, _ = gt_normals_from_depth(np.where(valid(depth), depth, 0), K)
    return np.where(valid(depth)[..., None], n, 0).astype(np.float32)


# ================================================================================ the sequence


@dataclasses.dataclass
class Recording:
    """hololens-000: names, K, world-to-camera poses; images and sensor depth read on demand (cached)."""

    root: Path
    names: list[str]
    K: np.ndarray
    cam_from_world: dict[str, np.ndarray]
    _images: dict = dataclasses.field(default_factory=dict)
    _gts: dict = dataclasses.field(default_factory=dict)

    @classmethod
    def read(cls, root: Path) -> Recording:
        names = sorted(p.name for p in (root / "images").glob("*.png"))
        c2w = np.loadtxt(root / "poses.txt").reshape(-1, 4, 4)  # line i: the i-th image in sorted order
        return cls(root, names, np.loadtxt(root / "K.txt"), {n: np.linalg.inv(m) for n, m in zip(names, c2w)})

    def image(self, name: str) -> np.ndarray:
        if name not in self._images:
            self._images[name] = read_image(self.root / "images" / name)
        return self._images[name]

    def gt(self, name: str) -> np.ndarray:
        if name not in self._gts:
            self._gts[name] = load_map(self.root / "depth" / name, kind="depth", depth_scale=1000.0)
        return self._gts[name]

    def size(self) -> tuple[int, int]:
        h, w = self.image(self.names[0]).shape[:2]
        return w, h


class TumFrame(Recording):
    """The TUM RGB-D frame as a one-view recording (``color.png``, ``depth.png``; no pose)."""

    @classmethod
    def read(cls, root: Path) -> TumFrame:
        return cls(root, ["color.png"], K_TUM.copy(), {"color.png": np.eye(4)})

    def image(self, name: str) -> np.ndarray:
        return read_image(self.root / name)

    def gt(self, name: str) -> np.ndarray:
        return load_map(self.root / "depth.png", kind="depth", depth_scale=TUM_SCALE)


def hide_blobs(ok: np.ndarray, fraction: float, seed: int) -> np.ndarray:
    """Discs of radius 10-40 px over ``fraction`` of the ``ok`` pixels (tests/test_solver_realdata.py's cut)."""
    rng = np.random.default_rng(seed)
    h, w = ok.shape
    hide = np.zeros((h, w), np.uint8)
    while (hide.astype(bool) & ok).sum() < fraction * ok.sum():
        cv2.circle(hide, (int(rng.integers(0, w)), int(rng.integers(0, h))), int(rng.integers(10, 40)), 1, -1)
    return hide.astype(bool) & ok


def build_tum(frame: TumFrame, ws: Path, fraction: float = 0.3, seed: int = 0) -> None:
    """A one-view COLMAP workspace of the TUM frame: its depth with blobs hidden as ``.geometric.bin``; the
    model (identity pose) and its points written by idnrefine's own workspace writer (points from the depth)."""
    from idnrefine.io.workspace import OutputWorkspace
    from idnrefine.records import Scene, View

    name = frame.names[0]
    gt = frame.gt(name)
    given = np.where(hide_blobs(valid(gt), fraction, seed), 0, gt).astype(np.float32)
    if ws.exists():
        shutil.rmtree(ws)
    view = View(name=name, image=frame.image(name), K=frame.K, cam_from_world=np.eye(4), depth=given,
                image_path=frame.root / name)
    OutputWorkspace(ws).init_from_scene(Scene(views=[view]))
    colmap_dense.write_array(ws / "stereo" / "depth_maps" / f"{name}.geometric.bin", given)
    colmap_dense.write_array(ws / "stereo" / "normal_maps" / f"{name}.geometric.bin", plane_normals(given, frame.K))


def split_names(seq: Recording, split: str) -> list[str]:
    """The split's frames: ``check`` the last quarter, ``tuning`` the rest (benchmarks/mvs.py's rule)."""
    idx = (held_back if split == "check" else tuning)(len(seq.names))
    return [seq.names[i] for i in idx]


def pick_references(frames: list[str], n: int, margin: int = REF_MARGIN) -> list[str]:
    """``n`` evenly spaced frames, ``margin`` frames away from either end of the split."""
    pos = np.linspace(margin, len(frames) - 1 - margin, n).round().astype(int)
    return [frames[i] for i in dict.fromkeys(pos.tolist())]


def sfm_frames(frames: list[str], refs: list[str], window: int) -> list[str]:
    """The frames the SfM sees: the whole split, or (``window`` > 0, for quick runs) those near a reference."""
    if window <= 0:
        return frames
    at = {n: i for i, n in enumerate(frames)}
    keep = {j for r in refs for j in range(at[r] - window, at[r] + window + 1) if 0 <= j < len(frames)}
    return [frames[j] for j in sorted(keep)]


def link_images(seq: Recording, names: list[str], folder: Path) -> None:
    """``folder/NAME`` -> the data's image (a symlink: no copy of the data; copied where links fail)."""
    folder.mkdir(parents=True, exist_ok=True)
    for n in names:
        dst = folder / n
        if not dst.exists():
            try:
                os.symlink(seq.root / "images" / n, dst)
            except OSError:
                shutil.copyfile(seq.root / "images" / n, dst)


# ======================================================================== (b) SfM, known poses


def _colmap_quiet():
    import pycolmap

    try:  # glog's INFO lines would bury the tables
        pycolmap.logging.minloglevel = 2
    except AttributeError:
        pass
    return pycolmap


def build_sfm(seq: Recording, names: list[str], folder: Path, overlap: int = 10) -> dict:
    """SIFT + sequential matching + triangulation with the known poses held fixed, into ``folder/model``.

    The SfM camera is the data's K in COLMAP's keypoint convention (pixel centres at +0.5), so the points
    are triangulated with the right rays; the workspaces carry K as given (integer centres, as idnrefine
    and COLMAP's dense stage use it, and as idnrefine's own workspace writer does). Returns timings."""
    pycolmap = _colmap_quiet()
    K = seq.K
    t0 = time.time()
    db = folder / "database.db"
    if db.exists():
        db.unlink()
    link_images(seq, names, folder / "images")
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    reader.camera_params = f"{K[0, 0]},{K[1, 1]},{K[0, 2] + 0.5},{K[1, 2] + 0.5}"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = 2
    pycolmap.extract_features(db, folder / "images", image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu)
    t1 = time.time()
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = 2
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = overlap
    pairing.quadratic_overlap = False
    pycolmap.match_sequential(db, matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu)
    t2 = time.time()
    rec = pycolmap.Reconstruction()
    database = pycolmap.Database.open(str(db))
    for cam in database.read_all_cameras():
        rec.add_camera_with_trivial_rig(cam)
    for im in database.read_all_images():  # same ids as the database, the known pose
        pose = pycolmap.Rigid3d(seq.cam_from_world[im.name][:3, :4])
        rec.add_image_with_trivial_frame(pycolmap.Image(name=im.name, camera_id=im.camera_id, image_id=im.image_id),
                                         pose)
    database.close()
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = 2
    tri = folder / "triangulated"
    tri.mkdir(exist_ok=True)
    rec = pycolmap.triangulate_points(rec, db, folder / "images", tri, options=options, refine_intrinsics=False)
    t3 = time.time()
    model = folder / "model"
    model.mkdir(exist_ok=True)
    rec.write(str(model))
    return {"frames": len(names), "overlap": overlap, "seconds_extract": t1 - t0, "seconds_match": t2 - t1,
            "seconds_triangulate": t3 - t2}


def sfm_checks(seq: Recording, model: Path, refs: list[str]) -> dict:
    """Poses unchanged, reprojection error, track length, points per view; coverage and Abs Rel of the
    points projected into the references against the sensor depth (the notes' 2-8 % registration floor)."""
    pycolmap = _colmap_quiet()
    rec = pycolmap.Reconstruction(str(model))
    dpose = max(float(np.abs(im.cam_from_world().matrix() - seq.cam_from_world[im.name][:3, :4]).max())
                for im in rec.images.values())
    per_view = {im.name: int(im.num_points3D) for im in rec.images.values()}
    cov, rel, npts = [], [], []
    for name in refs:
        d = sparse_points_depth(rec, name, seq.K, seq.size())
        g = seq.gt(name)
        m = gt_mask(g)
        dm = depth_metrics(np.where(m, d, 0), np.where(m, g, 0))
        cov.append(dm["completeness"])
        rel.append(dm["abs_rel"])
        npts.append(per_view.get(name, 0))
    return {
        "images": rec.num_reg_images(), "points": rec.num_points3D(), "max_pose_change": dpose,
        "mean_reprojection_error_px": rec.compute_mean_reprojection_error(),
        "mean_track_length": rec.compute_mean_track_length(),
        "points_per_view_mean": float(np.mean(list(per_view.values()))),
        "points_per_view_min": int(min(per_view.values())),
        "refs_points": npts, "refs_coverage": cov, "refs_abs_rel": rel,
    }


def sparse_points_depth(rec, name: str, K: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Camera z of the points ``name`` observes, splatted at their nearest pixel (0 elsewhere)."""
    im = rec.find_image_with_name(name)
    w, h = size
    depth = np.zeros((h, w), np.float32)
    ids = [p.point3D_id for p in im.points2D if p.has_point3D()]
    if not ids:
        return depth
    X = np.array([rec.points3D[i].xyz for i in ids])
    T = im.cam_from_world().matrix()
    P = X @ T[:, :3].T + T[:, 3]
    uv = P @ K.T
    u, v = np.rint(uv[:, 0] / uv[:, 2]).astype(int), np.rint(uv[:, 1] / uv[:, 2]).astype(int)
    ok = (P[:, 2] > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    order = np.argsort(-P[ok, 2])  # nearest point wins a shared pixel
    depth[v[ok][order], u[ok][order]] = P[ok, 2][order]
    return depth


def view_points(rec, name: str, cam_from_world: np.ndarray) -> np.ndarray:
    """Camera-frame coordinates of the SfM points a view observes, ``(N, 3)``."""
    im = rec.find_image_with_name(name)
    X = np.array([rec.points3D[p.point3D_id].xyz for p in im.points2D if p.has_point3D()]).reshape(-1, 3)
    return X @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]


# ====================================================================== (a)/(d) stereo, SGBM


#: partners are 3-15 frames away, their views at most 45 degrees apart; rectification may turn a view
#: at most this far (forward motion cannot be rectified onto a common plane)
PARTNER_FRAMES, MAX_VIEW_ANGLE, MAX_RECTIFY_ANGLE = (3, 15), 45.0, 45.0
#: the rectified canvas grows to at most this many times the view's size
MAX_CANVAS = 2.0
#: SGBM: block size, disparity cap, the filtered (geometric-like) and unfiltered (photometric-like) settings
BLOCK, MAX_DISPARITIES = 5, 320
FILTERED = {"uniquenessRatio": 10, "disp12MaxDiff": 1, "speckleWindowSize": 100, "speckleRange": 2}
UNFILTERED = {"uniquenessRatio": 0, "disp12MaxDiff": -1, "speckleWindowSize": 0, "speckleRange": 0}
#: a pair is usable when its depth agrees with the reference's own SfM points: median ratio within 5 %
#: on at least 20 points (never judged against the ground truth); of the usable candidates the one whose depth
#: agrees (within 10 %) with the most SfM points is kept
PAIR_RATIO_TOL, PAIR_MIN_POINTS, PAIR_AGREE, PAIR_TRIES = 0.05, 20, 0.10, 6


def _angle(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def rectify(K: np.ndarray, T_ref: np.ndarray, T_src: np.ndarray, size: tuple[int, int]) -> dict:
    """The rectifying rotations of ``cv2.stereoRectify`` (relative pose, shared K, no distortion) and a
    rectified camera that keeps the views' focal length on a canvas holding the whole reference view.

    (``alpha=1`` keeps the views whole by shrinking them: a pair turned 20 degrees loses 2/3 of its
    resolution.) ``vertical``: the rectified baseline runs along y (the pair is matched transposed);
    ``flip``: the partner lies on the negative side (matched mirrored, so the reference is the left view)."""
    rel = T_src @ np.linalg.inv(T_ref)  # ref camera -> src camera
    R, t = rel[:3, :3], rel[:3, 3]
    R1, R2, *_ = cv2.stereoRectify(K, np.zeros(5), K, np.zeros(5), size, R, t.reshape(3, 1),
                                   flags=cv2.CALIB_ZERO_DISPARITY)
    f = float(K[0, 0] + K[1, 1]) / 2
    w, h = size
    corners = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], float)
    rc = corners @ np.linalg.inv(K).T @ R1.T
    xy = f * rc[:, :2] / rc[:, 2:]
    lo, hi = xy.min(0), xy.max(0)
    canvas = np.minimum(np.ceil(hi - lo) + 1, MAX_CANVAS * np.array(size)).astype(int)
    centre = (lo + hi) / 2  # a canvas clipped to MAX_CANVAS stays centred on the view
    Kr = np.array([[f, 0, canvas[0] / 2 - centre[0]], [0, f, canvas[1] / 2 - centre[1]], [0, 0, 1]])
    b = -R2 @ t  # the partner's centre in the (shared) rectified frame
    vertical = abs(b[1]) > abs(b[0])
    return {"R1": R1, "R2": R2, "Kr": Kr, "canvas": (int(canvas[0]), int(canvas[1])), "vertical": bool(vertical),
            "flip": bool((b[1] if vertical else b[0]) < 0), "f": f, "baseline": float(np.linalg.norm(t)),
            "view_angle": _angle(R), "rectify_angle": max(_angle(R1), _angle(R2))}


def _to_matcher(img: np.ndarray, rect: dict) -> np.ndarray:
    """Rectified image -> the frame SGBM matches in (transposed if vertical, mirrored if flipped)."""
    if rect["vertical"]:
        img = np.ascontiguousarray(np.swapaxes(img, 0, 1))
    return np.ascontiguousarray(img[:, ::-1]) if rect["flip"] else img


def _from_matcher(disp: np.ndarray, rect: dict) -> np.ndarray:
    if rect["flip"]:
        disp = disp[:, ::-1]
    return np.ascontiguousarray(np.swapaxes(disp, 0, 1) if rect["vertical"] else disp)


def disparity_range(z: np.ndarray, rect: dict) -> tuple[int, int]:
    """``(minDisparity, numDisparities)`` covering the reference's SfM depths, widened as ``idnrefine mvs``
    widens its sweep (2-98 %, near / 2, far x 1.25: texture-less near objects have no SfM points), capped."""
    lo, hi = np.percentile(z, [RANGE_PERCENTILE, 100 - RANGE_PERCENTILE])
    fb = rect["f"] * rect["baseline"]
    dmin, dmax = fb / (hi * FAR_MARGIN), fb / (lo / NEAR_MARGIN)
    mind = int(max(0, math.floor(dmin)))
    num = int(min(MAX_DISPARITIES, max(16, math.ceil((dmax - mind) / 16) * 16)))
    return mind, num


def sgbm_depth(K: np.ndarray, img_ref: np.ndarray, img_src: np.ndarray, rect: dict, disp_range: tuple[int, int],
               filtered: bool) -> np.ndarray:
    """SGBM on the rectified pair, disparity -> depth in the rectified reference frame, resampled back into
    the unrectified reference view (camera z, 0 = none).

    A disparity whose match falls outside the partner's image is dropped: it was matched against the
    canvas's black border (SGBM's path smoothing fills the whole non-overlap with such "matches")."""
    h, w = img_ref.shape[:2]
    grey = [cv2.cvtColor(np.ascontiguousarray(im), cv2.COLOR_RGB2GRAY) for im in (img_ref, img_src)]
    rects = []
    for g, R in ((grey[0], rect["R1"]), (grey[1], rect["R2"])):
        mx, my = cv2.initUndistortRectifyMap(K, np.zeros(5), R, rect["Kr"], rect["canvas"], cv2.CV_32FC1)
        rects.append(_to_matcher(cv2.remap(g, mx, my, cv2.INTER_LINEAR), rect))
        inside = cv2.remap(np.full_like(g, 255), mx, my, cv2.INTER_NEAREST, borderValue=0)
    seen = cv2.erode(_to_matcher(inside, rect), np.ones((BLOCK, BLOCK), np.uint8)) > 0  # the partner's pixels
    mind, num = disp_range
    pad = mind + num  # OpenCV leaves the first minDisparity + numDisparities columns unmatched: pad them
    left, right = (cv2.copyMakeBorder(r, 0, 0, pad, 0, cv2.BORDER_CONSTANT, value=0) for r in rects)
    params = FILTERED if filtered else UNFILTERED
    sgbm = cv2.StereoSGBM_create(minDisparity=mind, numDisparities=num, blockSize=BLOCK, P1=8 * BLOCK**2,
                                 P2=32 * BLOCK**2, mode=cv2.STEREO_SGBM_MODE_SGBM, **params)
    disp = sgbm.compute(left, right)[:, pad:].astype(np.float32) / 16.0
    ok = (disp >= mind) & (disp > 0)  # invalid: minDisparity - 1
    rows, cols = np.mgrid[0 : disp.shape[0], 0 : disp.shape[1]]
    xs = np.rint(cols - disp).astype(int)  # the match in the partner
    ok &= (xs >= 0) & seen[rows, np.clip(xs, 0, disp.shape[1] - 1)]
    disp = _from_matcher(np.where(ok, disp, 0), rect)
    # each unrectified pixel's ray, rotated into the rectified frame, lands at (ur, vr) there
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T @ rect["R1"].T  # r_rect = R1 K^-1 (u, v, 1)
    pr = rays @ rect["Kr"].T
    with np.errstate(divide="ignore", invalid="ignore"):
        ur, vr = (pr[..., 0] / pr[..., 2]).astype(np.float32), (pr[..., 1] / pr[..., 2]).astype(np.float32)
        d = cv2.remap(disp, ur, vr, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        z_rect = rect["f"] * rect["baseline"] / d
        depth = z_rect / rays[..., 2]  # the ray has z 1 in the unrectified frame
    return np.where((d > 0) & np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)


def epipolar_residuals(K: np.ndarray, img_ref: np.ndarray, img_src: np.ndarray, T_ref: np.ndarray,
                       T_src: np.ndarray, rect: dict) -> dict:
    """Median SIFT epipolar distance of the pair under the given poses (px), before and after rectification."""
    sift = cv2.SIFT_create(nfeatures=4000)
    kp1, d1 = sift.detectAndCompute(cv2.cvtColor(img_ref, cv2.COLOR_RGB2GRAY), None)
    kp2, d2 = sift.detectAndCompute(cv2.cvtColor(img_src, cv2.COLOR_RGB2GRAY), None)
    if d1 is None or d2 is None or len(kp1) < 8 or len(kp2) < 8:
        return {"matches": 0, "epipolar_px": math.nan, "rectified_px": math.nan}
    good = [m for m, n in cv2.BFMatcher().knnMatch(d1, d2, k=2) if m.distance < 0.75 * n.distance]
    if len(good) < 8:
        return {"matches": len(good), "epipolar_px": math.nan, "rectified_px": math.nan}
    p1 = np.array([kp1[m.queryIdx].pt for m in good])
    p2 = np.array([kp2[m.trainIdx].pt for m in good])
    # the matches a fundamental matrix of their own explains (RANSAC, 2 px): the poses are judged on those
    _, inl = cv2.findFundamentalMat(p1, p2, cv2.FM_RANSAC, 2.0, 0.999)
    if inl is None or inl.sum() < 8:
        return {"matches": len(good), "epipolar_px": math.nan, "rectified_px": math.nan}
    p1, p2 = p1[inl.ravel() > 0], p2[inl.ravel() > 0]
    rel = T_src @ np.linalg.inv(T_ref)
    t = rel[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    Ki = np.linalg.inv(K)
    F = Ki.T @ tx @ rel[:3, :3] @ Ki
    h1, h2 = np.c_[p1, np.ones(len(p1))], np.c_[p2, np.ones(len(p2))]
    l2, l1 = h1 @ F.T, h2 @ F  # lines in src, in ref
    alg = np.abs((h2 * l2).sum(1))
    dist = 0.5 * (alg / np.hypot(l2[:, 0], l2[:, 1]) + alg / np.hypot(l1[:, 0], l1[:, 1]))
    r1 = cv2.undistortPoints(p1[:, None], K, np.zeros(5), R=rect["R1"], P=rect["Kr"])[:, 0]
    r2 = cv2.undistortPoints(p2[:, None], K, np.zeros(5), R=rect["R2"], P=rect["Kr"])[:, 0]
    across = 0 if rect["vertical"] else 1  # the coordinate that must agree after rectification
    return {"matches": len(good), "inliers": len(p1), "epipolar_px": float(np.median(dist)),
            "rectified_px": float(np.median(np.abs(r1[:, across] - r2[:, across])))}


def partner_candidates(seq: Recording, frames: list[str], name: str) -> list[tuple[str, dict]]:
    """Frames 3-15 away (nearest first, both sides) whose pair can be rectified: views <= 45 degrees apart,
    rectification turning neither view more than 45 degrees."""
    at = frames.index(name)
    out = []
    for k in range(PARTNER_FRAMES[0], PARTNER_FRAMES[1] + 1):
        for j in (at + k, at - k):
            if 0 <= j < len(frames):
                rect = rectify(seq.K, seq.cam_from_world[name], seq.cam_from_world[frames[j]], seq.size())
                if rect["view_angle"] <= MAX_VIEW_ANGLE and rect["rectify_angle"] <= MAX_RECTIFY_ANGLE:
                    out.append((frames[j], rect))
    return out


def pair_check(depth: np.ndarray, pts_cam: np.ndarray, K: np.ndarray) -> dict:
    """SGBM depth against the reference's own SfM points: median ratio and how many points it covers."""
    h, w = depth.shape
    uv = pts_cam @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = np.rint(uv[:, 0] / uv[:, 2]), np.rint(uv[:, 1] / uv[:, 2])
    ok = (pts_cam[:, 2] > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    d = depth[v[ok].astype(int), u[ok].astype(int)]
    z = pts_cam[ok, 2]
    has = d > 0
    r = d[has] / z[has]
    ratio = float(np.median(r)) if has.sum() else math.nan
    return {"points": int(has.sum()), "median_ratio": ratio, "agreeing": int((np.abs(r - 1) <= PAIR_AGREE).sum()),
            "usable": bool(has.sum() >= PAIR_MIN_POINTS and abs(ratio - 1) <= PAIR_RATIO_TOL)}


def stereo_view(seq: Recording, frames: list[str], rec, name: str, max_tries: int = PAIR_TRIES) -> dict:
    """Filtered and unfiltered SGBM depth of ``name`` with its best partner (of the first ``max_tries``
    rectifiable candidates, the usable one agreeing with most SfM points), the pair check and the pose
    residual. ``{"info": ...}`` alone where no candidate passes the SfM check (the view is dropped)."""
    T = seq.cam_from_world[name]
    pts = view_points(rec, name, T)
    if len(pts) < PAIR_MIN_POINTS:
        return {"info": {"partner": None, "tried": [], "why": f"{len(pts)} SfM points"}}
    tried, best = [], None
    for src, rect in partner_candidates(seq, frames, name)[:max_tries]:
        rng = disparity_range(pts[:, 2], rect)
        depth = sgbm_depth(seq.K, seq.image(name), seq.image(src), rect, rng, filtered=True)
        check = pair_check(depth, pts, seq.K)
        tried.append({"partner": src, **check})
        if check["usable"] and (best is None or check["agreeing"] > best[3]["agreeing"]):
            best = (src, rect, rng, check, depth)
    if best is None:
        why = "no candidate passes the SfM check" if tried else "no rectifiable partner 3-15 frames away"
        return {"info": {"partner": None, "tried": tried, "why": why}}
    src, rect, rng, check, depth = best
    raw = sgbm_depth(seq.K, seq.image(name), seq.image(src), rect, rng, filtered=False)
    res = epipolar_residuals(seq.K, seq.image(name), seq.image(src), T, seq.cam_from_world[src], rect)
    info = {"partner": src, "baseline_m": rect["baseline"], "view_angle": rect["view_angle"],
            "rectify_angle": rect["rectify_angle"], "vertical": rect["vertical"], "disparities": rng,
            "check": check, "check_unfiltered": pair_check(raw, pts, seq.K), "tried": tried, **res}
    return {"filtered": depth, "unfiltered": raw, "info": info}


# ============================================================================ workspaces, CLI


def write_workspace(ws: Path, seq: Recording, model: Path, names: list[str], maps: dict[str, np.ndarray],
                    map_type: str) -> None:
    """A COLMAP dense workspace: images (links), the model with the data's K, ``stereo/`` maps and configs."""
    pycolmap = _colmap_quiet()
    if ws.exists():
        shutil.rmtree(ws)
    link_images(seq, names, ws / "images")
    rec = pycolmap.Reconstruction(str(model))
    K = seq.K
    for cam in rec.cameras.values():
        cam.params = [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]  # integer pixel centres, as the dense maps
    (ws / "sparse").mkdir(parents=True)
    rec.write(str(ws / "sparse"))
    stereo = ws / "stereo"
    for sub in ("depth_maps", "normal_maps"):
        (stereo / sub).mkdir(parents=True)
    for n, d in maps.items():
        colmap_dense.write_array(stereo / "depth_maps" / f"{n}.{map_type}.bin", d)
        colmap_dense.write_array(stereo / "normal_maps" / f"{n}.{map_type}.bin", plane_normals(d, K))
    (stereo / "patch-match.cfg").write_text("".join(f"{n}\n__auto__, 20\n" for n in names))
    (stereo / "fusion.cfg").write_text("".join(f"{n}\n" for n in names))


def run_cli(args: list[str], log: Path) -> float:
    """Run ``python -m idnrefine.cli ARGS`` (this checkout's idnrefine) and return its wall time."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    t0 = time.time()
    with open(log, "w") as f:
        r = subprocess.run([sys.executable, "-m", "idnrefine.cli", *args], stdout=f, stderr=subprocess.STDOUT,
                           env=env)
    if r.returncode != 0:
        raise RuntimeError(f"idnrefine {' '.join(args[:1])} failed (exit {r.returncode}); see {log}")
    return time.time() - t0


def package_fingerprint() -> str:
    """A hash of the package's source (``idnrefine/**/*.py``): a cached CLI run of other code is redone."""
    import hashlib

    h = hashlib.sha256()
    for f in sorted((ROOT / "idnrefine").rglob("*.py")):
        h.update(str(f.relative_to(ROOT)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


def cached_run(out: Path, args: list[str], refs: list[str], rebuild: bool) -> dict:
    """The CLI's run into ``out``, reused when a finished run of the same command and the same
    package source (:func:`package_fingerprint`) is there."""
    record = out.parent / f"{out.name}.run.json"
    code = package_fingerprint()
    if not rebuild and record.is_file() and out.is_dir():
        rec = json.loads(record.read_text())
        if rec.get("args") == args and rec.get("code") == code:
            return {**rec, "cached": True}
    if out.exists():
        shutil.rmtree(out)
    out.parent.mkdir(parents=True, exist_ok=True)  # (f)'s f/mvs is its case folder's first file
    seconds = run_cli(args, out.parent / f"{out.name}.log")
    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").is_file() else {}
    rec = {"args": args, "code": code, "seconds": seconds, "seconds_per_view": seconds / len(refs),
           "summary_seconds_per_view": summary.get("seconds_per_view"),
           "summary_seconds_predict_per_view": summary.get("seconds_predict_per_view")}
    record.write_text(json.dumps(rec, indent=1))
    return {**rec, "cached": False}


def target_flags(refs: list[str]) -> list[str]:
    return [x for n in refs for x in ("--images", n)]


def read_refined(out: Path, refs: list[str]) -> dict:
    from idnrefine.io.workspace import read_output_workspace

    return {v.name: v for v in read_output_workspace(out, refs).views}


def source_views(ws: Path, refs: list[str]) -> dict[str, list[str]]:
    """The views idnrefine colmap checks each reference against (its own selector, its defaults)."""
    from idnrefine.confidence.views import select_source_views
    from idnrefine.io.colmap import read_colmap
    from idnrefine.options import COLMAP_CONSISTENCY, RunOptions

    scene = read_colmap(ws, input="sparse")
    return select_source_views(scene, num=RunOptions().num_source_views,
                               min_angle_deg=COLMAP_CONSISTENCY.min_angle_deg, names=refs)


# ================================================================================== the runner


@dataclasses.dataclass
class CaseInput:
    """What a case hands the peers for one reference: depth, its confidence (None: validity), normals."""

    depth: np.ndarray
    confidence: np.ndarray | None = None
    normal: np.ndarray | None = None


def score_view(seq: Recording, name: str, inp: CaseInput, refined, previews: Path | None) -> dict:
    """Every method on one reference view: ``{method: scores}`` (each with its seconds)."""
    image, gt, K = seq.image(name), seq.gt(name), seq.K
    m = gt_mask(gt)
    gn = gt_normals_from_depth(np.where(m, gt, 0), K)
    own = valid(inp.depth)
    flat = textureless(image)
    conf_in = inp.confidence if inp.confidence is not None else own.astype(np.float32)
    rows, depths = {}, {}
    kept: dict[str, np.ndarray] = {}

    def add(label, fn):
        t0 = time.time()
        d, n, c = fn()
        seconds = time.time() - t0  # the method alone, not its scoring
        s = view_scores(d, gt, own, K, normal=n, conf=c, gt_normal=gn, flat=flat)
        s["seconds"] = seconds
        rows[label], depths[label] = s, d

    add("input", lambda: (inp.depth, inp.normal, conf_in))
    add("nearest fill", lambda: (nearest_fill(inp.depth), None, None))
    add("guided filter (conf-normalised)", lambda: _kept(kept, "gf", confidence_filter(image, inp.depth, own)))
    # the incomplete peers completed the way a user would (nearest fill), to compare at 100 %
    add("guided filter, nearest-filled", lambda: (nearest_fill(kept["gf"]), None, None))
    add("FBS", lambda: (fbs_fill(image, inp.depth), None, None))
    add("single-scale solver (paper-style)", lambda: _kept(kept, "ss", *single_scale(image, inp.depth, K)))
    add("single-scale solver, nearest-filled", lambda: (nearest_fill(kept["ss"]), None, None))
    add("idnrefine", lambda: (refined.depth, refined.normal, refined.confidence))
    rows["idnrefine"]["seconds"] = math.nan  # filled in from the CLI's wall time
    if previews is not None:
        write_preview(previews / f"{Path(name).stem}.png", image, gt, depths)
    return rows


def _kept(store: dict, key: str, depth: np.ndarray, normal: np.ndarray | None = None) -> tuple:
    """``(depth, normal, None)`` with the depth kept under ``key`` for a later row that completes it."""
    store[key] = depth
    return depth, normal, None


def write_preview(path: Path, image, gt, depths: dict) -> None:
    """image | GT | input | nearest | FBS | idnrefine | |error| of idnrefine (Abs Rel 0-0.25), one depth range."""
    lo, hi = strip_range(np.where(gt_mask(gt), gt, 0), None)
    col = lambda d: colorize_depth(np.where(valid(d), d, 0), lo, hi)
    ours = depths["idnrefine"]
    m = gt_mask(gt) & valid(ours)
    err = np.where(m, np.abs(ours - gt) / np.where(m, gt, 1), 0)
    err_rgb = colorize_depth(np.where(m, err + 1e-6, 0), 0.0, 0.25)
    panels = [image, col(np.where(gt_mask(gt), gt, 0)), col(depths["input"]), col(depths["nearest fill"]),
              col(depths["FBS"]), col(ours), err_rgb]
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.concatenate(panels, 1)[..., ::-1])


COLUMNS = [("abs_rel", "Abs Rel", 3), ("delta1", "δ<1.25", 3), ("rmse", "RMSE m", 3), ("completeness", "compl.", 3),
           ("own_abs_rel", "own px Abs Rel", 3), ("filled_abs_rel", "filled Abs Rel", 3),
           ("filled_flat_abs_rel", "filled texture-less Abs Rel", 3),
           ("normal_median", "normal med °", 1), ("ause", "AUSE", 3), ("half_ratio", "conf half ratio", 2),
           ("seconds", "s/view", 2)]


def table(title: str, methods: dict[str, dict]) -> str:
    lines = [f"### {title}", "", "| method | " + " | ".join(c[1] for c in COLUMNS) + " |",
             "|---|" + "---|" * len(COLUMNS)]
    for label, s in methods.items():
        cells = ["—" if not np.isfinite(s.get(k, math.nan)) else f"{s[k]:.{p}f}" for k, _, p in COLUMNS]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def case_result(seq: Recording, refs: list[str], inputs: dict[str, CaseInput], out: Path, run: dict,
                previews: Path) -> dict:
    """Scores of one case over its references: per view, means, sparsification curves."""
    refined = read_refined(out, refs)
    per_view = {n: score_view(seq, n, inputs[n], refined[n], previews) for n in refs}
    return {"views": refs, "methods": method_means(per_view, run), "per_view": per_view, "run": run,
            "previews": str(previews)}


def method_means(per_view: dict[str, dict], run: dict) -> dict:
    """Every method's scores averaged over the views (:func:`mean_scores`); idnrefine's seconds from its run."""
    methods = {}
    for label in next(iter(per_view.values())):
        means = mean_scores([scores[label] for scores in per_view.values()])
        if label == "idnrefine":
            means["seconds"] = run["seconds_per_view"]
        methods[label] = means
    return methods


def case_dir(cache: Path, split: str, nviews: int, window: int) -> Path:
    return cache / "hololens-000" / split / (f"v{nviews}" + (f"-w{window}" if window > 0 else ""))


#: extra ``idnrefine mvs`` arguments of case (c) (and of (f), which runs the same command with the plane sweep)
MVS_EXTRA: list[str] = []


def mvs_args(ws_b: Path, out: Path, refs: list[str]) -> list[str]:
    """Case (c)'s ``idnrefine mvs`` command line (run by (c) itself, or by (f) when (c) has not run)."""
    return ["mvs", str(ws_b), "-o", str(out), "--device", "cpu", *target_flags(refs), *MVS_EXTRA]


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(DATA))
    ap.add_argument("--split", choices=("check", "tuning"), default="check")
    ap.add_argument("--cases", default="a,b,c,d,f",
                    help="comma-separated: a stereo, b sparse, c mvs, d speckled, f network-style (MVSNet "
                    "layout; case (c)'s command with the plane sweep); e: the TUM frame (extra)")
    ap.add_argument("--views", type=int, default=12, help="reference views per split")
    ap.add_argument("--cache", default=str(CACHE))
    ap.add_argument("--json", default=None, help="write every number here")
    ap.add_argument("--skip-mvs", action="store_true",
                    help="leave cases (c) and (f) out (idnrefine mvs: a few s per view)")
    ap.add_argument("--rebuild", action="store_true", help="rebuild this split's inputs and rerun the CLI")
    ap.add_argument("--plan-from", choices=PLAN_SOURCES, default=None,
                    help="pass --plan-from to case (c)'s idnrefine mvs (default: the CLI's own, poses)")
    ap.add_argument("--matching-views", type=int, default=None,
                    help="pass --matching-views to case (c)'s idnrefine mvs (default: the CLI's own)")
    ap.add_argument("--no-geometric", action="store_true",
                    help="pass --no-geometric to case (c)'s idnrefine mvs (PatchMatch without its geometric pass)")
    ap.add_argument("--sfm-window", type=int, default=0,
                    help="SfM on the frames within this many of a reference only (quick runs; 0: the whole split)")
    args = ap.parse_args(argv)
    MVS_EXTRA[:] = ["--plan-from", args.plan_from] if args.plan_from else []
    MVS_EXTRA.extend(["--matching-views", str(args.matching_views)] if args.matching_views else [])
    MVS_EXTRA.extend(["--no-geometric"] if args.no_geometric else [])
    cases = [c for c in args.cases.split(",") if c and not (c in ("c", "f") and args.skip_mvs)]
    unknown = set(cases) - set(CASES)
    if unknown:
        ap.error(f"unknown cases {sorted(unknown)}; choose from a,b,c,d,e,f")

    seq = Recording.read(Path(args.data))
    frames = split_names(seq, args.split)
    refs = pick_references(frames, args.views)
    base = case_dir(Path(args.cache), args.split, args.views, args.sfm_window)
    if args.rebuild and base.exists():
        shutil.rmtree(base)
    base.mkdir(parents=True, exist_ok=True)
    result: dict = {"split": args.split, "frames": [frames[0], frames[-1], len(frames)], "refs": refs,
                    "gt_range_m": GT_RANGE, "cases": {}}
    if set(cases) - {"e"}:
        print(f"hololens-000 {args.split}: frames {frames[0]}..{frames[-1]} ({len(frames)}), "
              f"{len(refs)} references, cache {base}\n")

    build: dict = {}
    ws_b = base / "b" / "workspace"
    if set(cases) - {"e"}:
        build["sfm"] = build_sfm_cached(seq, sfm_frames(frames, refs, args.sfm_window), refs, base, ws_b)
        print_sfm(build["sfm"])
    if {"a", "d"} & set(cases):
        build["stereo"] = build_stereo(seq, frames, refs, base, ws_b)
        print_stereo(build["stereo"])
    result["build"] = build

    for c in cases:
        t0 = time.time()
        res = run_case(c, seq, refs, base, ws_b, build, args.rebuild)
        if res is None:
            continue
        res["seconds_total"] = time.time() - t0
        result["cases"][c] = res
        where = "" if c == "e" else f", {args.split} split"
        print(table(f"({c}) {CASES[c]}{where}: {len(res['views'])} views, mean over views", res["methods"]))
        print(f"\n(case {c}: {res['seconds_total']:.0f} s incl. the CLI's {res['run']['seconds']:.0f} s"
              f"{' (cached run)' if res['run'].get('cached') else ''}; previews in {res['previews']})\n",
              flush=True)
    print(NOTES)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=1, default=_json))
        print(f"every number: {args.json}")
    return result


NOTES = """Notes: scored on pixels where the sensor has depth in 0.1-10 m (the same for every method); holes and NaN
count as incomplete. own px / filled: Abs Rel where the input had depth / where it had none; filled
texture-less: the filled pixels whose 7x7 grey-level std is below 2 (of 255; walls, floors). Normals:
median angle to plane fits of the sensor depth; idnrefine's own normals, the input's map where it has one,
plane fits of the depth for the peers. AUSE and "conf half ratio" (mean Abs Rel of the most confident half /
the other half; <= 0.5 means the confident half has at most half the error) rank the input by its own
confidence (validity only for stereo: a flat curve, the no-information level) and idnrefine by
stereo/confidence_maps. The single-scale solver is idnrefine.solver.solve(levels=1, anchor="initial") with
validity as confidence. idnrefine s/view is the CLI's wall time (process start and reading the model included).
Case (f): every method runs on the 1/4 maps as read_mvsnet reads them; each result is brought to the image's
pixels by nearest upsampling (map pixel i is image pixel 4 i) and scored there. The probability filter is
MVSNet_pytorch eval.py's filter_depth (confidence > 0.8, < 1 px and < 1 % against each pair.txt source, at
least N of its pair.txt sources agreeing: 3, more for a reference that is also another's source; the
reference's own depth, not the average); the confidence is idnrefine mvs's predictor's,
not a calibrated probability."""


def _json(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def build_sfm_cached(seq: Recording, names: list[str], refs: list[str], base: Path, ws_b: Path) -> dict:
    """(b): the SfM model every case stands on (poses, points for the pair checks and depth ranges) and the
    sparse workspace, built once into ``base``; its checks are recomputed (cheap)."""
    sfm = base / "sfm"
    timing_file = sfm / "timing.json"
    if not (sfm / "model" / "points3D.bin").is_file():
        sfm.mkdir(parents=True, exist_ok=True)
        timing_file.write_text(json.dumps(build_sfm(seq, names, sfm)))
    if not (ws_b / "sparse" / "points3D.bin").is_file():
        write_workspace(ws_b, seq, sfm / "model", names, {}, "geometric")
    return {**json.loads(timing_file.read_text()), **sfm_checks(seq, sfm / "model", refs)}


def build_stereo(seq: Recording, frames: list[str], refs: list[str], base: Path, ws_b: Path) -> dict:
    """SGBM maps for the references and for the source views idnrefine will check them against (a user's
    COLMAP would have maps for every image); cached in ``base/stereo``. References without a usable
    partner are dropped."""
    pycolmap = _colmap_quiet()
    folder = base / "stereo"
    info_file = folder / "info.json"
    if info_file.is_file():
        return json.loads(info_file.read_text())
    folder.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    rec = pycolmap.Reconstruction(str(base / "sfm" / "model"))
    sources = source_views(ws_b, refs)
    todo = list(dict.fromkeys(refs + [s for r in refs for s in sources[r]]))
    views = {}
    for n in todo:
        r = stereo_view(seq, frames, rec, n)
        views[n] = r["info"]
        if "filtered" in r:
            np.savez_compressed(folder / f"{Path(n).stem}.npz", filtered=r["filtered"], unfiltered=r["unfiltered"])
    kept = [n for n in refs if views[n].get("partner")]
    info = {"views": views, "sources": sources, "refs_kept": kept, "refs_dropped": [n for n in refs if n not in kept],
            "maps": [n for n in todo if views[n].get("partner")], "seconds": time.time() - t0}
    # the inputs' own coverage and Abs Rel against the sensor (reported, never used to choose)
    for key in ("filtered", "unfiltered"):
        rows = [depth_metrics(np.where(gt_mask(seq.gt(n)), load_stereo(base, n)[key], 0),
                              np.where(gt_mask(seq.gt(n)), seq.gt(n), 0)) for n in kept]
        info[f"refs_{key}"] = {"coverage": [r["completeness"] for r in rows], "abs_rel": [r["abs_rel"] for r in rows]}
    info_file.write_text(json.dumps(info, indent=1, default=_json))
    return info


def load_stereo(base: Path, name: str) -> dict:
    with np.load(base / "stereo" / f"{Path(name).stem}.npz") as z:
        return {k: z[k] for k in z.files}


def run_case(
    c: str, seq: Recording, refs: list[str], base: Path, ws_b: Path, build: dict, rebuild: bool
) -> dict | None:
    """Build case ``c``'s workspace (cached), run the CLI on it, score it with its peers."""
    if c == "f":
        return network_case(seq, refs, base, ws_b, rebuild)
    folder = base.parents[2] / "tum-frame" / "e" if c == "e" else base / c
    folder.mkdir(parents=True, exist_ok=True)
    out = folder / "out"
    if c == "b":
        ws, views = ws_b, refs
        run = cached_run(out, ["colmap", str(ws), "-o", str(out), "--device", "cpu", *target_flags(views)], views,
                         rebuild)
        scene = {v.name: v for v in _read_colmap(ws, views)}
        inputs = {n: CaseInput(scene[n].depth, scene[n].confidence, None) for n in views}
    elif c in ("a", "d"):
        st = build["stereo"]
        views = st["refs_kept"]
        if not views:
            print(f"({c}): no reference has a usable stereo partner; case left out")
            return None
        key, map_type = ("filtered", "geometric") if c == "a" else ("unfiltered", "photometric")
        ws = folder / "workspace"
        if rebuild or not (ws / "sparse" / "points3D.bin").is_file():
            maps = {n: load_stereo(base, n)[key] for n in st["maps"]}
            write_workspace(ws, seq, base / "sfm" / "model", sorted(p.name for p in (ws_b / "images").iterdir()),
                            maps, map_type)
        run = cached_run(out, ["colmap", str(ws), "-o", str(out), "--device", "cpu", *target_flags(views)], views,
                         rebuild)
        scene = {v.name: v for v in _read_colmap(ws, views)}
        inputs = {n: CaseInput(scene[n].depth, None, scene[n].normal) for n in views}
    elif c == "e":
        seq = TumFrame.read(TUM)
        ws, views = folder / "workspace", seq.names
        if rebuild or not (ws / "sparse" / "points3D.bin").is_file():
            build_tum(seq, ws)
        # the Kinect's depth, as its user runs it: a sensor's depth does not depend on the texture
        run = cached_run(out, ["colmap", str(ws), "-o", str(out), "--device", "cpu", "--depth-from", "sensor"], views,
                         rebuild)
        scene = {v.name: v for v in _read_colmap(ws, views)}
        inputs = {n: CaseInput(scene[n].depth, None, scene[n].normal) for n in views}
    else:  # (c): idnrefine mvs on the sparse workspace; its cached initial prediction is the peers' input
        from idnrefine.io.workspace import WorkspaceLayout

        views = refs
        run = cached_run(out, mvs_args(ws_b, out, views), views, rebuild)
        lay = WorkspaceLayout(out)
        preds = {n: lay.load_prediction(n) for n in views}
        inputs = {n: CaseInput(p["depth"], p["confidence"], p["normal"]) for n, p in preds.items()}
    return case_result(seq, views, inputs, out, run, folder / "previews")


def _read_colmap(ws: Path, views: list[str]):
    """The input maps exactly as idnrefine colmap reads them (defaults: ``--input auto``)."""
    from idnrefine.io.colmap import read_colmap

    return read_colmap(ws, images=views).views


def print_sfm(s: dict) -> None:
    print(f"SfM (pycolmap SIFT, sequential matching overlap {s['overlap']}, known poses fixed): {s['frames']} frames, "
          f"{s['points']} points; pose change {s['max_pose_change']:.1e}; reprojection error "
          f"{s['mean_reprojection_error_px']:.2f} px; track length {s['mean_track_length']:.2f}; points per view "
          f"mean {s['points_per_view_mean']:.0f} (min {s['points_per_view_min']}); references: points "
          f"{np.mean(s['refs_points']):.0f}, coverage {100 * np.nanmean(s['refs_coverage']):.2f} %, Abs Rel vs "
          f"sensor {np.nanmean(s['refs_abs_rel']):.3f} (per view {', '.join(f'{x:.3f}' for x in s['refs_abs_rel'])}); "
          f"{s['seconds_extract']:.0f} s features, {s['seconds_match']:.0f} s matching, "
          f"{s['seconds_triangulate']:.0f} s triangulation\n")


def _drop_reason(name: str, st: dict) -> str:
    tried = st["views"][name]["tried"]
    return f"{name} ({'SfM check failed' if tried else 'no rectifiable partner'})"


def print_stereo(st: dict) -> None:
    kept = st["refs_kept"]
    print(f"Stereo (SGBM, block {BLOCK}, disparities <= {MAX_DISPARITIES}): {len(kept)} of "
          f"{len(kept) + len(st['refs_dropped'])} references have a usable partner (dropped: "
          f"{', '.join(map(_drop_reason, st['refs_dropped'], [st] * len(st['refs_dropped']))) or 'none'}); "
          f"{len(st['maps'])} maps with the source views; "
          f"{st['seconds']:.0f} s")
    print("\n| reference | partner | baseline m | view ° | vertical | disparities | SfM ratio (pts) | epipolar px | "
          "rectified px | filtered cov / Abs Rel | unfiltered cov / Abs Rel |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for i, n in enumerate(kept):
        v = st["views"][n]
        f, u = st["refs_filtered"], st["refs_unfiltered"]
        print(f"| {n} | {v['partner']} | {v['baseline_m']:.3f} | {v['view_angle']:.1f} | {'y' if v['vertical'] else ''}"
              f" | {v['disparities'][0]}+{v['disparities'][1]} | {v['check']['median_ratio']:.3f} "
              f"({v['check']['points']}) | {v['epipolar_px']:.2f} | {v['rectified_px']:.2f} | "
              f"{100 * f['coverage'][i]:.1f} % / {f['abs_rel'][i]:.3f} | {100 * u['coverage'][i]:.1f} % / "
              f"{u['abs_rel'][i]:.3f} |")
    f, u = st["refs_filtered"], st["refs_unfiltered"]
    print(f"\nmean: filtered {100 * np.mean(f['coverage']):.1f} % at Abs Rel {np.mean(f['abs_rel']):.3f}; unfiltered "
          f"{100 * np.mean(u['coverage']):.1f} % at {np.mean(u['abs_rel']):.3f}\n")


# ============================================================ (f) network-style input, MVSNet layout


#: the maps of case (f) are 1/4 of the image, as MVSNet and MVSNet_pytorch write ``depth_est``: depth pixel
#: ``i`` lies on the ray through image pixel ``4 i`` (their ``K[:2] /= 4``), so they are the prediction's
#: every 4th pixel (no averaging across edges)
NET_STRIDE = 4
#: the field's standard filter, MVSNet_pytorch's ``eval.py`` ``filter_depth`` (CasMVSNet's and PatchmatchNet's
#: fusion are the same test): probability > 0.8, reprojection error < 1 px and relative depth difference < 0.01
#: against a source view; kept where at least ``FILTER_VIEWS`` sources agree (eval.py: 3 of its 10 sources;
#: here each reference has the 3 sources ``idnrefine mvs`` predicted it with, so 3 of 10 is 1 of 3; 2 and 3
#: are scored too)
FILTER_PROB, FILTER_PX, FILTER_REL, FILTER_VIEWS = 0.8, 1.0, 0.01, (1, 2, 3)


def net_id(name: str) -> int:
    """The MVSNet view id of a hololens frame: its number (``00008.png`` -> 8, written ``00000008``)."""
    return int(Path(name).stem)


def net_name(name: str) -> str:
    return f"{net_id(name):08d}.png"


def build_network(seq: Recording, mvs_out: Path, refs: list[str], ws: Path) -> dict:
    """Case (f)'s input: ``idnrefine mvs``'s cached prediction (depth, confidence) of the references
    and of the source views it predicted them with, at 1/4 resolution, written by ``idnrefine.io.mvsnet``.

    ``write_mvsnet`` writes ``depth_est/``, ``confidence/``, ``pair.txt`` (each reference's sources are its
    ``consistency_views``; a source's row: the references it serves, then their other sources) and cams at
    the maps' size; the cams are then rewritten at the image's size (``K`` as given) and ``images/`` holds the
    full-size frames (links), the layout MVSNet_pytorch and PatchmatchNet read (full-size cams and images,
    1/4 maps), so the reader's rescaling (``K[:2] *= 1/4``) is what puts the maps back on their rays. The
    confidence is the mvs predictor's, not a calibrated probability (see the docs)."""
    from idnrefine.io.mvsnet import cam_text, read_cam, write_mvsnet
    from idnrefine.io.workspace import WorkspaceLayout
    from idnrefine.records import View

    summary = json.loads((mvs_out / "summary.json").read_text())
    srcs = {r: list(summary["per_view"][r]["consistency_views"]) for r in refs}
    names = list(dict.fromkeys(refs + [s for r in refs for s in srcs[r]]))
    pairs: dict[str, list[str]] = {n: [] for n in names}
    for r in refs:
        pairs[r] += srcs[r]
        for s in srcs[r]:
            pairs[s] += [r] + [o for o in srcs[r] if o != s]
    pairs = {n: [x for x in dict.fromkeys(p) if x != n] for n, p in pairs.items()}
    lay = WorkspaceLayout(mvs_out)
    s = NET_STRIDE
    views = []
    for n in names:
        pred = lay.load_prediction(n)
        if pred is None:
            raise RuntimeError(f"case (f): no cached prediction of {n} in {mvs_out}")
        depth, conf = pred["depth"][::s, ::s], np.clip(pred["confidence"][::s, ::s], 0, 1)
        h, w = depth.shape
        Ks = seq.K.copy()
        Ks[:2] /= s
        small = cv2.resize(seq.image(n), (w, h), interpolation=cv2.INTER_AREA)  # replaced by the full image below
        views.append(View(name=net_name(n), image=small, K=Ks, cam_from_world=seq.cam_from_world[n], depth=depth,
                          confidence=conf, meta={"view_id": net_id(n)}))
    if ws.exists():
        shutil.rmtree(ws)
    write_mvsnet(views, ws, pairs={net_name(n): [net_name(x) for x in p] for n, p in pairs.items()})
    for n in names:
        i = net_id(n)
        cam = ws / "cams" / f"{i:08d}_cam.txt"
        T, _, line = read_cam(cam)
        cam.write_text(cam_text(T, seq.K, line))
        (ws / "images" / f"{i:08d}.jpg").unlink()
    link_images(seq, names, ws / "images")
    for n in names:
        (ws / "images" / n).rename(ws / "images" / net_name(n))
    info = {"views": len(names), "refs": len(refs), "stride": s, "map_size": [w, h], "image_size": list(seq.size()),
            "sources": {r: srcs[r] for r in refs}}
    (ws / "build.json").write_text(json.dumps(info, indent=1))
    return info


def _reproject(d_ref: np.ndarray, K_ref, T_ref, d_src: np.ndarray, K_src, T_src):
    """MVSNet_pytorch's ``reproject_with_depth``: the reference pixels through their depth into the source,
    the source's depth sampled there (bilinear), back into the reference: (depth, x, y) reprojected."""
    h, w = d_ref.shape
    x, y = np.meshgrid(np.arange(w), np.arange(h))
    pix = np.stack([x.ravel(), y.ravel(), np.ones(h * w)])
    xyz_ref = np.linalg.inv(K_ref) @ (pix * d_ref.ravel())
    rel = T_src @ np.linalg.inv(T_ref)
    xyz_src = rel[:3, :3] @ xyz_ref + rel[:3, 3:]
    k = K_src @ xyz_src
    with np.errstate(divide="ignore", invalid="ignore"):
        xs, ys = (k[0] / k[2]).reshape(h, w).astype(np.float32), (k[1] / k[2]).reshape(h, w).astype(np.float32)
    sampled = cv2.remap(d_src.astype(np.float32), xs, ys, interpolation=cv2.INTER_LINEAR)
    with np.errstate(divide="ignore", invalid="ignore"):  # pixels without depth give NaN: they fail the check
        xyz_s = np.linalg.inv(K_src) @ (np.stack([xs.ravel(), ys.ravel(), np.ones(h * w)]) * sampled.ravel())
        back = np.linalg.inv(rel)
        xyz_r = back[:3, :3] @ xyz_s + back[:3, 3:]
        k = K_ref @ xyz_r
        xr, yr = (k[0] / k[2]).reshape(h, w), (k[1] / k[2]).reshape(h, w)
    return xyz_r[2].reshape(h, w), xr, yr


def geometric_votes(ref, sources) -> np.ndarray:
    """How many source views pass MVSNet's check at each reference pixel (``check_geometric_consistency``)."""
    h, w = ref.depth.shape
    x, y = np.meshgrid(np.arange(w), np.arange(h))
    votes = np.zeros((h, w), np.int32)
    for src in sources:
        dr, xr, yr = _reproject(ref.depth, ref.K, ref.cam_from_world, src.depth, src.K, src.cam_from_world)
        with np.errstate(divide="ignore", invalid="ignore"):
            ok = (np.hypot(xr - x, yr - y) < FILTER_PX) & (np.abs(dr - ref.depth) / ref.depth < FILTER_REL)
        votes += np.nan_to_num(ok).astype(np.int32)
    return votes


def probability_filter(ref, votes: np.ndarray, min_views: int, prob: float = FILTER_PROB) -> np.ndarray:
    """The reference's depth where its probability > ``prob`` and ``min_views`` sources agree (0 elsewhere)."""
    conf = ref.confidence if ref.confidence is not None else np.ones_like(ref.depth)
    keep = (conf > prob) & (votes >= min_views) & valid(ref.depth)
    return np.where(keep, ref.depth, 0).astype(np.float32)


def upsample(m: np.ndarray | None, size: tuple[int, int], stride: int = NET_STRIDE) -> np.ndarray | None:
    """A 1/``stride`` map onto the image's pixels: image pixel ``x`` takes map pixel ``round(x / stride)``
    (the network grid: map pixel ``i`` is image pixel ``stride i``); nearest, so holes stay holes."""
    if m is None:
        return None
    w, h = size
    ys = np.clip(np.rint(np.arange(h) / stride).astype(int), 0, m.shape[0] - 1)
    xs = np.clip(np.rint(np.arange(w) / stride).astype(int), 0, m.shape[1] - 1)
    return m[ys][:, xs]


def score_network_view(seq: Recording, name: str, scene, refined, previews: Path | None) -> dict:
    """Every method on one reference of case (f): run on the 1/4 maps as read (``read_mvsnet``), each result
    brought to the image's pixels by :func:`upsample`, scored against the full-size sensor depth."""
    v = scene.view(net_name(name))
    by_name = {x.name: x for x in scene.views}
    sources = [by_name[s] for s in v.meta["pair_sources"]]
    image, gt, size = seq.image(name), seq.gt(name), seq.size()
    m = gt_mask(gt)
    gn = gt_normals_from_depth(np.where(m, gt, 0), seq.K)
    own = valid(upsample(v.depth, size))
    flat = textureless(image)
    t0 = time.time()
    votes = geometric_votes(v, sources)
    t_votes = time.time() - t0
    rows, depths = {}, {}

    def add(label, fn, extra=0.0):
        t0 = time.time()
        d, n, c = fn()
        seconds = time.time() - t0 + extra
        d = upsample(d, size)
        s = view_scores(d, gt, own, seq.K, normal=upsample(n, size), conf=upsample(c, size), gt_normal=gn,
                        flat=flat)
        s["seconds"] = seconds
        rows[label], depths[label] = s, d

    lo = valid(v.depth)
    add("input (network depth)", lambda: (v.depth, None, v.confidence))
    add("nearest fill of the network depth", lambda: (nearest_fill(v.depth), None, None))
    for k in FILTER_VIEWS:
        filt = probability_filter(v, votes, k)
        # the label names k only: a reference that is also another's source has more than 3 pair.txt sources
        add(f"prob > {FILTER_PROB} + geometric ≥ {k} sources (as is)", lambda f=filt: (f, None, None), t_votes)
        add(f"prob > {FILTER_PROB} + geometric ≥ {k} sources, nearest-filled",
            lambda f=filt: (nearest_fill(f), None, None), t_votes)
    kept: dict[str, np.ndarray] = {}
    add("guided filter (conf-normalised)", lambda: _kept(kept, "gf", confidence_filter(v.image, v.depth, lo)))
    add("guided filter, nearest-filled", lambda: (nearest_fill(kept["gf"]), None, None))
    add("FBS", lambda: (fbs_fill(v.image, v.depth), None, None))
    add("single-scale solver (paper-style)", lambda: _kept(kept, "ss", *single_scale(v.image, v.depth, v.K)))
    add("single-scale solver, nearest-filled", lambda: (nearest_fill(kept["ss"]), None, None))
    add("idnrefine", lambda: (refined.depth, refined.normal, refined.confidence))
    rows["idnrefine"]["seconds"] = math.nan  # filled in from the CLI's wall time
    if previews is not None:
        strip = {"input": depths["input (network depth)"], "nearest fill": depths["nearest fill of the network depth"],
                 "FBS": depths["FBS"], "idnrefine": depths["idnrefine"]}
        write_preview(previews / f"{Path(name).stem}.png", image, gt, strip)
    return rows


#: the predictor whose maps stand in for a network's output in case (f): pinned, so that (f)'s input does
#: not move with ``idnrefine mvs``'s default. The network preset was tuned on the plane sweep's maps;
#: on PatchMatch's (the default since 2026-12-21, 9x9 window) it gave tuning 0.058 / 0.962 against the
#: probability filter's 0.070 / 0.932, check 0.134 / 0.864 against 0.117 / 0.861 (benchmarks/README.md)
NETWORK_STAND_IN = "planesweep"
#: and its matching views, pinned for the same reason (``mvs``'s default went 3 -> 4 on 2026-12-22)
NETWORK_STAND_IN_MATCHING = 3


def network_case(seq: Recording, refs: list[str], base: Path, ws_b: Path, rebuild: bool) -> dict:
    """(f): ``idnrefine mvs``'s prediction with :data:`NETWORK_STAND_IN` (case (c)'s command otherwise) in
    the MVSNet layout, ``idnrefine refine`` on it, scored."""
    from idnrefine.io.mvsnet import read_mvsnet

    folder = base / "f"
    mvs_out = folder / "mvs"
    stand_in = ["--predictor", NETWORK_STAND_IN, "--matching-views", str(NETWORK_STAND_IN_MATCHING)]
    cached_run(mvs_out, [*mvs_args(ws_b, mvs_out, refs), *stand_in], refs, rebuild)
    ws, out = folder / "workspace", folder / "out"
    if rebuild or not (ws / "build.json").is_file():
        build_network(seq, mvs_out, refs, ws)
    targets = [f"{net_id(n):08d}" for n in refs]
    run = cached_run(out, ["refine", str(ws), "-o", str(out), "--device", "cpu", *target_flags(targets)], refs,
                     rebuild)
    scene = read_mvsnet(ws)
    refined = read_refined(out, [net_name(n) for n in refs])
    previews = folder / "previews"
    per_view = {n: score_network_view(seq, n, scene, refined[net_name(n)], previews) for n in refs}
    return {"views": refs, "methods": method_means(per_view, run), "per_view": per_view, "run": run,
            "previews": str(previews),
            "build": json.loads((ws / "build.json").read_text())}


if __name__ == "__main__":
    main()
