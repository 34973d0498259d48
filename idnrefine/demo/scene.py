"""A small self-made scene with exact ground truth: a textured planar room seen by a few cameras.

Everything is computed analytically from a seed (ray / rectangle intersection, no GL), so the demo
runs on a fresh machine without data in a few seconds:

- a room 4.4 m wide, 2.2 m high and 5 m deep (floor, ceiling, back wall, a textured left wall and a
  white-ish right wall), a box on the floor and a slanted panel;
- smooth procedural textures (two octaves of value noise on distinct base colours), except the
  right wall: almost white, as the textureless surfaces on which real MVS fails;
- ``num_views`` posed PINHOLE cameras looking into the room;
- exact depth and normals per view;
- "MVS-like" noisy input: 0.4 % depth noise, 1.5 % speckle outliers, random holes, a missing blob
  on the white wall and one coherent wrong-depth blob per view (a mismatched patch), with normals
  a few degrees off (random where the depth is an outlier);
- sparse points with tracks, sampled on the visible surfaces.

:func:`write_demo` stores it as a COLMAP dense workspace (``images/``, ``sparse/`` with PINHOLE
cameras and points, ``stereo/{depth,normal}_maps/*.geometric.bin``) plus the ground truth in our
posed ``idn`` layout.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from idnrefine.geometry import camera_to_world, world_to_camera
from idnrefine.records import Scene, View


@dataclass
class Quad:
    """A textured rectangle ``o + s e1 + t e2``, ``s, t`` in [0, 1] (``e1 ⟂ e2``)."""

    origin: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    base: tuple[float, float, float]
    contrast: float = 35.0
    name: str = ""

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.e1, self.e2)
        return n / np.linalg.norm(n)


def _box(lo: np.ndarray, hi: np.ndarray, base, name: str) -> list[Quad]:
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    dx, dy, dz = np.array([x1 - x0, 0, 0.0]), np.array([0, y1 - y0, 0.0]), np.array([0, 0, z1 - z0])
    return [
        Quad(np.array([x0, y0, z0]), dx, dy, base, name=f"{name}-front"),
        Quad(np.array([x0, y0, z1]), dx, dy, base, name=f"{name}-back"),
        Quad(np.array([x0, y0, z0]), dz, dy, base, name=f"{name}-left"),
        Quad(np.array([x1, y0, z0]), dz, dy, base, name=f"{name}-right"),
        Quad(np.array([x0, y0, z0]), dx, dz, base, name=f"{name}-top"),
    ]


def room() -> list[Quad]:
    """The scene's rectangles (world frame: x right, y down, z into the room; metres)."""
    W, top, floor, depth = 2.2, -1.2, 1.0, 5.0
    quads = [
        Quad(
            np.array([-W, floor, -1.0]),
            np.array([2 * W, 0, 0.0]),
            np.array([0, 0, depth + 1.0]),
            (150, 110, 80),
            name="floor",
        ),
        Quad(
            np.array([-W, top, -1.0]),
            np.array([2 * W, 0, 0.0]),
            np.array([0, 0, depth + 1.0]),
            (190, 190, 170),
            name="ceiling",
        ),
        Quad(
            np.array([-W, top, depth]),
            np.array([2 * W, 0, 0.0]),
            np.array([0, floor - top, 0.0]),
            (90, 130, 170),
            name="back",
        ),
        Quad(
            np.array([-W, top, -1.0]),
            np.array([0, 0, depth + 1.0]),
            np.array([0, floor - top, 0.0]),
            (170, 90, 90),
            name="left",
        ),
        Quad(
            np.array([W, top, -1.0]),
            np.array([0, 0, depth + 1.0]),
            np.array([0, floor - top, 0.0]),
            (236, 236, 230),
            contrast=3.0,
            name="right",
        ),
        Quad(
            np.array([0.3, floor, 2.3]), np.array([1.3, 0, 0.0]), np.array([0, -0.9, 1.0]), (90, 160, 90), name="panel"
        ),
    ]
    quads += _box(np.array([-1.3, 0.25, 2.5]), np.array([-0.35, floor, 3.3]), (200, 170, 60), "box")
    return quads


def _value_noise(s: np.ndarray, t: np.ndarray, table: np.ndarray, cell: float) -> np.ndarray:
    """Bilinear value noise in [-1, 1] from a periodic random table."""
    n = table.shape[0]
    x, y = s / cell, t / cell
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)  # smoothstep: no creases
    i0, j0 = x0.astype(np.int64) % n, y0.astype(np.int64) % n
    i1, j1 = (i0 + 1) % n, (j0 + 1) % n
    a = table[i0, j0] * (1 - fx) + table[i1, j0] * fx
    b = table[i0, j1] * (1 - fx) + table[i1, j1] * fx
    return a * (1 - fy) + b * fy


