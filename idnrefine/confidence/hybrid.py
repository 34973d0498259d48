"""Hybrid confidence: what the input says about itself times what the other views say about it.

``c_d = c_input * c_geometric`` and ``c_n = c_input_normal * c_geometric_normal``.

- ``c_input``: the view's own confidence map where it has one (io's sparse-point confidence, a
  network's confidence), else the validity of its depth (COLMAP's photometric/geometric maps carry
  no usable cost).
- ``c_geometric``: :func:`idnrefine.confidence.geometric.geometric_confidence`. It is what makes
  the solver work: with validity alone every outlier is fully trusted and the solver spreads it
  over its neighbours. Pixels no source can judge keep their input confidence (``unobserved=1``).
- Sparse input (depth projected from the SfM points) skips the geometric term: every source's
  depth comes from the same triangulated points, so agreement is guaranteed and says nothing;
  the point's own quality (reprojection error, track length) is already in ``c_input``.
- The normal confidence also checks the normals' directions where both views have normals.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from idnrefine import geometry
from idnrefine.confidence.geometric import DEFAULT_TAU, geometric_confidence
from idnrefine.records import View
from idnrefine.tensors import map_tensor, matrix_tensor

Tensor = torch.Tensor


@dataclass
class HybridConfidence:
    """Confidences of one or more target views, ``(B, 1, H, W)`` torch tensors in [0, 1].

    Attributes:
        depth: depth confidence.
        normal: normal confidence, or None when the input has no normals.
        input: the input confidence alone.
        geometric: the geometric factor alone (1 where unobserved, or everywhere for sparse input).
        observed: number of source views with evidence per pixel (int64).
        tau: the relative tolerance of the geometric check (None where it was not run).
    """

    depth: Tensor
    normal: Tensor | None
    input: Tensor
    geometric: Tensor
    observed: Tensor
    tau: float | None = None


def input_confidence(depth: Tensor, confidence: Tensor | None = None) -> Tensor:
    """The input's own confidence: ``confidence`` where given, else validity; 0 without depth.

    Args:
        depth: ``(B, 1, H, W)``; confidence: ``(B, 1, H, W)`` or None.
    Returns:
        ``(B, 1, H, W)`` in [0, 1].
    """
    valid = geometry.valid_depth(depth)
    c = valid.to(depth.dtype) if confidence is None else torch.nan_to_num(confidence, nan=0.0).clamp(0, 1)
    return torch.where(valid, c, torch.zeros_like(c))


def view_confidence(
    view: View,
    sources: Sequence[View],
    *,
    device: torch.device | str = "cpu",
    tau: float = DEFAULT_TAU,
    rule: str = "kth",
    k: int = 2,
    unobserved: float = 1.0,
    max_normal_angle_deg: float = 30.0,
    free_space: bool = True,
    geometric: bool | None = None,
    adaptive_tau: bool = False,
) -> HybridConfidence:
    """Hybrid confidence of one view's depth (and normals) against its source views.

    Args:
        view: the target, with ``depth`` (and optionally ``normal``, ``confidence``).
        sources: source views with ``depth`` (views without depth are ignored).
        device: torch device for the computation.
        tau, rule, k, unobserved, max_normal_angle_deg, free_space: see
            :mod:`idnrefine.confidence.geometric`.
        geometric: use the geometric term; default: yes unless ``view.meta["input"] == "sparse"``.
        adaptive_tau: widen ``tau`` to the views' own disagreement
            (:func:`idnrefine.confidence.geometric.estimate_tau`).
    Returns:
        :class:`HybridConfidence` with ``B = 1``; the input's confidence alone where there is no
        geometric term, no source with depth, or no pixel that any source observes.
    """
    if view.depth is None:
        raise ValueError(f"view {view.name} has no depth to judge")
    d = map_tensor(view.depth, device)
    c_in = input_confidence(d, None if view.confidence is None else map_tensor(view.confidence, device))
    n = None if view.normal is None else map_tensor(view.normal, device)
    if geometric is None:
        geometric = view.meta.get("input") != "sparse"
    srcs = [s for s in sources if s.depth is not None]

    def unchecked() -> HybridConfidence:
        ones = torch.where(geometry.valid_depth(d), torch.ones_like(d), torch.zeros_like(d))
        return HybridConfidence(
            c_in, None if n is None else c_in.clone(), c_in, ones, torch.zeros_like(d, dtype=torch.int64)
        )

    if not geometric or not srcs:
        return unchecked()
    g = geometric_confidence(
        d,
        matrix_tensor(view.K, device),
        matrix_tensor(view.cam_from_world, device),
        [map_tensor(s.depth, device) for s in srcs],
        [matrix_tensor(s.K, device) for s in srcs],
        [matrix_tensor(s.cam_from_world, device) for s in srcs],
        tau=tau,
        rule=rule,
        k=k,
        unobserved=unobserved,
        normal=n,
        src_normals=[None if s.normal is None else map_tensor(s.normal, device) for s in srcs],
        max_normal_angle_deg=max_normal_angle_deg,
        free_space=free_space,
        adaptive_tau=adaptive_tau,
    )
    if not bool(g.observed.any()):
        # ``unobserved`` tells the pixels no source sees from those the check could judge; when no
        # source sees any pixel (sources whose depth is SfM points that miss the view, or lies
        # elsewhere) nothing was judged, so the view is as if it had no sources, not distrusted
        # everywhere (measured: a hololens-000 check view of case (a), whose four sources had
        # only SfM points, got confidence 0 everywhere and came out as its nearest fill)
        return unchecked()
    c_d = c_in * g.depth
    c_n = None if n is None or g.normal is None else c_in * g.normal
    return HybridConfidence(c_d, c_n, c_in, g.depth, g.observed, g.tau)
