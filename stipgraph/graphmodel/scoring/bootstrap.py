"""Per-window labels, probabilities and videos -> 95% intervals of the metrics by a bootstrap over videos.

Resampling videos with replacement is the same as weighting each window by how often its video was
drawn, so every draw is computed as weighted metrics on arrays sorted once: a thousand draws over
tens of thousands of window-frames take a second or two, and each replicate equals the metrics of
the resampled set exactly (tested against `metrics.py`). Windows of one video are alike, so videos,
not windows, are the unit that varies.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

DRAWS = 1000
"""Bootstrap draws of an interval unless asked otherwise."""
LEVEL = 0.95


def video_draws(videos: np.ndarray, draws: int, seed: int = 0) -> np.ndarray:
    """(draws, W) integer weights: how often each window's video was drawn, videos resampled with replacement."""
    names, index = np.unique(np.asarray(videos), return_inverse=True)
    rng = np.random.default_rng(seed)
    counts = np.stack([np.bincount(rng.integers(0, len(names), len(names)), minlength=len(names))
                       for _ in range(draws)]) if draws else np.zeros((0, len(names)), np.int64)
    return counts[:, index]  # (draws, W)


@dataclass
class BinaryScores:
    """Labels and probabilities (n,) with their window (n,), prepared once for weighted metrics."""

    labels: np.ndarray  # (n,) int 0/1
    prob: np.ndarray  # (n,) float
    window: np.ndarray  # (n,) int: the window each element belongs to

    def __post_init__(self) -> None:
        order = np.argsort(self.prob, kind="stable")
        self.order = order
        sorted_prob = self.prob[order]
        self.group_start = np.flatnonzero(np.r_[True, sorted_prob[1:] != sorted_prob[:-1]])  # tied scores together
        self.predicted = (self.prob > 0.5).astype(np.int64)
        self.correct = (self.predicted == self.labels).astype(np.float64)
        confidence = np.maximum(self.prob, 1.0 - self.prob)
        edges = np.linspace(0.0, 1.0, 11)
        self.bin = np.clip(np.searchsorted(edges, confidence, side="left") - 1, 0, 9)  # bins (lo, hi]
        self.confidence = confidence

    def metrics(self, window_weights: np.ndarray) -> dict[str, float | None]:
        """accuracy, auc, auc_benchmark, f1, precision, recall, ece with each element weighted by its window's weight."""
        w = window_weights[self.window].astype(np.float64)  # (n,)
        total = w.sum()
        if total == 0:
            return dict.fromkeys(("accuracy", "auc", "auc_benchmark", "f1", "precision", "recall", "ece"))
        positive = w * (self.labels == 1)
        negative = w * (self.labels == 0)
        result: dict[str, float | None] = {"accuracy": float((w * self.correct).sum() / total)}
        result["auc"] = _weighted_auc(positive[self.order], negative[self.order], self.group_start)
        pos_total, neg_total = positive.sum(), negative.sum()
        true_pos = float((positive * self.predicted).sum())
        false_pos = float((negative * self.predicted).sum())
        if pos_total > 0 and neg_total > 0:
            result["auc_benchmark"] = 0.5 * (true_pos / pos_total + (neg_total - false_pos) / neg_total)
        else:
            result["auc_benchmark"] = None
        predicted_pos = true_pos + false_pos
        result["precision"] = true_pos / predicted_pos if predicted_pos > 0 else 0.0
        result["recall"] = true_pos / pos_total if pos_total > 0 else 0.0
        denominator = 2 * true_pos + false_pos + (pos_total - true_pos)
        result["f1"] = 2 * true_pos / denominator if denominator > 0 else 0.0
        bin_weight = np.bincount(self.bin, weights=w, minlength=10)
        bin_correct = np.bincount(self.bin, weights=w * self.correct, minlength=10)
        bin_confidence = np.bincount(self.bin, weights=w * self.confidence, minlength=10)
        filled = bin_weight > 0
        result["ece"] = float((np.abs(bin_correct[filled] - bin_confidence[filled])).sum() / total)
        return result


def _weighted_auc(positive: np.ndarray, negative: np.ndarray, group_start: np.ndarray) -> float | None:
    """ROC AUC from weights sorted by score, tied scores grouped: P(score+ > score-) + 1/2 P(tie)."""
    pos_group = np.add.reduceat(positive, group_start)
    neg_group = np.add.reduceat(negative, group_start)
    pos_total, neg_total = pos_group.sum(), neg_group.sum()
    if pos_total == 0 or neg_total == 0:
        return None
    negatives_below = np.cumsum(neg_group) - neg_group
    return float((pos_group * (negatives_below + 0.5 * neg_group)).sum() / (pos_total * neg_total))


def interval(values: list[float | None], level: float = LEVEL) -> dict[str, Any] | None:
    """{"mean", "ci95": [low, high]} of bootstrap replicates (percentiles), None when none is defined."""
    defined = np.array([v for v in values if v is not None], dtype=np.float64)
    if not len(defined):
        return None
    tail = (1.0 - level) / 2 * 100
    low, high = np.percentile(defined, [tail, 100 - tail])
    return {"mean": float(defined.mean()), "ci95": [float(low), float(high)], "draws": int(len(defined))}


