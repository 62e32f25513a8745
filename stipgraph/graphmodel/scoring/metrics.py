"""Evaluation metrics: ground truth and predicted probabilities (numpy) -> plain dicts of numbers.

Conventions shared by every function here:
- a prediction is positive when its probability is > 0.5 (the same as ``np.round``, which
  rounds 0.5 down to 0, as the PedestrianActionBenchmark code does);
- ``auc`` is ROC AUC of the probabilities; ``auc_benchmark`` is ROC AUC of the rounded
  predictions (what PedestrianActionBenchmark reports); both are None with a single class;
- confidence is the top-label confidence max(p, 1 - p);
- ``ece`` is the expected calibration error of Guo et al. (2017): top-label confidence in 10
  equal-width bins over [0, 1] (intervals (lo, hi]), weighted |accuracy - mean confidence|.
Every metric is None when there are no samples.
"""

from __future__ import annotations

import numpy as np
from sklearn.metrics import f1_score, precision_score, recall_score, roc_auc_score

BINARY_KEYS = ("accuracy", "auc", "auc_benchmark", "f1", "precision", "recall", "ece", "samples")
PAPER_KEYS = (
    "samples",
    "accuracy_mean",
    "accuracy_last",
    "auc",
    "auc_benchmark",
    "f1",
    "precision",
    "recall",
    "ece",
    "accuracy_per_frame",
    "confidence_per_frame",
)


def _flat(y_true, prob) -> tuple[np.ndarray, np.ndarray]:
    y = np.asarray(y_true).astype(np.int64).ravel()
    p = np.asarray(prob, dtype=np.float64).ravel()
    if y.shape != p.shape:
        raise ValueError(f"y_true and prob differ in size: {y.shape} vs {p.shape}")
    if np.any((y != 0) & (y != 1)):
        raise ValueError("y_true must hold only 0 and 1")
    if np.any(~np.isfinite(p)) or np.any((p < 0) | (p > 1)):
        raise ValueError("prob must be finite probabilities in [0, 1]")
    return y, p


def predict(prob) -> np.ndarray:
    """Hard 0/1 predictions of probabilities (> 0.5 is positive, as np.round)."""
    return (np.asarray(prob) > 0.5).astype(np.int64)


def confidence(prob) -> np.ndarray:
    """Top-label confidence max(p, 1 - p)."""
    p = np.asarray(prob, dtype=np.float64)
    return np.maximum(p, 1.0 - p)


def expected_calibration_error(y_true, prob, n_bins: int = 10) -> float | None:
    """ECE of the top-label confidence over `n_bins` equal-width bins (lo, hi] of [0, 1]."""
    y, p = _flat(y_true, prob)
    if y.size == 0:
        return None
    conf = confidence(p)
    correct = (predict(p) == y).astype(np.float64)
    edges = np.linspace(0.0, 1.0, n_bins + 1)
    ece = 0.0
    for lo, hi in zip(edges[:-1], edges[1:]):
        in_bin = (conf > lo) & (conf <= hi)
        if in_bin.any():
            ece += in_bin.mean() * abs(correct[in_bin].mean() - conf[in_bin].mean())
    return float(ece)


def _auc(y: np.ndarray, score: np.ndarray) -> float | None:
    if y.size == 0 or np.unique(y).size < 2:
        return None
    return float(roc_auc_score(y, score))


def binary_metrics(y_true, prob) -> dict:
    """Accuracy, AUC (probabilities), AUC of rounded predictions, F1, precision, recall, ECE."""
    y, p = _flat(y_true, prob)
    if y.size == 0:
        return {key: (0 if key == "samples" else None) for key in BINARY_KEYS}
    pred = predict(p)
    return {
        "accuracy": float((pred == y).mean()),
        "auc": _auc(y, p),
        "auc_benchmark": _auc(y, np.round(p)),
        "f1": float(f1_score(y, pred, zero_division=0)),
        "precision": float(precision_score(y, pred, zero_division=0)),
        "recall": float(recall_score(y, pred, zero_division=0)),
        "ece": expected_calibration_error(y, p),
        "samples": int(y.size),
    }


def _paper_block(future_true: np.ndarray, future_prob: np.ndarray) -> dict:
    n_windows, horizon = future_true.shape
    flat = binary_metrics(future_true, future_prob)
    if n_windows == 0:
        per_frame_accuracy = [None] * horizon
        per_frame_confidence = [None] * horizon
        accuracy_last = None
    else:
        correct = predict(future_prob) == future_true  # (W, K)
        per_frame_accuracy = [float(v) for v in correct.mean(axis=0)]
        per_frame_confidence = [float(v) for v in confidence(future_prob).mean(axis=0)]
        accuracy_last = per_frame_accuracy[-1]
    return {
        "samples": int(n_windows),
        "accuracy_mean": flat["accuracy"],
        "accuracy_last": accuracy_last,
        "auc": flat["auc"],
        "auc_benchmark": flat["auc_benchmark"],
        "f1": flat["f1"],
        "precision": flat["precision"],
        "recall": flat["recall"],
        "ece": flat["ece"],
        "accuracy_per_frame": per_frame_accuracy,
        "confidence_per_frame": per_frame_confidence,
    }


def paper_metrics(future_true, future_prob, onset) -> dict:
    """Paper protocol: (W, K) future targets and probabilities, (W,) onset flags.

    accuracy_mean averages over all W*K window-frames (= the mean of accuracy_per_frame);
    accuracy_last is frame K; auc, f1, precision, recall, ece pool all window-frames;
    samples counts windows. ``onset`` repeats these on windows not crossing at the last
    observed frame, ``crossing`` on the windows crossing then (already crossing).
    """
    y = np.asarray(future_true).astype(np.int64)
    p = np.asarray(future_prob, dtype=np.float64)
    flags = np.asarray(onset, dtype=bool).ravel()
    if y.ndim != 2 or y.shape != p.shape or flags.shape != (y.shape[0],):
        raise ValueError(f"expected (W, K), (W, K), (W,); got {y.shape}, {p.shape}, {flags.shape}")
    result = _paper_block(y, p)
    result["onset"] = _paper_block(y[flags], p[flags])
    result["crossing"] = _paper_block(y[~flags], p[~flags])
    return result


def benchmark_metrics(labels, prob, onset=None) -> dict:
    """Benchmark protocol: one (W,) label and probability per window.

    accuracy_mean and accuracy_last both hold the accuracy. With `onset` flags (W,) an
    ``onset`` block repeats the metrics on windows not crossing at the last observed frame and a
    ``crossing`` block on the others.
    """
    y, p = _flat(labels, prob)
    flat = binary_metrics(y, p)
    result = {
        "samples": flat["samples"],
        "accuracy_mean": flat["accuracy"],
        "accuracy_last": flat["accuracy"],
    }
    result.update({k: flat[k] for k in ("accuracy", "auc", "auc_benchmark", "f1", "precision", "recall", "ece")})
    if onset is not None:
        flags = np.asarray(onset, dtype=bool).ravel()
        if flags.shape != y.shape:
            raise ValueError(f"onset must be (W,) like labels; got {flags.shape} vs {y.shape}")
        result["onset"] = benchmark_metrics(y[flags], p[flags])
        result["crossing"] = benchmark_metrics(y[~flags], p[~flags])
    return result
