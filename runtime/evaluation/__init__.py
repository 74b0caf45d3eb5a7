"""Scoring result files against ground truth: pose errors at the benchmark thresholds and recall."""

from .evaluate import evaluate, evaluate_poses, evaluate_recall

__all__ = [
    "evaluate",
    "evaluate_poses",
    "evaluate_recall",
]
