"""numpy arrays as the batched torch tensors the solver, confidence and mvs stages take.

Explicit by kind rather than guessed from shapes: a 3x3 or 4x4 depth map is still a map.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

Tensor = torch.Tensor


def map_tensor(a: Any, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> Tensor:
    """A per-pixel map as a batch of one: ``(H, W) -> (1, 1, H, W)``, ``(H, W, C) -> (1, C, H, W)``."""
    t = torch.as_tensor(np.ascontiguousarray(a), device=device).to(dtype)
    if t.ndim == 2:
        return t[None, None]
    if t.ndim == 3:
        return t.permute(2, 0, 1)[None]
    raise ValueError(f"a map is (H, W) or (H, W, C), got shape {tuple(t.shape)}")


def matrix_tensor(a: Any, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> Tensor:
    """A matrix (intrinsics, pose) as a batch of one: ``(R, C) -> (1, R, C)``."""
    t = torch.as_tensor(np.ascontiguousarray(a), device=device).to(dtype)
    if t.ndim != 2:
        raise ValueError(f"a matrix is (R, C), got shape {tuple(t.shape)}")
    return t[None]
