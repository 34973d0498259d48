"""One interface for the initial-geometry predictors (plane sweep, PatchMatch, the paper's network).

A predictor maps a target image, its source images, intrinsics, relative poses and a depth range to
an initial depth, normal and confidence (torch, ``(B, C, H, W)``). The plane sweep has no normal of
its own: its normals come from the depth by local plane fitting (:func:`geometry.normals_from_depth`)
weighted by its confidence, with the fit's support as normal confidence.
"""

from __future__ import annotations

from pathlib import Path

import torch

from idnrefine.errors import IdnError
from idnrefine.mvs.planesweep import PlaneSweepConfig, plane_sweep
from idnrefine.mvs.prediction import Prediction, Predictor, fitted_normals
from idnrefine.options import MvsOptions

Tensor = torch.Tensor


class PlaneSweepPredictor:
    """The built-in default: :func:`idnrefine.mvs.planesweep.plane_sweep` (no weights)."""

    name = "planesweep"

    def __init__(self, config: PlaneSweepConfig | None = None) -> None:
        self.config = (config or PlaneSweepConfig()).check()

    @torch.no_grad()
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
        r = plane_sweep(image, sources, K, K_src, src_from_tgt, depth_min, depth_max, self.config)
        normal, conf_n = fitted_normals(r.depth, r.confidence, K)
        return Prediction(r.depth, normal, r.confidence, conf_n)


def load_predictor(
    options: MvsOptions | str | Path | None = None, *, device: str | torch.device = "cpu", num_planes: int | None = None
) -> Predictor:
    """The predictor that :class:`~idnrefine.options.MvsOptions` asks for.

    ``predictor="auto"`` is the shipped network checkpoint when one is shipped in
    ``idnrefine/mvs/weights/``, else PatchMatch (:class:`~idnrefine.mvs.patchmatch.PatchMatchPredictor`:
    better than the plane sweep after the solver on both tuning benchmarks, docs/mvs.md; on a CUDA
    ``device`` its torch back end). ``weights`` loads the
    network from that checkpoint. A string or path instead of options is a checkpoint
    (``"planesweep"``, ``"patchmatch"``: those).
    """
    if options is None:
        options = MvsOptions()
    elif not isinstance(options, MvsOptions):
        spec = str(options)
        options = MvsOptions(predictor=spec) if spec in ("planesweep", "patchmatch") else MvsOptions(weights=spec)
    name, weights = _resolve(options)
    if name == PlaneSweepPredictor.name:
        return PlaneSweepPredictor()
    if name == "patchmatch":
        from idnrefine.mvs.patchmatch import PatchMatchPredictor  # numba kernels: loaded only when used

        return PatchMatchPredictor(geometric=options.geometric)
    from idnrefine.mvs.network import NetworkPredictor

    assert weights is not None  # _resolve names the network only with a checkpoint
    return NetworkPredictor.from_checkpoint(weights, device=device, num_planes=num_planes)


def network_weights(options: MvsOptions) -> str | Path | None:
    """The checkpoint ``options`` select, or None for the plane sweep and PatchMatch."""
    if options.predictor in ("planesweep", "patchmatch"):
        return None
    if options.weights is not None:
        return options.weights
    from idnrefine.mvs.network import default_weights

    weights = default_weights()
    if weights is None and options.predictor == "network":
        raise IdnError("--predictor network: no checkpoint is shipped; pass --weights FILE")
    return weights


def _resolve(options: MvsOptions) -> tuple[str, str | Path | None]:
    """The one rule of :func:`load_predictor` and :func:`predictor_name`: the predictor's name and,
    for the network, its checkpoint (IdnError for ``network`` without one). The same on every
    device: PatchMatch runs on CUDA too (its torch back end)."""
    if options.predictor == "planesweep":
        return PlaneSweepPredictor.name, None
    weights = network_weights(options)
    if weights is not None:
        return "network", weights
    return "patchmatch", None


def predictor_name(options: MvsOptions) -> str:
    """The name of the predictor :func:`load_predictor` would return, without loading it."""
    try:
        return _resolve(options)[0]
    except IdnError:  # --predictor network without a checkpoint: named as asked
        return "network"
