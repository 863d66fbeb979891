"""Evaluation: metrics and protocols (``../shared/reference/metrics.md``)."""
