"""Shared fixtures. Append only: several areas use this file."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: real data lives beside the repo (``../shared/data``); a user's fresh clone has none
SHARED_DATA = Path(os.environ.get("IDNREFINE_SHARED_DATA", ROOT.parent / "shared" / "data"))


def shared_dataset(name: str) -> Path:
    """Path of a real dataset, or skip the test with a reason where it is absent."""
    path = SHARED_DATA / name
    if not path.is_dir():
        pytest.skip(f"real data {path} is absent (it lives in ../shared/data beside the repo)")
    return path


@pytest.fixture(scope="session")
def tum_frame() -> Path:
    return shared_dataset("tum-frame")


@pytest.fixture(scope="session")
def hololens() -> Path:
    return shared_dataset("hololens-000")


@pytest.fixture(scope="session")
def sacre_coeur() -> Path:
    return shared_dataset("sacre-coeur")


# ---------------------------------------------------------------------------- io (issue 3)

@pytest.fixture(scope="session")
def sacre_coeur_sparse(sacre_coeur: Path, tmp_path_factory) -> Path:
    """A real COLMAP dense-workspace-shaped folder built once per session from ``sacre-coeur``.

    The 10 photos are downscaled to at most 640 px, then pycolmap on the CPU: SIFT
    (3000 features, one SIMPLE_RADIAL camera per image) -> exhaustive matching -> incremental
    mapping (one model, seed 0) -> ``undistort_images``. Returns the undistorted workspace with
    ``images/``, ``sparse/`` (PINHOLE cameras) and ``stereo/{patch-match,fusion}.cfg`` (no depth
    maps: patch-match stereo needs CUDA). Measured on the 2-core dev machine: 5 s when idle,
    10-14 s while other tests share the cores; all 10 images registered, about 750 points
    (mean track length ~3.8, mean reprojection error ~0.3 px). Mapping is retried with seeds
    1-3 while fewer than 8 images register (see below).
    """
    import cv2
    import pycolmap

    root = tmp_path_factory.mktemp("sacre_coeur_sparse")
    raw = root / "raw"
    raw.mkdir()
    for p in sorted(sacre_coeur.glob("*.jpg")):
        im = cv2.imread(str(p), cv2.IMREAD_COLOR)
        s = 640.0 / max(im.shape[:2])
        if s < 1:
            im = cv2.resize(im, (round(im.shape[1] * s), round(im.shape[0] * s)), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(raw / p.name), im, [cv2.IMWRITE_JPEG_QUALITY, 95])
    db = root / "database.db"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.sift.max_num_features = 3000
    extraction.num_threads = 2
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "SIMPLE_RADIAL"
    pycolmap.extract_features(db, raw, camera_mode=pycolmap.CameraMode.PER_IMAGE, reader_options=reader,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = 2
    pycolmap.match_exhaustive(db, matching_options=matching, device=pycolmap.Device.cpu)
    # Incremental mapping is not reproducible across CPUs: the dev machine registers all 10
    # images with seed 0, CI's machine once registered 3 with the same seed and inputs (a
    # different initial pair). Try a few seeds and keep the most complete model, so the tests
    # below judge our reader, not one RANSAC draw.
    best = None
    for seed in range(4):
        mapping = pycolmap.IncrementalPipelineOptions()
        mapping.num_threads = 2
        mapping.multiple_models = False
        mapping.random_seed = seed
        models = pycolmap.incremental_mapping(db, raw, root / f"mapped{seed}", options=mapping)
        for r in models.values():
            if best is None or r.num_reg_images() > best.num_reg_images():
                best = r
        if best is not None and best.num_reg_images() >= 8:
            break
    if best is None or best.num_reg_images() < 3:
        pytest.fail("pycolmap reconstructed fewer than 3 images from sacre-coeur with seeds 0-3")
    model = root / "model"
    model.mkdir()
    best.write(model)
    ws = root / "workspace"
    pycolmap.undistort_images(ws, model, raw, output_type="COLMAP")
    return ws


@pytest.fixture
def synthetic_plane_scene():
    """Factory ``make(n_views=5, w=64, h=48, f=60.0) -> Scene``: a textured plane at world z = 4
    seen by cameras on a 0.6-radius circle around the origin, all looking at (0, 0, 4).

    Views carry exact ``depth`` (= ``gt_depth``), ``normal`` (camera frame, facing the camera),
    ``confidence`` = 1 and ``point_ids``; the Scene has 165 grid points on the plane with track
    length = n_views and error 0.5 px. Names ``000.png``, ``001.png``, ...
    """
    import numpy as np

    from idnrefine.records import Scene, View

    def look_at(center, target, up=(0.0, -1.0, 0.0)):
        z = np.asarray(target, float) - center
        z /= np.linalg.norm(z)
        x = np.cross(z, up)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        T = np.eye(4)
        T[:3, :3] = np.stack([x, y, z])
        T[:3, 3] = -T[:3, :3] @ center
        return T

    def make(n_views: int = 5, w: int = 64, h: int = 48, f: float = 60.0) -> Scene:
        K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
        tex = np.random.default_rng(0).integers(0, 255, (32, 32, 3)).astype(np.uint8)
        gx, gy = np.meshgrid(np.linspace(-1.5, 1.5, 15), np.linspace(-1.0, 1.0, 11))
        pts = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, 4.0)], 1)
        v, u = np.mgrid[0:h, 0:w]
        r = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # camera rays, r_z = 1
        views = []
        for i in range(n_views):
            a = 2 * np.pi * i / n_views
            c = np.array([0.6 * np.cos(a), 0.6 * np.sin(a), 0.0])
            T = look_at(c, (0.0, 0.0, 4.0))
            dw = r @ T[:3, :3]  # world directions of the rays (R^T r)
            t = (4.0 - c[2]) / dw[..., 2]
            Pw = c + t[..., None] * dw
            depth = t.astype(np.float32)  # r_z = 1, so the ray parameter is the camera z
            normal = np.broadcast_to(T[:3, :3] @ np.array([0.0, 0.0, -1.0]), (h, w, 3)).astype(np.float32).copy()
            img = tex[((Pw[..., 1] + 2) * 8).astype(int) % 32, ((Pw[..., 0] + 2) * 8).astype(int) % 32]
            views.append(View(name=f"{i:03d}.png", image=np.ascontiguousarray(img), K=K.copy(), cam_from_world=T,
                              depth=depth, normal=normal, confidence=np.ones((h, w), np.float32),
                              point_ids=np.arange(len(pts)), gt_depth=depth.copy()))
        return Scene(views=views, points=pts, point_errors=np.full(len(pts), 0.5),
                     point_track_lengths=np.full(len(pts), n_views, dtype=np.int64))

    return make


# ---------------------------------------------------------------------- pipeline (issue 4)

@pytest.fixture
def one_torch_thread():
    """Run a test with one torch thread: on 2 shared cores OpenMP threads spinning against other
    processes make the solver 5-10x slower than a single thread (measured)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def demo_workspace(tmp_path_factory):
    """The demo scene written once per session: ``(colmap workspace, ground-truth folder, DemoScene)``."""
    from idnrefine.demo.scene import write_demo

    return write_demo(tmp_path_factory.mktemp("demo"), seed=0)

# idle OpenMP threads sleep instead of spinning: on 2 shared cores spinning threads made the
# solver ~15x slower (28 s vs 1.7 s per demo view). Numerics are unchanged. Before torch loads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
