"""Edge-aware bilateral affinity over the sparse checkerboard, computed once per image."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from idnrefine.geometry import neighbour_offsets, shift

Tensor = torch.Tensor

#: cap on the colour exponent ||I_i - I_j||² / σ_c. Without it the affinity across a strong edge
#: is ~e^-300: zero, or a float32 denormal whose handling differs between CPU and GPU (measured:
#: flushing denormals changed filled depths threefold). With the cap a neighbour across an edge
#: weighs ~e^-20 ≈ 2e-9 of a same-surface one: nothing wherever a same-surface neighbour carries
#: weight, yet a pixel enclosed by edges is still filled, deterministically on every device.
MAX_COLOR_EXPONENT = 20.0


def bilateral_affinity(
    image: Tensor,
    offsets: Sequence[int] = (1, 3, 5, 10),
    sigma_spatial: float = 5.0,
    sigma_color: float = 50.0,
    max_color_exponent: float = MAX_COLOR_EXPONENT,
) -> Tensor:
    """``w_ij = exp(-|x_i - x_j| / σ_s - min(||I_i - I_j||² / σ_c, cap))``, 0 outside the image.

    Args:
        image: ``(B, C, H, W)`` guide image (RGB in [0, 255] for the default σ_c).
        offsets: checkerboard offsets; neighbours in the order of :func:`geometry.neighbour_offsets`.
    Returns:
        ``(B, N, H, W)`` with ``N = 4 * len(offsets)``.
    """
    ones = torch.ones_like(image[:, :1])
    out = []
    for dy, dx in neighbour_offsets(offsets):
        diff2 = ((image - shift(image, dy, dx)) ** 2).sum(1, keepdim=True)
        colour = (diff2 / sigma_color).clamp(max=max_color_exponent)
        dist = float(abs(dy) + abs(dx))
        out.append(torch.exp(-dist / sigma_spatial - colour) * shift(ones, dy, dx))
    return torch.cat(out, 1)
