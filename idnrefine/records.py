"""The records every layer passes around (the ground floor: numpy only, no files, no torch)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class View:
    """One posed image and whatever maps came with it.

    Attributes:
        name: image name as the source names it (COLMAP's image name, e.g. ``"0001.jpg"``,
            or a frame id); output files are named after it.
        image: ``(H, W, 3)`` uint8 RGB.
        K: ``(3, 3)`` float64 pinhole intrinsics (pixel centres at integers).
        cam_from_world: ``(4, 4)`` float64 world-to-camera pose.
        depth: ``(H, W)`` float32, 0 = missing, or None.
        normal: ``(H, W, 3)`` float32 unit camera-frame normals facing the camera, or None.
        confidence: ``(H, W)`` float32 in [0, 1], or None.
        point_ids: ``(M,)`` int64 indices into :attr:`Scene.points` of the sparse points this
            image observes, or None.
        image_path: where the image was read from (for messages and for copying), or None.
        gt_depth: ``(H, W)`` float32 ground-truth depth in the scene's units (0 = none), or None.
        meta: free-form extras (e.g. the input kind, the depth scale), JSON-serialisable.
    """

    name: str
    image: np.ndarray
    K: np.ndarray
    cam_from_world: np.ndarray
    depth: np.ndarray | None = None
    normal: np.ndarray | None = None
    confidence: np.ndarray | None = None
    point_ids: np.ndarray | None = None
    image_path: Path | None = None
    gt_depth: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    @property
    def height(self) -> int:
        return int(self.image.shape[0])

    @property
    def width(self) -> int:
        return int(self.image.shape[1])

    @property
    def world_from_cam(self) -> np.ndarray:
        return np.linalg.inv(self.cam_from_world)

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates, ``(3,)``."""
        return self.world_from_cam[:3, 3]


@dataclass
class Scene:
    """A set of views and, where known, the sparse points they share.

    Attributes:
        views: the views, in a stable order.
        points: ``(N, 3)`` float64 world points, or None.
        point_errors: ``(N,)`` mean reprojection error in pixels, or None.
        point_track_lengths: ``(N,)`` number of images observing each point, or None.
        root: the folder the scene was read from.
        meta: free-form extras (input kind, depth scale, layout), JSON-serialisable.
    """

    views: list[View]
    points: np.ndarray | None = None
    point_errors: np.ndarray | None = None
    point_track_lengths: np.ndarray | None = None
    root: Path | None = None
    meta: dict = field(default_factory=dict)

    def view(self, name: str) -> View:
        for v in self.views:
            if v.name == name:
                return v
        raise KeyError(name)


@dataclass
class RefineResult:
    """The refined maps of one view (numpy, the view's resolution) and what happened.

    Attributes:
        name: the view's name.
        depth: ``(H, W)`` float32, complete (0 only where nothing could be filled).
        normal: ``(H, W, 3)`` float32 unit camera-frame normals.
        confidence: ``(H, W)`` float32 depth confidence of the result.
        confidence_normal: ``(H, W)`` float32 normal confidence of the result.
        input_confidence: ``(H, W)`` float32 hybrid confidence given to the solver.
        stats: coverage before / after, mean confidences, share of input rejected, seconds.
    """

    name: str
    depth: np.ndarray
    normal: np.ndarray
    confidence: np.ndarray
    confidence_normal: np.ndarray
    input_confidence: np.ndarray
    stats: dict = field(default_factory=dict)
