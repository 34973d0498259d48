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


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """``auto`` -> CUDA when torch sees a GPU, else CPU; ``cuda`` without a GPU is a user error.

    The one device rule of the library (the runner, mvs, training); fusion maps the result to
    open3d's spelling.
    """
    from idnrefine.errors import IdnError

    if isinstance(device, torch.device):
        return device
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise IdnError("--device cuda: torch sees no CUDA device; use --device cpu or auto")
        return torch.device(device)
    if device == "cpu":
        return torch.device("cpu")
    raise IdnError(f"--device must be one of auto, cpu, cuda, got {device!r}")
