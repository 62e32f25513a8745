"""Metrics, calibration and bootstrap intervals: labels and probabilities -> numbers."""
