"""Metrics on hand-computed cases: ECE, AUC vs benchmark AUC, accuracy_mean vs accuracy_last."""

from __future__ import annotations

import numpy as np
import pytest

from stipgraph.graphmodel.scoring.metrics import (
    PAPER_KEYS,
    benchmark_metrics,
    binary_metrics,
    expected_calibration_error,
    paper_metrics,
)


def test_ece_one_sample_per_bin():
    # conf 0.9, 0.8, 0.6, 0.7; correct 1, 1, 1, 0 -> (0.1 + 0.2 + 0.4 + 0.7) / 4
    y = [1, 0, 1, 0]
    p = [0.9, 0.2, 0.6, 0.7]
    assert expected_calibration_error(y, p) == pytest.approx(0.35)


def test_ece_shared_bin():
    # both confidences in (0.9, 1.0]: accuracy 0.5, mean confidence 0.935
    assert expected_calibration_error([1, 0], [0.95, 0.92]) == pytest.approx(0.435)
    assert expected_calibration_error([1, 0], [1.0, 0.0]) == pytest.approx(0.0)


def test_binary_metrics_hand_case():
    result = binary_metrics([0, 0, 1, 1], [0.1, 0.6, 0.4, 0.9])
    assert result["accuracy"] == pytest.approx(0.5)
    assert result["auc"] == pytest.approx(0.75)  # 3 of 4 positive/negative pairs ordered
    assert result["auc_benchmark"] == pytest.approx(0.5)  # rounded scores [0, 1, 0, 1]
    assert result["precision"] == pytest.approx(0.5)
    assert result["recall"] == pytest.approx(0.5)
    assert result["f1"] == pytest.approx(0.5)
    assert result["samples"] == 4


def test_half_rounds_down_like_np_round():
    result = binary_metrics([0, 1], [0.5, 0.5])
    assert result["accuracy"] == pytest.approx(0.5)
    assert result["recall"] == 0.0


def test_single_class_auc_is_none():
    result = binary_metrics([1, 1, 1], [0.2, 0.7, 0.9])
    assert result["auc"] is None and result["auc_benchmark"] is None
    assert result["accuracy"] == pytest.approx(2 / 3)


def test_empty_is_none():
    result = binary_metrics([], [])
    assert result["samples"] == 0 and result["accuracy"] is None and result["ece"] is None


def test_paper_metrics_mean_vs_last_and_onset():
    y = np.array([[0, 1, 1], [0, 0, 0]])
    p = np.array([[0.2, 0.8, 0.4], [0.6, 0.1, 0.3]])
    # correct [[1, 1, 0], [0, 1, 1]]
    result = paper_metrics(y, p, onset=[True, False])
    assert set(PAPER_KEYS) <= set(result) and "onset" in result
    assert result["samples"] == 2
    assert result["accuracy_per_frame"] == pytest.approx([0.5, 1.0, 0.5])
    assert result["accuracy_mean"] == pytest.approx(4 / 6)
    assert result["accuracy_last"] == pytest.approx(0.5)
    assert result["confidence_per_frame"] == pytest.approx([0.7, 0.85, 0.65])
    onset = result["onset"]
    assert onset["samples"] == 1
    assert onset["accuracy_mean"] == pytest.approx(2 / 3)
    assert onset["accuracy_last"] == pytest.approx(0.0)


def test_paper_metrics_empty_onset():
    result = paper_metrics(np.ones((2, 2)), np.full((2, 2), 0.9), onset=[False, False])
    assert result["onset"]["samples"] == 0
    assert result["onset"]["accuracy_mean"] is None
    assert result["auc"] is None


def test_benchmark_metrics_accuracies_agree():
    result = benchmark_metrics([0, 0, 1, 1], [0.1, 0.6, 0.4, 0.9], onset=[True, True, False, True])
    assert result["accuracy_mean"] == result["accuracy_last"] == pytest.approx(0.5)
    assert result["auc"] == pytest.approx(0.75)
    assert result["onset"]["samples"] == 3


def test_rejects_bad_input():
    with pytest.raises(ValueError):
        binary_metrics([0, 2], [0.1, 0.2])
    with pytest.raises(ValueError):
        binary_metrics([0, 1], [0.1, 1.2])
    with pytest.raises(ValueError):
        paper_metrics(np.zeros((2, 3)), np.zeros((2, 3)), onset=[True])