def look_at(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    """World-to-camera 4x4 for a camera at ``centre`` looking at ``target`` (image y = world y)."""
    z = target - centre
    z = z / np.linalg.norm(z)
    x = np.cross(np.array([0.0, 1.0, 0.0]), z)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z])
    T[:3, 3] = -T[:3, :3] @ centre
    return T


def render(
    quads: list[Quad], K: np.ndarray, cam_from_world: np.ndarray, h: int, w: int, tables: list[list[np.ndarray]]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Ray-cast the quads.

    Returns:
        image ``(H, W, 3)`` uint8, depth ``(H, W)`` float32, normal ``(H, W, 3)`` float32 (camera
        frame, facing the camera), and the index of the hit quad ``(H, W)`` (-1 = none).
    """
    R, tr = cam_from_world[:3, :3], cam_from_world[:3, 3]
    C = -R.T @ tr
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    r_cam = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])  # z = 1
    r_w = (R.T @ r_cam).T  # (M, 3); P = C + t r_w has camera depth t
    best = np.full(u.size, np.inf)
    hit = np.full(u.size, -1, dtype=np.int64)
    st = np.zeros((u.size, 2))
    for qi, q in enumerate(quads):
        n = q.normal
        den = r_w @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((q.origin - C) @ n) / den
        P = C + t[:, None] * r_w
        rel = P - q.origin
        s_ = rel @ q.e1 / (q.e1 @ q.e1)
        t_ = rel @ q.e2 / (q.e2 @ q.e2)
        ok = np.isfinite(t) & (t > 1e-6) & (s_ >= 0) & (s_ <= 1) & (t_ >= 0) & (t_ <= 1) & (t < best)
        best = np.where(ok, t, best)
        hit = np.where(ok, qi, hit)
        st[ok] = np.stack([s_[ok] * np.linalg.norm(q.e1), t_[ok] * np.linalg.norm(q.e2)], 1)
    depth = np.where(hit >= 0, best, 0.0)
    image = np.zeros((u.size, 3))
    normal = np.zeros((u.size, 3))
    for qi, q in enumerate(quads):
        m = hit == qi
        if not m.any():
            continue
        s, t = st[m, 0], st[m, 1]
        tab = tables[qi]
        g = 0.7 * _value_noise(s, t, tab[0], 0.12) + 0.3 * _value_noise(s, t, tab[1], 0.035)
        col = np.array(q.base)[None] + q.contrast * g[:, None] * np.array([1.0, 0.9, 0.8])[None]
        col += 0.3 * q.contrast * _value_noise(s, t, tab[2], 0.07)[:, None] * np.array([0.5, -0.3, 0.4])[None]
        image[m] = col
        nc = R @ q.normal
        normal[m] = nc
    # face the camera
    flip = (normal * r_cam.T).sum(1) > 0
    normal[flip] *= -1
    image = np.clip(np.round(image), 0, 255).astype(np.uint8).reshape(h, w, 3)
    return (
        image,
        depth.reshape(h, w).astype(np.float32),
        normal.reshape(h, w, 3).astype(np.float32),
        hit.reshape(h, w),
    )


def _blob(h: int, w: int, cy: float, cx: float, ry: float, rx: float) -> np.ndarray:
    v, u = np.mgrid[0:h, 0:w]
    return ((v - cy) / ry) ** 2 + ((u - cx) / rx) ** 2 <= 1.0


@dataclass
class DemoScene:
    """The demo's views (with ``gt_depth`` and the noisy ``depth``/``normal``) and sparse points.

    Attributes:
        scene: views carry ``image``, ``K``, ``cam_from_world``, ``depth`` and ``normal`` (noisy
            input), ``gt_depth``, ``meta["gt_normal"]`` is not stored (see ``gt_normals``).
        gt_normals: exact normals per view name, ``(H, W, 3)``.
        observations: per view name, ``(M, 3)`` rows ``(point index, u, v)`` of the sparse points
            it observes (pixel centres at integers).
        outlier_masks: per view name, the injected wrong-depth blob ``(H, W)`` bool.
    """

    scene: Scene
    gt_normals: dict[str, np.ndarray] = field(default_factory=dict)
    observations: dict[str, np.ndarray] = field(default_factory=dict)
    outlier_masks: dict[str, np.ndarray] = field(default_factory=dict)


def make_demo_scene(
    seed: int = 0, *, num_views: int = 5, width: int = 320, height: int = 240, num_points: int = 400
) -> DemoScene:
    """Build the demo scene deterministically from ``seed`` (numpy only; about a second)."""
    rng = np.random.default_rng(seed)
    quads = room()
    tables = [[rng.uniform(-1, 1, (64, 64)) for _ in range(3)] for _ in quads]
    f = 0.8 * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    views: list[View] = []
    demo = DemoScene(scene=Scene(views=views, meta={"source": "demo", "seed": seed}))
    for i in range(num_views):
        a = (i - (num_views - 1) / 2) / max(num_views - 1, 1)  # -0.5 .. 0.5
        centre = np.array([1.4 * a, -0.15 + 0.1 * np.cos(3 * a), 0.2 + 0.3 * abs(a)]) + rng.normal(0, 0.02, 3)
        target = np.array([0.3 * a, 0.35, 4.0])
        T = look_at(centre, target)
        img, depth, normal, hit = render(quads, K, T, height, width, tables)
        name = f"view_{i:03d}.png"

        # MVS-like input
        noisy = depth * (1.0 + 0.004 * rng.standard_normal(depth.shape)).astype(np.float32)
        keep = depth > 0
        white = hit == [q.name for q in quads].index("right")
        ys, xs = np.nonzero(white)
        if ys.size:
            # a large failure on the textureless wall, as real MVS leaves
            j = rng.integers(ys.size)
            keep &= ~_blob(height, width, ys[j], xs[j], 0.18 * height, 0.1 * width)
            keep &= ~(white & (rng.random(depth.shape) < 0.5))
        for _ in range(6):
            keep &= ~_blob(
                height, width, rng.uniform(0, height), rng.uniform(0, width), rng.uniform(3, 12), rng.uniform(3, 12)
            )
        speckle = rng.random(depth.shape) < 0.015
        noisy = np.where(speckle, depth * rng.uniform(0.6, 1.6, depth.shape), noisy).astype(np.float32)
        # one coherent wrong patch (a mismatch): 12 % too far or too near
        blob = _blob(height, width, rng.uniform(0.3, 0.7) * height, rng.uniform(0.3, 0.7) * width, 14, 18) & keep
        noisy = np.where(blob, depth * (1.12 if i % 2 == 0 else 0.88), noisy).astype(np.float32)
        noisy = np.where(keep, noisy, 0.0).astype(np.float32)
        # normals as MVS gives them: a few degrees off where the depth is right, garbage where not
        nn = normal + 0.06 * rng.standard_normal(normal.shape).astype(np.float32)
        bad = speckle | blob
        junk = rng.standard_normal(normal.shape).astype(np.float32)
        nn = np.where(bad[..., None], junk, nn)
        nn /= np.maximum(np.linalg.norm(nn, axis=-1, keepdims=True), 1e-6)
        r = (
            np.stack([*np.meshgrid(np.arange(width), np.arange(height)), np.ones((height, width))], -1)
            @ np.linalg.inv(K).T
        )
        nn = np.where(((nn * r).sum(-1) > 0)[..., None], -nn, nn)
        nn = np.where(keep[..., None], nn, 0.0).astype(np.float32)

        views.append(
            View(
                name=name,
                image=img,
                K=K.copy(),
                cam_from_world=T,
                depth=noisy,
                normal=nn,
                gt_depth=depth,
                meta={"input": "dense", "source": "demo"},
            )
        )
        demo.gt_normals[name] = normal
        demo.outlier_masks[name] = blob

    # sparse points: sampled on what the views see, tracked where they are visible (exact depth test)
    pts = []
    per_view = max(num_points // num_views, 1)
    for v in views:
        assert v.gt_depth is not None  # set above for every demo view
        ys, xs = np.nonzero(v.gt_depth > 0)
        sel = rng.choice(ys.size, size=min(per_view, ys.size), replace=False)
        u, vv = xs[sel].astype(np.float64), ys[sel].astype(np.float64)
        u, vv = u + rng.uniform(-0.5, 0.5, u.size), vv + rng.uniform(-0.5, 0.5, u.size)
        # depth at the sub-pixel point: ray-cast is exact per plane, use the nearest pixel's plane
        d = v.gt_depth[ys[sel], xs[sel]].astype(np.float64)
        n = demo.gt_normals[v.name][ys[sel], xs[sel]].astype(np.float64)
        Kinv = np.linalg.inv(v.K)
        r0 = (Kinv @ np.stack([xs[sel], ys[sel], np.ones(u.size)])).T
        r1 = (Kinv @ np.stack([u, vv, np.ones(u.size)])).T
        d1 = d * (n * r0).sum(1) / (n * r1).sum(1)
        Pc = r1 * d1[:, None]
        Pw = camera_to_world(Pc, v.cam_from_world)
        pts.append(Pw)
    P = np.concatenate(pts)
    obs: dict[str, np.ndarray] = {}  # every view's entry is set below
    tracks = np.zeros(len(P), dtype=np.int64)
    for v in views:
        assert v.gt_depth is not None
        Pc = world_to_camera(P, v.cam_from_world)
        z = Pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (v.K @ Pc.T).T
            u, vv = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
        ui = np.round(np.nan_to_num(u, nan=-1, posinf=-1, neginf=-1)).astype(np.int64)
        vi = np.round(np.nan_to_num(vv, nan=-1, posinf=-1, neginf=-1)).astype(np.int64)
        inside = (z > 0) & (ui >= 0) & (ui < v.width) & (vi >= 0) & (vi < v.height)
        gd = np.zeros(len(P))
        gd[inside] = v.gt_depth[vi[inside], ui[inside]]
        vis = inside & (gd > 0) & (np.abs(z - gd) < 0.01 * z)
        tracks += vis
        obs[v.name] = np.stack([np.nonzero(vis)[0], u[vis], vv[vis]], 1)
    good = tracks >= 2
    remap = -np.ones(len(P), dtype=np.int64)
    remap[good] = np.arange(good.sum())
    demo.scene.points = P[good]
    demo.scene.point_track_lengths = tracks[good]
    demo.scene.point_errors = np.zeros(int(good.sum()))
    for v in views:
        o = obs[v.name]
        o = o[good[o[:, 0].astype(np.int64)]]
        o[:, 0] = remap[o[:, 0].astype(np.int64)]
        demo.observations[v.name] = o
        v.point_ids = np.unique(o[:, 0].astype(np.int64))
    return demo


def _write_sparse(demo: DemoScene, folder: Path) -> None:
    """COLMAP sparse model with PINHOLE cameras, poses and the sparse points (pycolmap)."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    v0 = demo.scene.views[0]
    fx, fy, cx, cy = v0.K[0, 0], v0.K[1, 1], v0.K[0, 2], v0.K[1, 2]
    cam = pycolmap.Camera(model="PINHOLE", width=v0.width, height=v0.height, params=[fx, fy, cx, cy], camera_id=1)
    rec.add_camera_with_trivial_rig(cam)
    # point index -> [(image_id, point2D_idx)]
    elements: dict[int, list[tuple[int, int]]] = {}
    for i, v in enumerate(demo.scene.views):
        o = demo.observations[v.name]
        # COLMAP keypoints put pixel centres at +0.5
        im = pycolmap.Image(name=v.name, keypoints=o[:, 1:3] + 0.5, camera_id=1, image_id=i + 1)
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(v.cam_from_world[:3, :4]))
        for k, p in enumerate(o[:, 0].astype(np.int64)):
            elements.setdefault(int(p), []).append((i + 1, k))
    points = demo.scene.points
    assert points is not None  # make_demo_scene always sets them
    for p, els in sorted(elements.items()):
        track = pycolmap.Track()
        for image_id, k in els:
            track.add_element(image_id, k)
        rec.add_point3D(points[p], track, np.array([128, 128, 128], dtype=np.uint8))
    folder.mkdir(parents=True, exist_ok=True)
    rec.write_binary(str(folder))


