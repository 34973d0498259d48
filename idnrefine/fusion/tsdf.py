"""TSDF fusion of refined depth maps into a mesh (open3d's tensor ``VoxelBlockGrid``).

open3d 0.20's legacy ``ScalableTSDFVolume`` silently returns an empty mesh, so the tensor API is
used. It has no per-pixel weights: confidence acts as a threshold (pixels below
``min_confidence`` are not integrated).

Scale. COLMAP scenes have arbitrary units, so every length is chosen from the data:

- voxel size = ``voxel_pixels`` (2) times the pixel footprint at the median depth,
  ``median(depth) / f``: finer voxels than the pixels leave holes between rays, coarser ones blur;
  it is kept above ``extent / 2048`` (``extent`` from the sparse points or the camera centres and
  depths) so that memory stays bounded;
- truncation = ``trunc_voxels`` (5) voxels: a few times the depth noise of refined maps;
- maximum depth = 1.05 x the 99th percentile of the valid depths (drops far-away fill, e.g. sky).

Memory. Before open3d is called, :func:`estimate_block_bytes` estimates the voxel blocks the
integration will allocate; a voxel size that would take more than :data:`MEMORY_SHARE` of the
available memory is refused with the smallest voxel size that fits (open3d itself would grow its
hash map until the process is killed or crashes: ``--voxel-size 1e-6`` segfaulted after 71 s).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from idnrefine.errors import IdnError
from idnrefine.geometry import camera_to_world, unproject_pixels
from idnrefine.io.atomic import atomic_path, write_text_atomic
from idnrefine.options import FusionOptions, with_overrides
from idnrefine.records import Scene

Progress = Callable[[str, int, int], None]

#: voxels along a block's edge (``VoxelBlockGrid(block_resolution=...)``)
BLOCK_RESOLUTION = 16
#: bytes of one voxel block as :func:`fuse_scene` builds it: 16^3 voxels x (tsdf 4 B + weight 4 B +
#: colour 3 x 4 B) = 80 KiB (open3d's hash map adds a few per cent)
BLOCK_BYTES = BLOCK_RESOLUTION**3 * (4 + 4 + 3 * 4)
#: share of the available memory the voxel blocks may take (the mesh extraction needs the rest)
MEMORY_SHARE = 0.8
#: pixels sampled per view for the estimate (a grid; the estimate needs areas, not detail)
ESTIMATE_SAMPLES = 4096


@dataclass
class FusionParams:
    """Resolved fusion parameters (in scene units)."""

    voxel_size: float
    trunc_voxels: float
    max_depth: float
    min_confidence: float
    weight_threshold: float
    device: str


def _valid_depths(scene: Scene, min_confidence: float) -> np.ndarray:
    vals = []
    for v in scene.views:
        if v.depth is None:
            continue
        m = np.isfinite(v.depth) & (v.depth > 0)
        if v.confidence is not None:
            m &= v.confidence >= min_confidence
        d = v.depth[m]
        if d.size > 20000:  # a fixed subsample keeps percentiles cheap on big maps
            d = d[:: d.size // 20000]
        vals.append(d)
    return np.concatenate(vals) if vals else np.zeros(0, np.float32)


def choose_params(scene: Scene, options: FusionOptions | None = None, **overrides: Any) -> FusionParams:
    """Fusion parameters from the scene's own scale (see the module docstring).

    ``options`` (:class:`~idnrefine.options.FusionOptions`) or any of its fields by name.
    """
    o = with_overrides(options, FusionOptions, overrides).check()
    voxel_size, trunc_voxels, max_depth = o.voxel_size, o.trunc_voxels, o.max_depth
    min_confidence, voxel_pixels, device = o.min_confidence, o.voxel_pixels, o.device
    d = _valid_depths(scene, min_confidence)
    if d.size == 0:
        raise IdnError("no valid depth to fuse (every pixel missing or below --min-confidence)", scene.root)
    med = float(np.median(d))
    if voxel_size is None:
        f = float(np.median([math.sqrt(v.K[0, 0] * v.K[1, 1]) for v in scene.views]))
        voxel_size = voxel_pixels * med / f
        if scene.points is not None and len(scene.points) > 3:
            lo, hi = np.percentile(scene.points, [2, 98], axis=0)
            extent = float(np.linalg.norm(hi - lo))
        else:
            c = np.stack([v.center for v in scene.views])
            extent = float(np.linalg.norm(c.max(0) - c.min(0))) + 2.0 * float(np.percentile(d, 95))
        voxel_size = max(voxel_size, extent / 2048.0)
    if voxel_size <= 0 or not math.isfinite(voxel_size):
        raise IdnError(f"voxel size must be positive, got {voxel_size}")
    if max_depth is None:
        max_depth = 1.05 * float(np.percentile(d, 99))
    n = len(scene.views)
    dev = _device(device)
    _check_memory(scene, float(voxel_size), float(trunc_voxels), float(max_depth), float(min_confidence), dev)
    # a surface seen by one view only is noise-prone; ask for two where there are two
    weight = 1.5 if n >= 2 else 0.5
    return FusionParams(float(voxel_size), float(trunc_voxels), float(max_depth), float(min_confidence), weight, dev)


def surface_area(scene: Scene, max_depth: float, min_confidence: float) -> float:
    """The area of the surface the views see together (scene units squared), from a pixel grid.

    A pixel at depth ``d`` covers ``d^2 / (fx fy) / cos`` of surface (``cos``: its normal against
    its ray, where the view has normals; at least 0.2). Summed over the views this counts a surface
    once per view that sees it, so the sum is scaled by the views' overlap: the share of distinct
    cells among the cells each view's samples occupy, on a grid a few sample spacings wide (as
    fine as the samples allow, so that a view's samples fill the cells they touch).
    """
    per_view = max(256, min(ESTIMATE_SAMPLES, 2_000_000 // max(1, len(scene.views))))
    points, areas = [], []
    for v in scene.views:
        if v.depth is None:
            continue
        h, w = v.depth.shape
        step = max(1, int(math.sqrt(h * w / per_view)))
        vv, uu = np.mgrid[0:h:step, 0:w:step]
        d = np.asarray(v.depth, np.float64)[vv, uu]
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(d) & (d > 0) & (d <= max_depth)
            if v.confidence is not None and min_confidence > 0:
                ok &= np.asarray(v.confidence)[vv, uu] >= min_confidence
        if not ok.any():
            continue
        K = np.asarray(v.K, np.float64)
        Pc = unproject_pixels(uu[ok], vv[ok], d[ok], K)
        a = d[ok] ** 2 / (K[0, 0] * K[1, 1]) * step**2
        if v.normal is not None:
            n = np.asarray(v.normal, np.float64)[vv, uu][ok]
            ray = Pc / np.maximum(np.linalg.norm(Pc, axis=1, keepdims=True), 1e-300)
            cos = np.abs(np.sum(n * ray, axis=1))
            a = a / np.clip(np.where(np.isfinite(cos), cos, 1.0), 0.2, 1.0)
        points.append(camera_to_world(Pc, v.cam_from_world))
        areas.append(a)
    if not points:
        return 0.0
    total = float(sum(a.sum() for a in areas))
    cell = 4.0 * float(np.median(np.sqrt(np.concatenate(areas))))  # ~4 sample spacings
    if not (cell > 0 and math.isfinite(cell)):
        return total
    keys = [_cell_keys(P, cell) for P in points]
    occupied = sum(len(k) for k in keys)
    distinct = len(np.unique(np.concatenate(keys)))
    return total * distinct / max(occupied, 1)


def _cell_keys(P: np.ndarray, cell: float) -> np.ndarray:
    """The distinct grid cells of side ``cell`` that the points ``(N, 3)`` fall in, one int64 key each."""
    c = np.floor(P / cell).astype(np.int64)
    # a hash of the three cell indices: collisions (2^-64 per pair) cannot matter to an estimate
    k = c[:, 0] * np.int64(73856093) ^ c[:, 1] * np.int64(19349663) ^ c[:, 2] * np.int64(83492791)
    return np.unique(k)


def estimate_block_bytes(area: float, voxel_size: float, trunc_voxels: float) -> float:
    """Bytes of the voxel blocks that integrating a surface of ``area`` allocates.

    Integration activates every block within the truncation band of each measured point (open3d's
    ``compute_unique_block_coordinates``): the surface crosses ``area / (16 voxel)^2`` block faces,
    and the band, ``2 trunc_voxels`` voxels thick, spans ``2 trunc_voxels / 16 + 1`` blocks along
    the normal. Each block is :data:`BLOCK_BYTES`.
    """
    side = BLOCK_RESOLUTION * voxel_size
    blocks = area / side**2 * (2.0 * trunc_voxels / BLOCK_RESOLUTION + 1.0)
    return blocks * BLOCK_BYTES


def _available_bytes(device: str) -> float:
    if device.startswith("CUDA"):
        try:
            import torch

            if torch.cuda.is_available():
                return float(torch.cuda.mem_get_info()[0])
        except Exception:  # torch without CUDA: judge by the host's memory
            pass
    import psutil

    return float(psutil.virtual_memory().available)


def _check_memory(
    scene: Scene, voxel_size: float, trunc_voxels: float, max_depth: float, min_confidence: float, device: str
) -> None:
    """Refuse a voxel size whose blocks would not fit (module docstring), naming one that does."""
    area = surface_area(scene, max_depth, min_confidence)
    need = estimate_block_bytes(area, voxel_size, trunc_voxels)
    available = _available_bytes(device)
    if need <= MEMORY_SHARE * available:
        return
    fits = voxel_size * math.sqrt(need / (MEMORY_SHARE * available))  # the blocks scale as 1 / voxel^2
    unit = 10.0 ** (math.floor(math.log10(fits)) - 1)
    fits = math.ceil(fits / unit) * unit  # two significant digits, rounded up
    raise IdnError(
        f"--voxel-size {voxel_size:g} would need about {need / 1e9:.3g} GB of voxel blocks "
        f"(available {available / 1e9:.3g} GB); use --voxel-size >= {fits:.2g}",
        scene.root,
    )


def _device(device: str) -> str:
    import open3d.core as o3c

    if device == "auto":
        return "CUDA:0" if o3c.cuda.is_available() else "CPU:0"
    if device == "cuda":
        if not o3c.cuda.is_available():
            raise IdnError("--device cuda: this open3d build has no CUDA (open3d-cpu); use --device cpu")
        return "CUDA:0"
    if device == "cpu":
        return "CPU:0"
    raise IdnError(f"unknown device {device!r} (expected auto, cpu or cuda)")


def _initial_blocks(pixels: int, device: str) -> int:
    """Initial hash-map capacity in 16^3-voxel blocks (each ~80 KB with colour).

    On CPU open3d rehashes as blocks are activated (checked with 0.20: capacity 100 grew to the
    352 blocks one view needed, same mesh), so a small start suffices: the old ``pixels // 32``
    reserved 6.9 GB for 10 photos of 640 px and spent ~60 s zeroing it. A CUDA hash map is not
    assumed to grow: it keeps the generous estimate.
    """
    if device.startswith("CPU"):
        return 4096
    return int(min(max(20000, pixels // 32), 400000))


def fuse_scene(
    scene: Scene, options: FusionOptions | None = None, *, progress: Progress | None = None, **overrides: Any
) -> tuple[Any, Any, FusionParams]:
    """Integrate every view's depth (and colour) into a TSDF and extract a mesh and a point cloud.

    Args:
        scene: views with ``depth`` (``confidence`` optional), ``image``, ``K``, ``cam_from_world``.
        options, overrides: :class:`~idnrefine.options.FusionOptions` (as :func:`choose_params`).
        progress: ``progress("fuse", done, total)``.
    Returns:
        ``(mesh, cloud, params)``: open3d legacy ``TriangleMesh``, ``PointCloud`` and the resolved
        :class:`FusionParams`.
    """
    import open3d as o3d
    import open3d.core as o3c

    p = choose_params(scene, options, **overrides)
    dev = o3c.Device(p.device)
    cpu = o3c.Device("CPU:0")  # the intrinsics and poses stay on the host
    pixels = sum(v.height * v.width for v in scene.views)
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=(o3c.SizeVector([1]), o3c.SizeVector([1]), o3c.SizeVector([3])),
        voxel_size=p.voxel_size,
        block_resolution=BLOCK_RESOLUTION,
        block_count=_initial_blocks(pixels, p.device),
        device=dev,
    )
    n = len(scene.views)
    for i, v in enumerate(scene.views):
        if v.depth is None:
            continue
        d = np.where(np.isfinite(v.depth) & (v.depth > 0), v.depth, 0).astype(np.float32)
        if v.confidence is not None and p.min_confidence > 0:
            d = np.where(v.confidence >= p.min_confidence, d, 0).astype(np.float32)
        if not (d > 0).any():
            continue
        depth = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(d), dtype=o3c.float32, device=dev))
        rgb = np.ascontiguousarray(v.image.astype(np.float32) / 255.0)
        color = o3d.t.geometry.Image(o3c.Tensor(rgb, dtype=o3c.float32, device=dev))
        K = o3c.Tensor(np.asarray(v.K, dtype=np.float64), dtype=o3c.float64, device=cpu)
        T = o3c.Tensor(np.asarray(v.cam_from_world, dtype=np.float64), dtype=o3c.float64, device=cpu)
        blocks = vbg.compute_unique_block_coordinates(depth, K, T, 1.0, p.max_depth, p.trunc_voxels)
        vbg.integrate(blocks, depth, color, K, T, 1.0, p.max_depth, p.trunc_voxels)
        if progress:
            progress("fuse", i + 1, n)
    mesh = vbg.extract_triangle_mesh(weight_threshold=p.weight_threshold).to_legacy()
    cloud = vbg.extract_point_cloud(weight_threshold=p.weight_threshold).to_legacy()
    return mesh, cloud, p


def fuse_workspace(
    root: str | Path,
    mesh_path: str | Path,
    options: FusionOptions | None = None,
    *,
    points_path: str | Path | None = None,
    images: list[str] | None = None,
    progress: Progress | None = None,
    **overrides: Any,
) -> dict:
    """Fuse an output workspace of ours into a mesh (PLY, atomic) and a JSON summary beside it.

    Args:
        root: an output workspace (``read_output_workspace``).
        mesh_path: where to write the mesh (``.ply``); the summary goes to ``mesh_path.with_suffix(".json")``.
        points_path: optionally also write the fused point cloud there.
        options, overrides: :class:`~idnrefine.options.FusionOptions` (see :func:`choose_params`).
    Returns:
        the summary: vertices, triangles, bounds, parameters, seconds.
    """
    import open3d as o3d

    from idnrefine.io.workspace import read_output_workspace

    t0 = time.perf_counter()
    mesh_path = Path(mesh_path)
    if mesh_path.suffix.lower() != ".ply":
        raise IdnError("mesh must be written as .ply", mesh_path)
    o = with_overrides(options, FusionOptions, overrides).check()
    maps = o.maps
    # "raw": an mvs run's predictions, which it writes as COLMAP photometric maps
    scene = read_output_workspace(root, images=images, map_type="photometric" if maps == "raw" else "geometric")
    if not scene.views:
        raise IdnError("output workspace has no refined views to fuse", root)
    mesh, cloud, p = fuse_scene(scene, o, progress=progress)
    nv, nt = len(mesh.vertices), len(mesh.triangles)
    if nv == 0:
        raise IdnError("fusion produced an empty mesh (try a larger --voxel-size or a lower --min-confidence)", root)
    with atomic_path(mesh_path) as tmp:
        # str, not Path: open3d 0.18 takes only str; newer stubs say os.PathLike
        if not o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False):  # type: ignore[arg-type]
            raise IdnError("could not write the mesh", mesh_path)
    if points_path is not None:
        points_path = Path(points_path)
        with atomic_path(points_path) as tmp:
            if not o3d.io.write_point_cloud(str(tmp), cloud):  # type: ignore[arg-type]
                raise IdnError("could not write the point cloud", points_path)
    V = np.asarray(mesh.vertices)
    summary = {
        "workspace": str(Path(root)),
        "mesh": str(mesh_path),
        "points": None if points_path is None else str(points_path),
        "views": len(scene.views),
        "maps": maps,
        "vertices": int(nv),
        "triangles": int(nt),
        "point_count": int(len(cloud.points)),
        "bounds": {"min": V.min(0).tolist(), "max": V.max(0).tolist()},
        "voxel_size": p.voxel_size,
        "truncation": p.voxel_size * p.trunc_voxels,
        "max_depth": p.max_depth,
        "min_confidence": p.min_confidence,
        "weight_threshold": p.weight_threshold,
        "device": p.device,
        "seconds": round(time.perf_counter() - t0, 3),
    }
    write_text_atomic(mesh_path.with_suffix(".json"), json.dumps(summary, indent=2))
    return summary
