"""Scoring result files against ground truth: pose errors at the benchmark thresholds and recall."""