def write_demo(root: str | Path, seed: int = 0, **kwargs) -> tuple[Path, Path, DemoScene]:
    """Write the demo scene under ``root``.

    Returns:
        ``(workspace, ground_truth, demo)``: ``root/colmap`` (a COLMAP dense workspace with noisy
        geometric maps) and ``root/ground-truth`` (our posed ``idn`` layout with exact depth).
    """
    import cv2

    from idnrefine.errors import IdnError
    from idnrefine.io import colmap_dense
    from idnrefine.io.atomic import write_bytes_atomic
    from idnrefine.io.posed import write_idn_folder

    root = Path(root)
    demo = make_demo_scene(seed, **kwargs)
    ws = root / "colmap"
    for v in demo.scene.views:
        assert v.depth is not None and v.normal is not None  # the demo's views carry noisy maps

        # encoded in memory and written by Python: cv2.imwrite returns False on a full disk and
        # would leave a truncated image to be renamed into place
        ok, png = cv2.imencode(Path(v.name).suffix or ".png", np.ascontiguousarray(v.image[..., ::-1]))
        if not ok:
            raise IdnError("image encoding failed", ws / "images" / v.name)
        write_bytes_atomic(ws / "images" / v.name, png.tobytes())
        colmap_dense.write_array(ws / "stereo" / "depth_maps" / f"{v.name}.geometric.bin", v.depth)
        colmap_dense.write_array(ws / "stereo" / "normal_maps" / f"{v.name}.geometric.bin", v.normal)
    _write_sparse(demo, ws / "sparse")
    gt_views = [
        View(
            name=v.name,
            image=v.image,
            K=v.K,
            cam_from_world=v.cam_from_world,
            depth=v.gt_depth,
            normal=demo.gt_normals[v.name],
            gt_depth=v.gt_depth,
            meta={"source": "demo"},
        )
        for v in demo.scene.views
    ]
    gt = root / "ground-truth"
    write_idn_folder(gt, gt_views, depth_scale=1000)
    return ws, gt, demo
