"""The online step of the graph model: frame by frame over staggered chains, the same future logits as
`GraphIntentModel.forward` on the window of the last T rows (or every row so far, before T) for every
switch the step supports."""

from __future__ import annotations

import pytest
import torch
from support.model_inputs import build_model, random_model_inputs, small_model_config

from stipgraph.graphmodel.models.online import OnlineGraphStep, supports_online_step

torch.set_num_threads(1)
ROWS, OBS = 13, 5
STARTS = (0, 2, 3)
"""Global step at which each of the three pedestrians appears (their rows run from 0 from there)."""


def window_start(row: int, obs: int, stride: int) -> int:
    """First row of the window the step reads out at `row`: the oldest live chain's."""
    first = max(row - obs + 1, 0)
    return -(-first // stride) * stride


def stream(step: OnlineGraphStep, inputs: dict[str, torch.Tensor]) -> dict[tuple[int, int], tuple]:
    """Feed every pedestrian's rows through the step, pedestrians joining at STARTS; -> (b, row) -> (logits, complete)."""
    count = inputs["pedestrian"].shape[0]
    state = step.initial_state(count)
    history = step.initial_box_history(count)
    found = {}
    for tick in range(ROWS + max(STARTS)):
        present = [b for b in range(count) if 0 <= tick - STARTS[b] < ROWS]
        rows = torch.tensor([tick - STARTS[b] for b in present])
        index = torch.tensor(present)
        frame = {name: inputs[name][index, rows] for name in step.frame_inputs}
        args = [frame[name] for name in step.frame_inputs] + [rows, state[index]]
        if step.history:
            args.append(history[index])
        with torch.inference_mode():
            out = step(*args)
        state[index] = out[2]
        if step.history:
            history[index] = out[3]
        for position, b in enumerate(present):
            found[(b, int(rows[position]))] = (out[0][position], bool(out[1][position]))
    return found


VARIANTS = [
    {},
    {"graph_layers": 1},
    {"graph_layers": 3, "shared_graph_weights": False},
    {"graph_layers": 0},
    {"adjacency_norm": "none"},
    {"graph_type": "fully_connected"},
    {"graph_type": "fully_connected", "fully_connected_edges": "uniform"},
    {"pedestrian_gru": False},
    {"context_gru": True},
    {"context_gru": True, "graph_layers": 0},
    {"features": "pedestrian_only"},
    {"features": "with_object_class", "n_object_classes": 3},
    {"future_head": "switching"},
    {"box_motion": True},
    {"ego_motion": True},
    {"pedestrian_skip": True},
    {"ego_motion": True, "box_motion": True, "pedestrian_skip": True, "future_head": "switching"},
    {"model": "concat"},
    {"model": "concat", "ego_motion": True},
    {"model": "concat", "box_motion": True, "future_head": "switching"},
    {"future_head": "switching", "wide": True},
    {"wide": True, "box_motion": True},
    {"ego_motion": True, "box_motion": True, "pedestrian_skip": True, "future_head": "switching", "wide": True},
    {"ego_motion": True, "box_motion": True, "future_head": "switching", "wide": True, "wide_start": True},
    {"features": "pedestrian_only", "future_head": "switching", "wide": True, "wide_start": True},
    {"appearance_width": 3, "pedestrian_inputs": "appearance"},
    {"appearance_width": 2, "pedestrian_inputs": "appearance", "box_motion": True, "ego_motion": True,
     "future_head": "switching", "wide": True},
]


@pytest.mark.parametrize("stride", [1, 2])
@pytest.mark.parametrize("switches", VARIANTS, ids=lambda s: ",".join(f"{k}={v}" for k, v in s.items()) or "paper")
def test_step_equals_forward_on_each_window(switches, stride):
    torch.manual_seed(0)
    model = build_model(small_model_config(**switches)).eval()
    with torch.no_grad():  # non-trivial standardisation, as a trained model has
        for name in ("pedestrian", "context", "objects", "spatial", "context_spatial"):
            getattr(model, f"{name}_mean").uniform_(-0.5, 0.5)
            getattr(model, f"{name}_std").uniform_(0.5, 2.0)
        if model.wide is not None:  # a wide path that shifts: its output layer starts at zero
            model.summary_mean.uniform_(-0.5, 0.5)
            model.summary_std.uniform_(0.5, 2.0)
            model.wide[2].weight.normal_(0.0, 0.1)
            model.wide[2].bias.normal_(0.0, 0.1)
        if model.wide_start is not None:
            model.wide_start[2].weight.normal_(0.0, 0.3)
            model.wide_start[2].bias.normal_(0.0, 0.3)
    classes = switches.get("n_object_classes")
    inputs = random_model_inputs(batch=len(STARTS), frames=ROWS, seed=1, present_objects=1,
                                 object_classes=classes if classes else 0)
    if model.wide is not None:  # boxes a camera sees (its summary divides by box heights): a random walk
        walk = torch.randn(len(STARTS), ROWS, 2, generator=torch.Generator().manual_seed(2)).cumsum(1) * 0.01
        low = torch.tensor([0.4, 0.3]) + walk
        size = torch.tensor([0.05, 0.15]) * (1.0 + torch.arange(ROWS).view(1, -1, 1) * 0.02)
        inputs["context_spatial"][..., :4] = torch.tensor([0.0, 0.0, 1.0, 1.0]) - torch.cat([low, low + size], -1)
    step = OnlineGraphStep(model, OBS, stride=stride)
    found = stream(step, inputs)
    worst = 0.0
    for (b, row), (logits, complete) in found.items():
        start = window_start(row, OBS, stride)
        assert complete == (row - start + 1 == OBS)
        window = {name: value[b : b + 1, start : row + 1] for name, value in inputs.items()}
        with torch.inference_mode():
            expected = model(**window)["future_logits"][0]
        worst = max(worst, float((logits - expected).abs().max()))
    assert worst < 1e-5, worst


def test_chain_count_and_refusals():
    model = build_model(small_model_config()).eval()
    assert OnlineGraphStep(model, 30).chains == 30 and OnlineGraphStep(model, 30, stride=4).chains == 8
    assert supports_online_step(model)
    assert not supports_online_step(build_model(small_model_config(temporal=False)))
    assert not supports_online_step(build_model(small_model_config(model="cnn1d")))
    with pytest.raises(ValueError, match="stride"):
        OnlineGraphStep(model, 5, stride=6)