SCALARS = ("accuracy", "auc", "auc_benchmark", "f1", "precision", "recall", "ece")


def _scores(labels: np.ndarray, prob: np.ndarray) -> BinaryScores:
    window = np.repeat(np.arange(labels.shape[0]), labels.shape[1] if labels.ndim == 2 else 1)
    return BinaryScores(labels.reshape(-1).astype(np.int64), prob.reshape(-1).astype(np.float64), window)


def metric_replicates(labels: np.ndarray, prob: np.ndarray, videos: np.ndarray, onset: np.ndarray | None = None,
                      draws: int = DRAWS, seed: int = 0, subsets: bool = True) -> dict[str, Any]:
    """Bootstrap replicates (lists, one value per draw) of the protocol metrics of (W, K) per-frame or
    (W,) per-window labels and probabilities: accuracy_mean (all window-frames), accuracy_last
    (frame K), auc, auc_benchmark, f1, precision, recall, ece, accuracy_per_frame (paper), and the
    same for the `onset` windows (not crossing at the last observed frame) and the `crossing` ones."""
    labels, prob = np.asarray(labels), np.asarray(prob, dtype=np.float64)
    weights = video_draws(videos, draws, seed)  # (draws, W)
    flat = _scores(labels, prob)
    last = _scores(labels[:, -1], prob[:, -1]) if labels.ndim == 2 else flat
    replicates: dict[str, Any] = {name: [] for name in (*SCALARS, "accuracy_mean", "accuracy_last")}
    per_frame: list[np.ndarray] = []
    correct = ((prob > 0.5) == (labels == 1)).reshape(len(labels), -1)  # (W, K)
    for w in weights:
        values = flat.metrics(w)
        for name in SCALARS:
            replicates[name].append(values[name])
        replicates["accuracy_mean"].append(values["accuracy"])
        replicates["accuracy_last"].append(last.metrics(w)["accuracy"])
        total = w.sum()
        per_frame.append((w[:, None] * correct).sum(0) / total if total else np.full(correct.shape[1], np.nan))
    if labels.ndim == 2:
        frames = np.stack(per_frame) if per_frame else np.zeros((0, labels.shape[1]))
        replicates["accuracy_per_frame"] = [[float(v) for v in frames[:, k] if np.isfinite(v)]
                                            for k in range(labels.shape[1])]
    if subsets and onset is not None:
        flags = np.asarray(onset, dtype=bool)
        for name, chosen in (("onset", flags), ("crossing", ~flags)):
            if chosen.any():
                replicates[name] = metric_replicates(labels[chosen], prob[chosen], np.asarray(videos)[chosen],
                                                     None, draws, seed, subsets=False)
    return replicates


def combine(replicates: list[dict[str, Any]]) -> dict[str, Any]:
    """The replicates of several bootstraps (e.g. cross-validation repeats) as one set of draws."""
    out: dict[str, Any] = {}
    for key, first in replicates[0].items():
        values = [r[key] for r in replicates if key in r]
        if isinstance(first, dict):
            out[key] = combine(values)
        elif first and isinstance(first[0], list):  # per-frame: a list of draws per frame
            out[key] = [sum((v[k] for v in values), []) for k in range(len(first))]
        else:
            out[key] = sum(values, [])
    return out


def differences(first: dict[str, Any], second: dict[str, Any]) -> dict[str, Any]:
    """Draw by draw `first` - `second` of two replicate sets made with the same draws (the same windows,
    videos and seed): a paired bootstrap, whose interval is far narrower than either set's when the two
    models err on the same videos. Draws where either metric is undefined are left out."""
    out: dict[str, Any] = {}
    for key, values in first.items():
        if key not in second:
            continue
        other = second[key]
        if isinstance(values, dict):
            out[key] = differences(values, other)
        elif values and isinstance(values[0], list):
            continue  # per-frame lists hold only the defined draws, no longer aligned
        else:
            out[key] = [a - b if a is not None and b is not None else None for a, b in zip(values, other)]
    return out


def summarise(replicates: dict[str, Any]) -> dict[str, Any]:
    """Replicates -> intervals: every metric {"mean", "ci95", "draws"}, per-frame ones as lists of them."""
    out: dict[str, Any] = {}
    for key, values in replicates.items():
        if isinstance(values, dict):
            out[key] = summarise(values)
        elif values and isinstance(values[0], list):
            out[key] = [interval(frame) for frame in values]
        else:
            out[key] = interval(values)
    return out


def metric_intervals(labels: np.ndarray, prob: np.ndarray, videos: np.ndarray, onset: np.ndarray | None = None,
                     draws: int = DRAWS, seed: int = 0) -> dict[str, Any]:
    """`summarise(metric_replicates(...))`: each metric {"mean", "ci95"} of a video bootstrap."""
    return summarise(metric_replicates(labels, prob, videos, onset, draws, seed))
