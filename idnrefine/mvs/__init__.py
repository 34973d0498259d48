"""Multi-view stereo from posed images: the plane sweep (default), the paper's network, training.

Public API (imported lazily, so ``import idnrefine.mvs`` stays light)::

    run_mvs(input, out, ...)                      # idnrefine mvs: predict, hybrid confidence, solver, write
    plan_views(scene, targets, ...)               # depth ranges, source and consistency views
    predict_view(target, sources, predictor, depth_range)   # initial depth/normal/confidence (numpy)
    refine_prediction(target, initial, neighbours)          # hybrid confidence + solver (numpy)
    plane_sweep(image, sources, K, K_src, src_from_tgt, near, far, config)   # torch, (B,C,H,W)
    PlaneSweepConfig, PlaneSweepPredictor, NetworkPredictor, IDNMVSNet, NetworkConfig
    load_predictor(weights)                       # None -> shipped default, "planesweep", or a checkpoint
    idnrefine.mvs.train.train(config)             # idnrefine train (a submodule, not re-exported)
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "run_mvs": "run", "plan_views": "run", "predict_view": "run", "refine_prediction": "run",
    "plane_sweep": "planesweep", "PlaneSweepConfig": "planesweep", "SweepStage": "planesweep",
    "PlaneSweepPredictor": "predictor", "Prediction": "predictor", "load_predictor": "predictor",
    "NetworkPredictor": "network", "IDNMVSNet": "network", "NetworkConfig": "network",
    "select_sources": "views", "auto_depth_range": "depth_range",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"idnrefine.mvs.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'idnrefine.mvs' has no attribute {name!r}")
