"""Video bootstrap: a weighted draw equals the metrics of the resampled set; intervals hold their mean."""

from __future__ import annotations

import numpy as np
import pytest

from stipgraph.graphmodel.scoring.bootstrap import BinaryScores, interval, metric_intervals, video_draws
from stipgraph.graphmodel.scoring.metrics import binary_metrics, paper_metrics


def scored(n_windows=60, frames=5, seed=0):
    rng = np.random.default_rng(seed)
    labels = rng.integers(0, 2, (n_windows, frames))
    prob = np.clip(labels * 0.3 + rng.uniform(0, 0.7, (n_windows, frames)), 0, 1)
    prob[:5] = 0.5  # exact ties and the threshold itself
    videos = np.array([f"v{i % 12}" for i in range(n_windows)])
    return labels, prob, videos


def test_a_weighted_draw_equals_the_metrics_of_the_resampled_windows():
    labels, prob, videos = scored()
    weights = video_draws(videos, 20, seed=3)
    scores = BinaryScores(labels.reshape(-1), prob.reshape(-1), np.repeat(np.arange(len(labels)), labels.shape[1]))
    for w in weights:
        chosen = np.repeat(np.arange(len(labels)), w)  # each window as often as its video was drawn
        expected = binary_metrics(labels[chosen], prob[chosen])
        got = scores.metrics(w)
        for name in ("accuracy", "auc", "auc_benchmark", "f1", "precision", "recall", "ece"):
            assert got[name] == pytest.approx(expected[name], abs=1e-12), name


def test_draws_resample_videos_not_windows():
    videos = np.array(["a", "a", "a", "b", "c"])
    weights = video_draws(videos, 50, seed=0)
    assert weights.shape == (50, 5)
    assert np.all(weights[:, 0] == weights[:, 1]) and np.all(weights[:, 1] == weights[:, 2])
    assert np.all(weights[:, [0, 3, 4]].sum(axis=1) == 3)  # three videos drawn per replicate


def test_intervals_contain_their_mean_and_the_point_estimate_is_inside():
    labels, prob, videos = scored(200, 4, seed=1)
    onset = labels[:, 0] == 0
    result = metric_intervals(labels, prob, videos, onset, draws=300, seed=0)
    point = paper_metrics(labels, prob, onset)
    for name in ("accuracy_mean", "accuracy_last", "auc", "f1", "ece"):
        low, high = result[name]["ci95"]
        assert low <= result[name]["mean"] <= high, name
        assert low <= point[name] <= high, name
    assert len(result["accuracy_per_frame"]) == 4 and {"onset", "crossing"} <= set(result)
    assert result["onset"]["auc"]["ci95"][0] <= point["onset"]["auc"] <= result["onset"]["auc"]["ci95"][1]
    narrow = metric_intervals(np.tile(labels, (4, 1)), np.tile(prob, (4, 1)),
                              np.concatenate([videos + f"_{i}" for i in range(4)]), draws=300, seed=0)

    def width(r: dict) -> float:
        return r["auc"]["ci95"][1] - r["auc"]["ci95"][0]

    assert width(narrow) < width(result)  # four times the videos, a narrower interval
    assert interval([None, None]) is None
