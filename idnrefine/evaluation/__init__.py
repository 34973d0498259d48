"""The paper's depth and normal metrics, per view and per workspace."""

from idnrefine.evaluation.evaluate import evaluate_scenes, evaluate_workspace, format_table, read_ground_truth
from idnrefine.evaluation.metrics import (
    aggregate,
    depth_metrics,
    evaluate_view,
    gt_normals_from_depth,
    median_scale,
    normal_angles,
    normal_metrics,
)

__all__ = [
    "aggregate",
    "depth_metrics",
    "evaluate_scenes",
    "evaluate_view",
    "evaluate_workspace",
    "format_table",
    "gt_normals_from_depth",
    "median_scale",
    "normal_angles",
    "normal_metrics",
    "read_ground_truth",
]
