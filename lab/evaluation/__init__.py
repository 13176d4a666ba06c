"""Evaluation: tracked vs ground-truth paths on one clock, the paper's error metric, results tables."""
