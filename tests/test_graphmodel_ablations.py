"""Every ablation switch of `GraphIntentModel` changes the computation it names; concat; init; aux weights."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from support.model_inputs import build_model, random_model_inputs, small_model_config

from stipgraph.cache.spatial import context_spatial_vectors, spatial_vector
from stipgraph.errors import InputError
from stipgraph.graphmodel.settings.config import CrossingTrainConfig, aux_loss_weights
from stipgraph.graphmodel.settings.model import ModelConfig, architecture_config
from stipgraph.graphmodel.models.graph import CONTRACT_KEYS, GraphIntentModel
from stipgraph.graphmodel.models.layers import (
    boxes_from_spatial,
    build_adjacency,
    build_full_adjacency,
    pairwise_spatial,
    switching_logits,
)
from stipgraph.graphmodel.models.motion import _asinh, box_motion, chain_motion, ego_motion
from stipgraph.graphmodel.settings.options import train_config
from stipgraph.graphmodel.training.rundir import initialise_from
from stipgraph.protocols import AUX_NAMES

torch.set_num_threads(2)


def inputs(batch=3, frames=5, n_objects=4, dims=(6, 4, 5), seed=0, n_classes=3):
    return random_model_inputs(batch, frames, n_objects, dims, seed, present_objects=2, object_classes=n_classes)


def config(**kwargs) -> ModelConfig:
    return small_model_config(**{"n_object_classes": 3, **kwargs})


def model_of(seed=0, **kwargs) -> GraphIntentModel:
    torch.manual_seed(seed)
    return build_model(config(**kwargs)).eval()


def param_names(model) -> set[str]:
    return {name for name, _ in model.named_parameters()}


def outputs(model, data):
    with torch.no_grad():
        return model(**data)


def transplant(source, target):
    """Copy the parameters the two models share by name and shape into `target`."""
    mine = target.state_dict()
    shared = {k: v for k, v in source.state_dict().items() if k in mine and mine[k].shape == v.shape}
    target.load_state_dict(shared, strict=False)
    return set(shared)


def assert_contract(out, batch=3, frames=5, horizon=7):
    assert set(CONTRACT_KEYS) <= set(out)
    assert out["future_logits"].shape == (batch, horizon)
    assert out["observed_logits"].shape == (batch, frames)
    assert out["aux_logits"].shape == (batch, frames, len(AUX_NAMES))
    for key in CONTRACT_KEYS:
        assert torch.isfinite(out[key]).all(), key


SWITCHES = [
    dict(graph_layers=0), dict(graph_layers=1), dict(graph_layers=3), dict(graph_layers=3, shared_graph_weights=False),
    dict(graph_type="fully_connected"), dict(graph_type="fully_connected", fully_connected_edges="uniform"),
    dict(temporal=False), dict(temporal=False, temporal_pool="mean"), dict(pedestrian_gru=False),
    dict(context_gru=True), dict(features="pedestrian_only"), dict(features="with_object_class"), dict(model="concat"),
    dict(model="concat", temporal=False), dict(features="pedestrian_only", temporal=False),
    dict(future_head="switching"), dict(model="concat", future_head="switching"), dict(box_motion=True),
]


@pytest.mark.parametrize("switches", SWITCHES, ids=lambda s: ",".join(f"{k}={v}" for k, v in s.items()))
def test_every_switch_keeps_the_contract_and_trains_every_parameter(switches):
    model = build_model(config(**switches))
    out = model(**inputs())
    assert_contract(out)
    loss = out["future_logits"].sum() + out["observed_logits"].sum() + out["aux_logits"].sum()
    loss.backward()
    for name, parameter in model.named_parameters():
        assert parameter.grad is not None and torch.isfinite(parameter.grad).all(), name
        assert parameter.grad.abs().sum() > 0, name


def test_graph_layers_and_weight_sharing_set_the_graph_parameters():
    counts = {layers: len(model_of(graph_layers=layers).graph_weights) for layers in range(4)}
    assert counts == {0: 0, 1: 1, 2: 1, 3: 1}
    assert len(model_of(graph_layers=3, shared_graph_weights=False).graph_weights) == 3
    data = inputs()
    results = {}
    for layers in range(4):
        model = model_of(graph_layers=layers)
        if layers:
            transplant(model_of(graph_layers=1), model)  # same W, only the number of convolutions differs
        results[layers] = outputs(model, data)["future_logits"]
    for a in range(4):
        for b in range(a + 1, 4):
            assert not torch.allclose(results[a], results[b]), (a, b)
    shared, separate = model_of(graph_layers=2), model_of(graph_layers=2, shared_graph_weights=False)
    transplant(shared, separate)
    torch.testing.assert_close(separate.graph_weights[0], shared.graph_weights[0])
    assert not torch.allclose(outputs(shared, data)["future_logits"], outputs(separate, data)["future_logits"])


def test_full_adjacency_adds_off_star_entries():
    weights = torch.tensor([[[0.3, 0.5, 0.7, 0.9]]])  # context, three objects (the second padded)
    mask = torch.tensor([[[True, False, True]]])
    pairs = torch.full((1, 1, 4, 4), 0.25)
    star = build_adjacency(weights, mask)[0, 0]
    full = build_full_adjacency(weights, pairs, mask)[0, 0]
    torch.testing.assert_close(full[0], star[0])  # the pedestrian's edges are the star's
    torch.testing.assert_close(full, full.T)
    real = [0, 1, 2, 4]
    for i in real[1:]:
        for j in real[1:]:
            assert full[i, j].item() == pytest.approx(1.0 if i == j else 0.25), (i, j)
            if i != j:
                assert star[i, j] == 0
    assert torch.all(full[3] == 0) and torch.all(full[:, 3] == 0)  # padding stays disconnected


def test_pairwise_spatial_matches_the_extractor():
    width, height = 1000.0, 500.0
    pedestrian = np.array([[100.0, 50.0, 300.0, 250.0]])
    objects = np.array([[400.0, 100.0, 450.0, 200.0], [50.0, 300.0, 120.0, 480.0]])
    spatial = torch.as_tensor(spatial_vector(pedestrian, objects, width, height))[None, None]  # (1, 1, 2, 8)
    context_spatial = torch.as_tensor(context_spatial_vectors(pedestrian, width, height))[None]  # (1, 1, 8)
    boxes = boxes_from_spatial(spatial, context_spatial)  # (1, 1, 3, 4)
    scale = np.array([width, height, width, height])
    np.testing.assert_allclose(boxes[0, 0, 1:].numpy(), objects / scale, atol=1e-6)
    np.testing.assert_allclose(boxes[0, 0, 0].numpy(), [0, 0, 1, 1], atol=1e-6)
    pairs = pairwise_spatial(boxes)[0, 0]  # (3, 3, 8)
    np.testing.assert_allclose(pairs[1, 2].numpy(), spatial_vector(objects[0], objects[1:], width, height)[0], atol=1e-6)
    image = np.array([0.0, 0.0, width, height])
    np.testing.assert_allclose(pairs[0, 1].numpy(), spatial_vector(image, objects[:1], width, height)[0], atol=1e-6)


@pytest.mark.parametrize("edges", ["learned", "uniform"])
def test_fully_connected_graph_changes_outputs_with_the_same_parameters(edges):
    star = model_of()
    full = model_of(graph_type="fully_connected", fully_connected_edges=edges)
    assert param_names(star) == param_names(full)  # the same learned functions, applied to more pairs
    full.load_state_dict(star.state_dict())
    data = inputs()
    a, b = outputs(star, data), outputs(full, data)
    torch.testing.assert_close(a["edge_weights"], b["edge_weights"])
    assert not torch.allclose(a["future_logits"], b["future_logits"])


def test_no_temporal_model_has_no_gru_and_pools_frames():
    last, mean = model_of(temporal=False), model_of(temporal=False, temporal_pool="mean")
    for model in (last, mean):
        assert not any(isinstance(m, torch.nn.GRU) for m in model.modules())
    mean.load_state_dict(last.state_dict())
    data = inputs()
    assert not torch.allclose(outputs(last, data)["future_logits"], outputs(mean, data)["future_logits"])
    # frame t's observed logit depends on frame t only
    changed = dict(data, pedestrian=data["pedestrian"].clone())
    changed["pedestrian"][:, 0] += 5.0
    a, b = outputs(last, data)["observed_logits"], outputs(last, changed)["observed_logits"]
    assert not torch.allclose(a[:, 0], b[:, 0])
    torch.testing.assert_close(a[:, 1:], b[:, 1:])
    assert any(isinstance(m, torch.nn.GRU) for m in model_of().modules())


def test_pedestrian_gru_switch():
    full, ablated = model_of(), model_of(pedestrian_gru=False)
    assert {n for n in param_names(full) if n.startswith("pedestrian_gru.")}
    assert not {n for n in param_names(ablated) if n.startswith("pedestrian_gru.")}
    assert param_names(ablated) < param_names(full)
    transplant(full, ablated)
    data = inputs()
    assert not torch.allclose(outputs(full, data)["future_logits"], outputs(ablated, data)["future_logits"])


def test_extra_context_gru_reads_the_refined_objects():
    base, extra = model_of(), model_of(context_gru=True)
    added = param_names(extra) - param_names(base)
    assert added and all(name.startswith(("extra_context_gru.", "aggregate_gru.")) for name in added | (
        param_names(base) - param_names(extra)))
    assert extra.aggregate_gru.input_size == 3 * 16 and base.aggregate_gru.input_size == 2 * 16
    with pytest.raises(ValueError):
        config(context_gru=True, features="pedestrian_only")


def test_pedestrian_only_ignores_context_and_objects():
    model = model_of(features="pedestrian_only")
    assert not {n for n in param_names(model) if n.startswith(("embed_context", "embed_object", "edge_", "context_gru"))}
    data = inputs()
    reference = outputs(model, data)
    assert "edge_weights" not in reference
    changed = dict(data, context=data["context"] + 3.0, objects=-data["objects"], spatial=data["spatial"] * 4.0,
                   object_mask=~data["object_mask"], context_spatial=data["context_spatial"] + 1.0,
                   object_class=(data["object_class"] + 1) % 3)
    again = outputs(model, changed)
    for key in CONTRACT_KEYS:
        torch.testing.assert_close(again[key], reference[key])
    moved = outputs(model, dict(data, pedestrian=data["pedestrian"] + 1.0))
    assert not torch.allclose(moved["future_logits"], reference["future_logits"])
    # the default model does read them
    default = model_of()
    assert not torch.allclose(outputs(default, changed)["future_logits"], outputs(default, data)["future_logits"])


def test_object_class_is_embedded_into_real_object_nodes():
    model = model_of(features="with_object_class")
    assert model.embed_class.num_embeddings == 3
    data = inputs()
    reference = outputs(model, data)["future_logits"]
    mask = data["object_mask"]
    padded_only = data["object_class"].clone()
    padded_only[~mask] = (padded_only[~mask] + 1) % 3
    torch.testing.assert_close(outputs(model, dict(data, object_class=padded_only))["future_logits"], reference)
    relabelled = data["object_class"].clone()
    relabelled[mask] = (relabelled[mask] + 1) % 3
    assert not torch.allclose(outputs(model, dict(data, object_class=relabelled))["future_logits"], reference)
    # the default model ignores classes, and a model that needs them says so
    default = model_of()
    torch.testing.assert_close(outputs(default, dict(data, object_class=relabelled))["future_logits"],
                               outputs(default, data)["future_logits"])
    with pytest.raises(ValueError, match="object_class"):
        model(**{k: v for k, v in data.items() if k != "object_class"})
    with pytest.raises(ValueError, match="n_object_classes"):
        config(features="with_object_class", n_object_classes=0)


def test_concat_has_no_graph_but_reads_real_objects():
    concat = model_of(model="concat")
    names = param_names(concat)
    assert not {n for n in names if n.startswith(("edge_", "graph_weights"))}
    assert {n for n in names if n.startswith("embed_union")}
    assert {"pedestrian_gru.weight_ih_l0", "context_gru.weight_ih_l0", "aggregate_gru.weight_ih_l0"} <= names
    data = inputs()
    reference = outputs(concat, data)
    assert "edge_weights" not in reference
    mask = data["object_mask"]
    padded = dict(data, objects=data["objects"].clone(), spatial=data["spatial"].clone())
    padded["objects"][~mask] = 50.0
    padded["spatial"][~mask] = -50.0
    torch.testing.assert_close(outputs(concat, padded)["future_logits"], reference["future_logits"])
    moved = dict(data, objects=data["objects"].clone())
    moved["objects"][mask] += 1.0
    assert not torch.allclose(outputs(concat, moved)["future_logits"], reference["future_logits"])


def test_initialise_graph_from_a_concat_checkpoint(tmp_path: Path):
    concat = model_of(seed=1, model="concat")
    concat.set_feature_stats({name: (torch.full((dim,), 0.5), torch.full((dim,), 2.0)) for name, dim in
                              (("pedestrian", 6), ("context", 4), ("objects", 5), ("spatial", 8),
                               ("context_spatial", 8))})
    run = tmp_path / "concat_run"
    run.mkdir()
    torch.save({"state_dict": concat.state_dict(), "config": {}, "epoch": 3}, run / "model.pt")
    graph = model_of(seed=2)
    before = {k: v.clone() for k, v in graph.state_dict().items()}
    loaded = initialise_from(graph, run)
    assert loaded == sorted(loaded)
    expected = {"embed_pedestrian.0.weight", "embed_object.0.weight", "embed_context.0.weight",
                "pedestrian_gru.weight_hh_l0", "context_gru.weight_ih_l0", "aggregate_gru.weight_ih_l0",
                "prediction_gru.weight_ih_l0", "future_head.weight", "pedestrian_mean", "spatial_std"}
    assert expected <= set(loaded)
    assert not any(name.startswith(("edge_", "graph_weights", "embed_union")) for name in loaded)
    state = graph.state_dict()
    for name in loaded:
        torch.testing.assert_close(state[name], concat.state_dict()[name])
    for name in set(state) - set(loaded):
        torch.testing.assert_close(state[name], before[name])
    assert initialise_from(model_of(seed=3), run / "model.pt") == loaded
    with pytest.raises(ValueError, match="matches"):
        torch.save({"state_dict": {"unrelated": torch.zeros(2)}}, tmp_path / "other.pt")
        initialise_from(graph, tmp_path / "other.pt")


def test_aux_loss_weights():
    equal = aux_loss_weights(0.2, None)
    assert len(equal) == len(AUX_NAMES) and sum(equal) == pytest.approx(0.2)
    assert len(set(equal)) == 1
    weighted = aux_loss_weights(1.0, {"look": 3.0, "nod": 0.0})
    assert weighted[AUX_NAMES.index("nod")] == 0.0
    assert weighted[AUX_NAMES.index("look")] == pytest.approx(3 * weighted[AUX_NAMES.index("action")])
    assert sum(weighted) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="unknown auxiliary"):
        aux_loss_weights(1.0, {"cross": 1.0})
    with pytest.raises(ValueError):
        train_config(cache=Path("c.h5"), out=Path("o"), aux_weights={"speed": 1.0}).resolved()


def test_train_config_round_trip_and_model_config_from_the_architecture(tmp_path: Path):
    cfg = train_config(cache=tmp_path / "c.h5", out=tmp_path / "run", graph_type="fully_connected", temporal=False,
                       features="with_object_class", init=tmp_path / "concat", aux_weights={"look": 2.0},
                       hidden_size=24).resolved()
    assert isinstance(cfg, CrossingTrainConfig) and cfg.architecture["hidden_size"] == 24
    again = CrossingTrainConfig.from_dict(cfg.to_dict())
    assert again == cfg and isinstance(again.init, Path)
    facts = {"pedestrian_dim": 6, "context_dim": 4, "object_dim": 5, "n_object_classes": 6}
    model_cfg = architecture_config(ModelConfig, "graph", cfg.architecture, facts, cfg.horizon_frames)
    assert (model_cfg.graph_type, model_cfg.temporal, model_cfg.features, model_cfg.hidden_size) == (
        "fully_connected", False, "with_object_class", 24)
    assert model_cfg.n_object_classes == 6 and model_cfg.horizon_frames == 30 and model_cfg.model == "graph"
    assert ModelConfig.from_dict(model_cfg.to_dict()) == model_cfg
    context = dict(cfg.architecture, features="with_context")
    assert architecture_config(ModelConfig, "graph", context, facts, 30).n_object_classes == 0
    for bad in (dict(graph_type="ring"), dict(features="pose"), dict(temporal_pool="max"), dict(graph_layers=9)):
        with pytest.raises(ValueError):
            architecture_config(ModelConfig, "graph", bad, facts, 30)
    with pytest.raises(ValueError, match="no setting trapezoid"):
        architecture_config(ModelConfig, "graph", {"trapezoid": (0,) * 8}, facts, 30)
    with pytest.raises(InputError, match="unknown model 'lstm'"):
        train_config(cache=tmp_path / "c.h5", out=tmp_path / "run", model="lstm")


def test_switching_logits_follow_the_two_state_formula():
    k = torch.arange(1, 6, dtype=torch.float64)
    never = torch.full((1, 5), -40.0, dtype=torch.float64)
    half = torch.zeros((1, 5), dtype=torch.float64)

    def prob(now: float, start: torch.Tensor, stop: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(switching_logits(torch.tensor([[now]], dtype=torch.float64),
                                              torch.stack([start, stop], dim=-1)))[0]

    torch.testing.assert_close(prob(-40.0, half, never), 1 - 0.5 ** k, atol=1e-4, rtol=0)  # not crossing: starts
    torch.testing.assert_close(prob(40.0, never, half), 0.5 ** k, atol=1e-4, rtol=0)  # crossing: stops
    torch.testing.assert_close(prob(0.0, never, never), torch.full((5,), 0.5, dtype=torch.float64))
    rising = prob(-2.0, torch.full((1, 5), -1.0, dtype=torch.float64), never)
    assert torch.all(rising[1:] > rising[:-1])


def test_switching_head_continues_the_observed_state():
    model = model_of(future_head="switching")
    assert model.future_head.out_features == 2
    with torch.no_grad():
        model.future_head.bias.fill_(-30.0)  # no start, no stop: the future is the last observed state
        model.future_head.weight.zero_()
    out = outputs(model, inputs())
    now = torch.sigmoid(out["observed_logits"][:, -1:]).expand(-1, 7)
    torch.testing.assert_close(torch.sigmoid(out["future_logits"]), now, atol=1e-4, rtol=0)
    short = outputs(model, dict(inputs(), horizon_frames=3))["future_logits"]
    torch.testing.assert_close(short, out["future_logits"][:, :3])
    with pytest.raises(ValueError):
        config(future_head="switching", temporal=False)


def test_box_motion_measures_the_approach_to_the_centre_line():
    width, height, frames = 1000.0, 500.0, 20
    x = np.linspace(100.0, 290.0, frames)  # left of the centre, moving right by 10 px a frame
    boxes = np.stack([x, np.full(frames, 100.0), x + 20.0, np.full(frames, 200.0)], axis=1)
    context_spatial = torch.as_tensor(context_spatial_vectors(boxes, width, height))[None]  # (1, T, 8)
    motion = box_motion(context_spatial, lags=(1, 5))
    assert motion.shape == (1, frames, 4 + 4 * 2)
    offset = (x + 10.0) / width - 0.5
    np.testing.assert_allclose(motion[0, :, 0].numpy(), offset, atol=1e-5)
    np.testing.assert_allclose(motion[0, :, 3].numpy(), np.log(0.2), atol=1e-5)  # log height fraction
    speed = 10.0 / width * 30.0  # image widths per second at 30 fps
    np.testing.assert_allclose(motion[0, 5:, 4].numpy(), speed, rtol=1e-3)  # lag 1: x offset change
    np.testing.assert_allclose(motion[0, 5:, 6].numpy(), -speed, rtol=1e-3)  # approaching: distance shrinks
    np.testing.assert_allclose(motion[0, 5:, 8].numpy(), speed, rtol=1e-3)  # lag 5
    assert motion[0, 0, 4:].abs().max() == 0  # the first frame has no history
    model = model_of(box_motion=True)
    assert model.embed_pedestrian[0].in_features == 6 + 4 + 4 * 3


def _boxes_of(centre_x: np.ndarray, heights: np.ndarray) -> np.ndarray:
    """(T, 4) pixel boxes of a 1000 x 500 image, feet on one line, width 0.4 of the height."""
    return np.stack([centre_x - 0.2 * heights, 400.0 - heights, centre_x + 0.2 * heights,
                     np.full_like(heights, 400.0)], axis=1)


def test_ego_motion_removes_the_drift_of_a_standing_pedestrian_and_measures_a_walker():
    width, height, frames = 1000.0, 500.0, 40
    growth = np.exp(np.linspace(0.0, 0.6, frames))  # the car approaches: the box grows
    heights = 80.0 * growth
    standing = 500.0 + (200.0 - 500.0) * growth  # left of centre, drifting outward as a fixed point does
    spatial = context_spatial_vectors(_boxes_of(standing, heights), width, height)
    still = ego_motion(torch.as_tensor(spatial)[None])
    assert still.shape == (1, frames, 3 * 5 + 3)
    assert float(still[0, :, :15].abs().max()) < 0.02  # no walking speed left, though the box moved 180 px
    walker_heights = np.full(frames, 100.0)
    walker = 300.0 + 5.0 * np.arange(frames)  # no ego motion; walks right (toward the centre) 5 px a frame
    moving = ego_motion(torch.as_tensor(context_spatial_vectors(_boxes_of(walker, walker_heights), width, height))[None])
    speed = (5.0 / width) / (100.0 / height) * 30.0  # per second: image widths per box height (image fraction)
    np.testing.assert_allclose(moving[0, 30:, 0].numpy(), np.arcsinh(speed), rtol=1e-4)  # lag 1
    np.testing.assert_allclose(moving[0, 30:, 1].numpy(), np.arcsinh(speed), rtol=1e-4)  # toward the centre line
    np.testing.assert_allclose(moving[0, 30:, 12].numpy(), np.arcsinh(speed), rtol=1e-4)  # lag 29
    np.testing.assert_allclose(moving[0, :, 15].numpy(), np.arcsinh(speed / 30.0 * np.arange(frames)), rtol=1e-4)  # summed
    padded = torch.cat([torch.as_tensor(spatial)[None, :1].expand(-1, 7, -1), torch.as_tensor(spatial)[None]], dim=1)
    torch.testing.assert_close(ego_motion(padded)[:, 7:], still)  # a repeated first frame adds nothing
    model = model_of(ego_motion=True, pedestrian_skip=True)
    assert model.embed_pedestrian[0].in_features == 6 + 18
    assert model.aggregate_gru.input_size == 3 * model.config.hidden_size


@pytest.mark.parametrize("box, ego", [(True, False), (False, True), (True, True)])
def test_chain_motion_is_each_chain_window_s_motion_at_its_last_frame(box, ego):
    generator = torch.Generator().manual_seed(4)
    rows = torch.rand(3, 45, 8, generator=generator) * 0.2 - torch.tensor([0.3, 0.5, 0.6, 0.2, 0, 0, 0, 0])
    first = torch.randint(0, 45, (3, 12), generator=generator)  # a history longer than every lag (T > 30)
    first[:, 0] = 0  # the whole history, and
    first[:, 1] = 44  # a window of the last row alone
    got = chain_motion(rows, first, box, ego)
    for p in range(3):
        for c in range(12):
            window = rows[p : p + 1, int(first[p, c]) :]
            expected = torch.cat(([box_motion(window)[0, -1]] if box else []) + ([ego_motion(window)[0, -1]] if ego else []))
            torch.testing.assert_close(got[p, c], expected, atol=1e-5, rtol=1e-5)


def test_asinh_of_an_onnx_export_is_asinh(monkeypatch):
    values = torch.cat([torch.linspace(-60.0, 60.0, 2001), torch.linspace(-1e-3, 1e-3, 101)])
    monkeypatch.setattr(torch.onnx, "is_in_onnx_export", lambda: True)
    torch.testing.assert_close(_asinh(values), torch.asinh(values), atol=1e-6, rtol=1e-6)


def test_neighbour_dropout_hides_the_whole_neighbourhood_in_training_only():
    model = model_of(neighbour_dropout=0.999999, dropout=0.0)
    data = inputs()
    other = dict(data, objects=data["objects"] + 5.0, context=data["context"] - 3.0, spatial=data["spatial"] * 2)
    model.train()
    torch.manual_seed(3)
    alone = model(**data)["future_logits"]
    torch.manual_seed(3)
    torch.testing.assert_close(model(**other)["future_logits"], alone)  # neighbours unseen
    model.eval()
    assert not torch.allclose(outputs(model, data)["future_logits"], outputs(model, other)["future_logits"])
    with pytest.raises(ValueError, match="neighbour_dropout"):
        config(neighbour_dropout=1.0)


def test_wide_path_shifts_the_switching_logits_by_its_output():
    plain, wide = model_of(future_head="switching"), model_of(future_head="switching", wide=True)
    data = inputs()
    base, start = outputs(plain, data), outputs(wide, data)
    torch.testing.assert_close(start["future_logits"], base["future_logits"])  # its output layer starts at zero
    with torch.no_grad():
        wide.wide[2].bias.copy_(torch.tensor([0.7, -0.4, 0.2]))
    shifted = outputs(wide, data)
    torch.testing.assert_close(shifted["now_logits"], base["now_logits"] + 0.7)
    torch.testing.assert_close(shifted["hazard_logits"], base["hazard_logits"] + torch.tensor([-0.4, 0.2]))
    with torch.no_grad():  # through its hidden layer, the window's box motion moves it
        wide.wide[2].weight.normal_()
    moved = dict(data, context_spatial=data["context_spatial"] + torch.linspace(0.0, 0.05, 5).view(1, -1, 1))
    assert not torch.allclose(outputs(wide, moved)["now_logits"] - outputs(plain, moved)["now_logits"],
                              outputs(wide, data)["now_logits"] - base["now_logits"])


def test_wide_start_shifts_the_start_logit_by_the_summary_and_the_last_frames_scene():
    switches = dict(future_head="switching", wide=True)
    wide, start = model_of(**switches), model_of(**switches, wide_start=True)
    data = inputs()
    base = outputs(wide, data)
    torch.testing.assert_close(outputs(start, data)["future_logits"], base["future_logits"])  # starts as no shift
    with torch.no_grad():
        start.wide_start[2].bias.fill_(0.5)
    shifted = outputs(start, data)
    torch.testing.assert_close(shifted["now_logits"], base["now_logits"])
    torch.testing.assert_close(shifted["hazard_logits"], base["hazard_logits"] + torch.tensor([0.5, 0.0]))
    with torch.no_grad():
        start.wide_start[2].weight.normal_()
    earlier, last = dict(data, context=data["context"].clone()), dict(data, context=data["context"].clone())
    earlier["context"][:, 0] += 1.0
    last["context"][:, -1] += 1.0

    def start_shift(values):
        return outputs(start, values)["hazard_logits"][..., 0] - outputs(wide, values)["hazard_logits"][..., 0]

    reference = start_shift(data)
    torch.testing.assert_close(start_shift(earlier), reference)  # only the last frame's scene is read
    assert not torch.allclose(start_shift(last), reference)
    for bad in (dict(wide_start=True), dict(wide_start=True, wide=True)):
        with pytest.raises(ValueError, match="wide_start"):
            config(**bad)


def test_wide_observed_shifts_each_observed_frames_logit_by_the_window_up_to_that_frame():
    switches = dict(future_head="switching", wide=True)
    wide, observed = model_of(**switches), model_of(**switches, wide_observed=True)
    with torch.no_grad():
        wide.wide[2].weight.normal_()
        wide.wide[2].bias.normal_()
    observed.load_state_dict(wide.state_dict())
    data = inputs()
    full, plain = outputs(observed, data), outputs(wide, data)
    torch.testing.assert_close(full["future_logits"], plain["future_logits"])  # the forecast is not changed
    torch.testing.assert_close(full["observed_logits"][:, -1], full["now_logits"][:, 0])  # the last frame: the now logit
    assert not torch.allclose(full["observed_logits"][:, -1], plain["observed_logits"][:, -1])
    for frame in range(data["context_spatial"].shape[1]):  # frame t's logit is that of the window ending at t
        shorter = {name: value[:, : frame + 1] for name, value in data.items()}
        torch.testing.assert_close(full["observed_logits"][:, frame], outputs(observed, shorter)["now_logits"][:, 0],
                                   atol=1e-5, rtol=1e-5)
    for bad in (dict(wide_observed=True), dict(wide_observed=True, wide=True)):
        with pytest.raises(ValueError, match="wide_observed"):
            config(**bad)


def test_wide_path_shifts_every_future_logit_of_the_papers_head():
    plain, wide = model_of(), model_of(wide=True)
    data = inputs()
    torch.testing.assert_close(outputs(wide, data)["future_logits"], outputs(plain, data)["future_logits"])
    with torch.no_grad():
        wide.wide[2].bias.fill_(-0.6)
    torch.testing.assert_close(outputs(wide, data)["future_logits"], outputs(plain, data)["future_logits"] - 0.6)
    with pytest.raises(ValueError, match="wide"):
        config(wide=True, temporal=False)  # no future head to shift

