"""Evaluation: reference shading, supersampled ground truth, error metrics, the report and the preview."""
