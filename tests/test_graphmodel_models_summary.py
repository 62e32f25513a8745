"""The graph model's wide path: `window_summary` equals boosted_switching's numpy window features (on whole
windows and on shorter windows padded by their first row), and training standardises it by the train windows
and penalises it (and its start MLP) by its own weight decay."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from support.online_runs import train_run

from stipgraph.graphmodel.training import rundir
from stipgraph.graphmodel.models import classical
from stipgraph.graphmodel.models.summary import SUMMARY_DIM, window_summary

torch.set_num_threads(1)


def walking_boxes(count: int, frames: int, seed: int) -> np.ndarray:
    """(count, frames, 4) image-normalised boxes drifting and growing as a pedestrian's do."""
    rng = np.random.default_rng(seed)
    low = rng.uniform(0.1, 0.6, (count, 1, 2)) + rng.normal(0, 0.01, (count, frames, 2)).cumsum(1)
    size = rng.uniform(0.02, 0.2, (count, 1, 2)) * np.exp(rng.normal(0, 0.02, (count, frames, 1)).cumsum(1))
    return np.concatenate([low, low + size], axis=-1)


def as_spatial(boxes: np.ndarray) -> torch.Tensor:
    """Boxes -> the context_spatial rows they are read back from (the rest of each row is irrelevant noise)."""
    spatial = np.random.default_rng(0).normal(size=(*boxes.shape[:2], 8))
    spatial[..., :4] = np.array([0.0, 0.0, 1.0, 1.0]) - boxes
    return torch.tensor(spatial, dtype=torch.float32)


def numpy_summary(boxes: np.ndarray) -> np.ndarray:
    return np.concatenate([classical.motion_features(boxes), classical.ego_lateral_features(boxes)], axis=1)


@pytest.mark.parametrize("frames", [1, 2, 3, 16, 30])
def test_summary_equals_the_numpy_window_features(frames):
    boxes = walking_boxes(9, frames, seed=frames)
    expected = numpy_summary(boxes)
    found = window_summary(as_spatial(boxes)).numpy()
    assert found.shape == expected.shape == (9, SUMMARY_DIM)
    assert np.abs(found - expected).max() <= 1e-4 * (1.0 + np.abs(expected)).max()


@pytest.mark.parametrize("length", [1, 2, 5, 29])
def test_a_shorter_window_padded_by_its_first_row_has_its_own_summary(length):
    boxes = walking_boxes(4, length, seed=length)
    padded = np.concatenate([np.repeat(boxes[:, :1], 30 - length, axis=1), boxes], axis=1)
    found = window_summary(as_spatial(padded), torch.full((4,), length)).numpy()
    expected = numpy_summary(boxes)
    assert np.abs(found - expected).max() <= 1e-4 * (1.0 + np.abs(expected)).max()
    if 1 < length < 29:  # read as a whole 30-row window, the padding changes its motion
        whole = window_summary(as_spatial(padded)).numpy()
        assert np.abs(whole - expected).max() > 1e-3


@pytest.mark.slow
def test_training_standardises_and_penalises_the_wide_path(tiny_cache, tmp_path):
    run_dir = train_run(tiny_cache, tmp_path / "run", future_head="switching", wide=True, wide_start=True,
                        wide_weight_decay=0.05)
    model = rundir.load_run(run_dir).network
    assert model.wide is not None and model.wide_start is not None and model.config.wide_weight_decay == 0.05
    assert not torch.allclose(model.summary_std, torch.ones(SUMMARY_DIM))
    assert float(model.wide[2].weight.detach().abs().sum()) > 0  # trained away from its zero start
    assert float(model.wide_start[2].weight.detach().abs().sum()) > 0
    groups = torch.load(run_dir / rundir.LAST_FILE, map_location="cpu", weights_only=True)["optimiser"]["param_groups"]
    wide_count = sum(parameter.numel() > 0 for module in (model.wide, model.wide_start)
                     for parameter in module.parameters())
    assert [group["weight_decay"] for group in groups][1] == 0.05 and len(groups[1]["params"]) == wide_count
