"""Confidence of depth and normal maps: geometric consistency, source views, hybrid."""

from idnrefine.confidence.geometric import (
    DEFAULT_TAU,
    GeometricConfidence,
    SourceEvidence,
    combine_evidence,
    geometric_confidence,
    source_evidence,
)
from idnrefine.confidence.hybrid import HybridConfidence, input_confidence, view_confidence
from idnrefine.confidence.views import select_source_views

__all__ = [
    "DEFAULT_TAU",
    "GeometricConfidence",
    "HybridConfidence",
    "SourceEvidence",
    "combine_evidence",
    "geometric_confidence",
    "input_confidence",
    "select_source_views",
    "source_evidence",
    "view_confidence",
]
