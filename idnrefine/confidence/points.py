"""Dense input checked against the view's own SfM points, and the points joined to it.

Every COLMAP workspace holds a sparse model: triangulated features, each seen in several images
with a small reprojection error. A dense matcher's map of the same view can be wrong over whole
regions (a repeated texture matched one period off, a wall at the smoothness term's depth), and
where its sources are wrong alike, or observe nothing of it, the geometric check cannot tell. The
points can: densified by the solver they give a coarse but independent depth of the view, and a
dense pixel far from it (``points_tau``, 30 % by default) is no measurement of this scene. The
points themselves then join the input where it has no depth or trusts its own less.

Measured on hololens-000's tuning split (benchmarks/realdata.py, SGBM stereo filtered / speckled,
Abs Rel / delta1): 0.084 / 0.893 and 0.102 / 0.881 without; with the points joined only 0.072 / 0.914
and 0.079 / 0.914; joined and the check at 30 % 0.071 / 0.923 and 0.071 / 0.921 (20 %: 0.074 /
0.914 both; the check alone at 30 %: 0.084 / 0.900 and 0.088 / 0.878; a soft factor
``1 - |z - z_p| / (0.2 z)`` instead of the cut: 0.090 / 0.878, 0.091 / 0.873).
"""

from __future__ import annotations

import torch

Tensor = torch.Tensor

#: the points are densified at 1/4 of the view's size (long side), brought back by nearest
#: upsampling: a 30 % check needs no detail, and it costs a sixteenth of a full-size solve (tuning
#: split, SGBM filtered / speckled: full size 0.071 / 0.923 and 0.071 / 0.921, 1/2 0.071 / 0.923 and
#: 0.072 / 0.921, 1/4 0.071 / 0.922 and 0.071 / 0.922)
REFERENCE_SHRINK = 4


def points_agreement(depth: Tensor, reference: Tensor, tau: float) -> Tensor:
    """1 where ``|z - z_ref| <= tau z`` or either depth is missing, else 0.

    Args:
        depth: ``(B, 1, H, W)`` the input's depth (0 = none).
        reference: ``(B, 1, H, W)`` the densified points' depth (0 = none).
        tau: relative tolerance.
    Returns:
        ``(B, 1, H, W)`` in {0, 1}, ``depth``'s dtype.
    """
    judged = (depth > 0) & (reference > 0)
    far = torch.abs(depth - reference) > tau * depth
    return (~(judged & far)).to(depth.dtype)


def join_points(
    depth: Tensor, confidence: Tensor, points_depth: Tensor, points_confidence: Tensor
) -> tuple[Tensor, Tensor]:
    """The points take a pixel where the input has no depth or trusts its depth less.

    Args:
        depth, confidence: ``(B, 1, H, W)`` the input and its (hybrid) confidence.
        points_depth, points_confidence: ``(B, 1, H, W)`` the splatted points (0 = none).
    Returns:
        ``(depth, confidence)``, new tensors.
    """
    take = (points_depth > 0) & ((depth <= 0) | (confidence < points_confidence))
    return torch.where(take, points_depth, depth), torch.where(take, points_confidence, confidence)
