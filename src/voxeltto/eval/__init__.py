"""Evaluation: metrics (``eval.metrics``), protocols and tables."""
