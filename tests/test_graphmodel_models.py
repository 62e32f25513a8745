"""The graph model: adjacency formula, shapes, gradients, padding, overfitting, a planted rule."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from support.model_inputs import random_model_inputs, small_model_config
from torch.nn import functional as F

from stipgraph.graphmodel.models.graph import OUTPUT_KEYS, GraphIntentModel
from stipgraph.graphmodel.models.layers import build_adjacency, normalise_adjacency

torch.set_num_threads(2)


def random_inputs(batch=3, frames=5, n_objects=4, dims=(6, 4, 5), seed=0):
    return random_model_inputs(batch, frames, n_objects, dims, seed, present_objects=1)


small_config = small_model_config


def test_adjacency_matches_paper_formula():
    # context weight 0.3; objects 0.5 and 0.9 real, 0.7 padded
    weights = torch.tensor([[[0.3, 0.5, 0.7, 0.9]]])
    mask = torch.tensor([[[True, False, True]]])
    expected = torch.tensor(
        [
            [1.0, 0.3, 0.5, 0.0, 0.9],
            [0.3, 1.0, 0.0, 0.0, 0.0],
            [0.5, 0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 0.0, 0.0],
            [0.9, 0.0, 0.0, 0.0, 1.0],
        ]
    )
    adjacency = build_adjacency(weights, mask)
    assert adjacency.shape == (1, 1, 5, 5)
    torch.testing.assert_close(adjacency[0, 0], expected)
    # paper: symmetric, A[i, j] = 1 if i == j, w_j if i = 1 (the pedestrian) and j != 1, else 0
    n = 5
    w = [None, 0.3, 0.5, 0.7, 0.9]
    real = [True, True, True, False, True]
    for i in range(n):
        for j in range(n):
            lo, hi = min(i, j), max(i, j)
            if not (real[i] and real[j]):
                value = 0.0
            elif i == j:
                value = 1.0
            elif lo == 0:
                value = w[hi]
            else:
                value = 0.0
            assert adjacency[0, 0, i, j].item() == pytest.approx(value)


def test_row_normalisation():
    adjacency = build_adjacency(torch.tensor([[[0.3, 0.5, 0.7, 0.9]]]), torch.tensor([[[True, False, True]]]))
    assert torch.equal(normalise_adjacency(adjacency, "none"), adjacency)
    row = normalise_adjacency(adjacency, "row")[0, 0]
    torch.testing.assert_close(row.sum(-1), torch.tensor([1.0, 1.0, 1.0, 0.0, 1.0]))
    torch.testing.assert_close(row[0], torch.tensor([1.0, 0.3, 0.5, 0.0, 0.9]) / 2.7)
    torch.testing.assert_close(row[1], torch.tensor([0.3, 1.0, 0.0, 0.0, 0.0]) / 1.3)
    with pytest.raises(ValueError):
        normalise_adjacency(adjacency, "symmetric")


@pytest.mark.parametrize("adjacency_norm", ["row", "none"])
def test_shapes_and_finite_gradients_on_every_parameter(adjacency_norm):
    model = GraphIntentModel(small_config(adjacency_norm=adjacency_norm))
    inputs = random_inputs()
    out = model(**inputs)
    assert tuple(out) == OUTPUT_KEYS
    assert out["future_logits"].shape == (3, 7)
    assert out["observed_logits"].shape == (3, 5)
    assert out["aux_logits"].shape == (3, 5, 5)
    assert out["edge_weights"].shape == (3, 5, 5)
    loss = out["future_logits"].sum() + out["observed_logits"].sum() + out["aux_logits"].sum()
    loss.backward()
    for name, parameter in model.named_parameters():
        assert parameter.grad is not None, name
        assert torch.isfinite(parameter.grad).all(), name
        assert parameter.grad.abs().sum() > 0, name


def test_separate_graph_weights_and_no_graph():
    assert len(GraphIntentModel(small_config(shared_graph_weights=False, graph_layers=3)).graph_weights) == 3
    assert len(GraphIntentModel(small_config(graph_layers=2)).graph_weights) == 1
    model = GraphIntentModel(small_config(graph_layers=0))
    assert model(**random_inputs())["future_logits"].shape == (3, 7)


def test_edge_weights_follow_formula_and_ignore_padding():
    model = GraphIntentModel(small_config()).eval()
    inputs = random_inputs()
    out = model(**inputs)
    mask = inputs["object_mask"]
    weights = out["edge_weights"]
    assert torch.all(weights[..., 1:][~mask] == 0)
    # sigmoid of a dot product of two ReLUs is at least 1/2
    assert torch.all(weights[..., 1:][mask] >= 0.5) and torch.all(weights[..., 0] >= 0.5)
    # recompute w_i = sigmoid(ReLU(P[v_a, s_i]) . ReLU(Q v_o(i))) from the submodules

    def std(name: str, x: torch.Tensor) -> torch.Tensor:
        return (x - getattr(model, f"{name}_mean")) / getattr(model, f"{name}_std")

    v_a, _ = model.pedestrian_gru(model.embed_pedestrian(std("pedestrian", inputs["pedestrian"])))
    v_o = model.embed_object(std("objects", inputs["objects"]))
    s = std("spatial", inputs["spatial"])
    b, t, i = 1, 2, 0
    key = F.relu(model.edge_pedestrian(torch.cat([v_a[b, t], s[b, t, i]])))
    value = F.relu(model.edge_object(v_o[b, t, i]))
    assert weights[b, t, 1 + i].item() == pytest.approx(torch.sigmoid(key @ value).item(), rel=1e-5)
    # padded objects do not change any output
    changed = dict(inputs)
    changed["objects"] = inputs["objects"].clone()
    changed["spatial"] = inputs["spatial"].clone()
    changed["objects"][~mask] = 100.0
    changed["spatial"][~mask] = -100.0
    again = model(**changed)
    for key_name in OUTPUT_KEYS:
        torch.testing.assert_close(again[key_name], out[key_name])
    # real objects do
    changed["objects"][mask] += 1.0
    assert not torch.allclose(model(**changed)["future_logits"], out["future_logits"])


def test_shorter_horizon_is_a_prefix():
    model = GraphIntentModel(small_config()).eval()
    inputs = random_inputs()
    full = model(**inputs)["future_logits"]
    short = model(**inputs, horizon_frames=3)["future_logits"]
    torch.testing.assert_close(short, full[:, :3])
    with pytest.raises(ValueError):
        model(**inputs, horizon_frames=8)


def test_feature_stats_standardise_inputs():
    model = GraphIntentModel(small_config()).eval()
    inputs = random_inputs()
    stats = {
        "pedestrian": (torch.full((6,), 3.0), torch.full((6,), 2.0)),
        "context": (torch.zeros(4), torch.ones(4)),
        "objects": (torch.zeros(5), torch.ones(5)),
        "spatial": (torch.zeros(8), torch.ones(8)),
        "context_spatial": (torch.zeros(8), torch.zeros(8)),  # zero std is replaced by 1
    }
    reference = model(**inputs)["future_logits"]
    model.set_feature_stats(stats)
    shifted = dict(inputs, pedestrian=inputs["pedestrian"] * 2.0 + 3.0)
    torch.testing.assert_close(model(**shifted)["future_logits"], reference)
    assert "pedestrian_mean" in model.state_dict()


@pytest.mark.slow
def test_overfits_a_handful_of_samples():
    torch.manual_seed(0)
    model = GraphIntentModel(small_config(hidden_size=32))
    inputs = random_inputs(batch=8, frames=6, seed=1)
    targets = (torch.rand(8, 7, generator=torch.Generator().manual_seed(2)) > 0.5).float()
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-2)
    losses = []
    for _ in range(150):
        optimiser.zero_grad()
        loss = F.binary_cross_entropy_with_logits(model(**inputs)["future_logits"], targets)
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    assert losses[-1] < 0.1 * losses[0]


def approaching_scenes(n, frames, seed):
    """Label 1 iff the one relevant object approaches the pedestrian from the left.

    Negatives approach from the right or move away to the left, so neither the side nor
    the speed alone decides: the rule needs the direction of motion over time.
    """
    rng = np.random.default_rng(seed)
    labels = rng.integers(0, 2, n)
    kind = rng.integers(0, 2, n)  # which negative
    t = np.arange(frames) / (frames - 1)
    start = rng.uniform(0.4, 0.7, n)[:, None]
    speed = rng.uniform(0.25, 0.35, n)[:, None]
    approach_left = -start + speed * t
    approach_right = start - speed * t
    away_left = -(start - speed) - speed * t
    dx = np.where(labels[:, None] == 1, approach_left, np.where(kind[:, None] == 0, approach_right, away_left))
    dx = dx + rng.normal(0, 0.02, dx.shape)
    n_objects = 3
    spatial = rng.normal(0, 0.3, (n, frames, n_objects, 8))
    spatial[:, :, 0, 4] = dx  # dx_c of the relevant object
    spatial[:, :, 0, 0] = dx - 0.05
    spatial[:, :, 0, 2] = dx + 0.05
    objects = rng.normal(0, 1, (n, frames, n_objects, 5))
    objects[:, :, 0, 0] = dx  # a union-box descriptor carries the relative position too
    objects[:, :, 0, 1] = 1.0
    objects[:, :, 1:, 1] = -1.0
    mask = np.ones((n, frames, n_objects), dtype=bool)
    mask[:, :, 2] = rng.random((n, frames)) > 0.5

    def as_tensor(a: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(a, dtype=torch.float32)

    inputs = {
        "pedestrian": as_tensor(rng.normal(0, 1, (n, frames, 6))),
        "context": as_tensor(rng.normal(0, 1, (n, frames, 4))),
        "objects": as_tensor(objects),
        "spatial": as_tensor(spatial),
        "object_mask": torch.as_tensor(mask),
        "context_spatial": as_tensor(rng.normal(0, 1, (n, frames, 8))),
    }
    return inputs, torch.as_tensor(labels, dtype=torch.float32)


@pytest.mark.slow
def test_learns_a_planted_rule_well_above_chance():
    torch.manual_seed(0)
    frames, horizon = 8, 4
    train_inputs, train_labels = approaching_scenes(768, frames, seed=0)
    test_inputs, test_labels = approaching_scenes(256, frames, seed=1)
    model = GraphIntentModel(small_config(hidden_size=32, horizon_frames=horizon))
    optimiser = torch.optim.Adam(model.parameters(), lr=3e-3)
    generator = torch.Generator().manual_seed(0)
    for _ in range(30):
        order = torch.randperm(len(train_labels), generator=generator)
        for batch in order.split(64):
            optimiser.zero_grad()
            logits = model(**{k: v[batch] for k, v in train_inputs.items()})["future_logits"]
            target = train_labels[batch, None].expand(-1, horizon)
            F.binary_cross_entropy_with_logits(logits, target).backward()
            optimiser.step()
    model.eval()
    with torch.no_grad():
        prob = torch.sigmoid(model(**test_inputs)["future_logits"][:, -1])
    accuracy = ((prob > 0.5).float() == test_labels).float().mean().item()
    assert accuracy > 0.9, accuracy  # chance is about 0.5
