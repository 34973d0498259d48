"""One interface for the two initial-geometry predictors (plane sweep, the paper's network).

A predictor maps a target image, its source images, intrinsics, relative poses and a depth range to
an initial depth, normal and confidence (torch, ``(B, C, H, W)``). The plane sweep has no normal of
its own: its normals come from the depth by local plane fitting (:func:`geometry.normals_from_depth`)
weighted by its confidence, with the fit's support as normal confidence.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import torch

from idnrefine import geometry
from idnrefine.mvs.planesweep import PlaneSweepConfig, plane_sweep

Tensor = torch.Tensor


@dataclass
class Prediction:
    """Initial geometry of a target view.

    Attributes:
        depth: ``(B, 1, H, W)``, 0 = none.
        normal: ``(B, 3, H, W)`` unit camera-frame normals facing the camera.
        confidence: ``(B, 1, H, W)`` depth confidence in [0, 1].
        confidence_normal: ``(B, 1, H, W)`` normal confidence in [0, 1].
    """

    depth: Tensor
    normal: Tensor
    confidence: Tensor
    confidence_normal: Tensor


class Predictor(Protocol):
    """What :func:`idnrefine.mvs.run.predict_view` needs from a predictor."""

    name: str

    def __call__(self, image: Tensor, sources: Tensor, K: Tensor, K_src: Tensor, src_from_tgt: Tensor,
                 depth_min: float, depth_max: float) -> Prediction:
        """Args: ``image (B,3,H,W)`` RGB 0-255, ``sources (B,S,3,H,W)``, ``K (B,3,3)``,
        ``K_src (B,S,3,3)``, ``src_from_tgt (B,S,4,4)``, the depth range."""
        ...


def fitted_normals(depth: Tensor, confidence: Tensor, K: Tensor) -> tuple[Tensor, Tensor]:
    """Normals of a depth map by confidence-weighted plane fitting, and their confidence.

    Returns:
        ``normal (B, 3, H, W)`` and ``confidence (B, 1, H, W)`` = depth confidence x fit support.
    """
    normal, support = geometry.normals_from_depth(depth, K, weight=confidence, offsets=(1, 2, 3))
    return normal, confidence * support


class PlaneSweepPredictor:
    """The built-in default: :func:`idnrefine.mvs.planesweep.plane_sweep` (no weights)."""

    name = "planesweep"

    def __init__(self, config: PlaneSweepConfig | None = None) -> None:
        self.config = config or PlaneSweepConfig()

    @torch.no_grad()
    def __call__(self, image: Tensor, sources: Tensor, K: Tensor, K_src: Tensor, src_from_tgt: Tensor,
                 depth_min: float, depth_max: float) -> Prediction:
        r = plane_sweep(image, sources, K, K_src, src_from_tgt, depth_min, depth_max, self.config)
        normal, conf_n = fitted_normals(r.depth, r.confidence, K)
        return Prediction(r.depth, normal, r.confidence, conf_n)


def load_predictor(weights: str | Path | None = None, *, device: str | torch.device = "cpu",
                   num_planes: int | None = None) -> Predictor:
    """The predictor for ``--weights``: None -> the shipped default (the plane sweep unless a
    network checkpoint is shipped in ``idnrefine/mvs/weights/``), ``"planesweep"`` -> the plane
    sweep, a path -> the network from that checkpoint."""
    if weights is None:
        from idnrefine.mvs.network import default_weights
        weights = default_weights()
    if weights is None or str(weights) == "planesweep":
        return PlaneSweepPredictor()
    from idnrefine.mvs.network import NetworkPredictor
    return NetworkPredictor.from_checkpoint(weights, device=device, num_planes=num_planes)
