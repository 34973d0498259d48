"""What every initial-geometry predictor returns, and the interface it offers (no predictor code here,
so that the plane sweep, the network and the loader can all import it without a cycle)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import torch

from idnrefine import geometry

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
    """What :func:`idnrefine.mvs.stage.predict_view` needs from a predictor."""

    name: str

    def __call__(
        self,
        image: Tensor,
        sources: Tensor,
        K: Tensor,
        K_src: Tensor,
        src_from_tgt: Tensor,
        depth_min: float,
        depth_max: float,
    ) -> Prediction:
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
