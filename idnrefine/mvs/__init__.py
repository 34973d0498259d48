"""Multi-view stereo from posed images: the predictor stage of ``idnrefine mvs`` (the plane sweep,
PatchMatch, the paper's network) and training. The run over views is ``idnrefine.pipeline.run_mvs``.

Public API (imported lazily, so ``import idnrefine.mvs`` stays light)::

    plan_views(scene, targets, ...)               # depth ranges, matching and consistency views
    predict_view(target, sources, predictor, depth_range)   # initial depth/normal/confidence (numpy)
    prediction_view(target, initial)              # the prediction as a View for idnrefine.refine
    plane_sweep(image, sources, K, K_src, src_from_tgt, near, far, config)   # torch, (B,C,H,W)
    patch_match(gray, sources, K, K_src, src_from_tgt, near, far, config)    # numpy, CPU (numba)
    PlaneSweepConfig, PlaneSweepPredictor, PatchMatchConfig, PatchMatchPredictor,
    NetworkPredictor, IDNMVSNet, NetworkConfig
    load_predictor(MvsOptions(...))               # PatchMatch (auto, CPU), the plane sweep, a network
    idnrefine.mvs.train.train(config)             # idnrefine train (a submodule, not re-exported)
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "plan_views": "stage",
    "predict_view": "stage",
    "prediction_view": "stage",
    "read_mvs_input": "stage",
    "plane_sweep": "planesweep",
    "PlaneSweepConfig": "planesweep",
    "SweepStage": "planesweep",
    "PlaneSweepPredictor": "predictor",
    "patch_match": "patchmatch",
    "PatchMatchConfig": "patchmatch",
    "PatchMatchPredictor": "patchmatch",
    "Prediction": "prediction",
    "load_predictor": "predictor",
    "NetworkPredictor": "network",
    "IDNMVSNet": "network",
    "NetworkConfig": "network",
    "select_sources": "views",
    "auto_depth_range": "depth_range",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"idnrefine.mvs.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'idnrefine.mvs' has no attribute {name!r}")
