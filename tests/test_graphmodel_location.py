"""Location-centric protocol (trapezoid, occupancy, windows), model (edges, padding, a planted rule) and runs."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch
from sklearn.metrics import roc_auc_score

from stipgraph.cache.reader import open_cache
from stipgraph.errors import InputError
from stipgraph.graphmodel.evaluation import evaluate
from stipgraph.graphmodel.settings import registry
from stipgraph.graphmodel.training import rundir, train
from stipgraph.graphmodel.settings.config import EvalConfig, LocationTrainConfig
from stipgraph.graphmodel.models.location import (
    LocationGraphModel,
    LocationModelConfig,
    star_adjacency,
)
from stipgraph.graphmodel.settings.options import train_config
from stipgraph.graphmodel.tasks.location import (
    NODE_GEOMETRY_FIELDS,
    LocationSampleSet,
    node_geometry,
)
from stipgraph.location_protocol import (
    DEFAULT_TRAPEZOID,
    LabelledTrack,
    cumulative_targets,
    foot_points,
    frame_occupancy,
    future_any,
    location_windows,
    parse_trapezoid,
    points_in_polygon,
    polygon_distance,
    trapezoid_polygon,
)

torch.set_num_threads(1)

SQUARE = (0.0, 0.0, 1.0, 0.0, 1.0, 1.0, 0.0, 1.0)


# protocol


def test_points_in_default_trapezoid():
    polygon = trapezoid_polygon(DEFAULT_TRAPEZOID)
    points = np.array([
        [0.5, 0.9],   # centre, inside
        [0.5, 1.0],   # on the bottom edge
        [0.2, 1.0],   # a corner
        [0.5, 0.62],  # on the top edge
        [0.5, 0.61],  # just above
        [0.25, 0.9],  # left of the left edge: at y 0.9 it runs through x = 0.2 + 0.22 * 0.1 / 0.38
        [0.3, 0.9],   # right of it
        [0.85, 0.99],  # right of the bottom-right corner
    ])
    assert points_in_polygon(points, polygon).tolist() == [True, True, True, True, False, False, True, False]
    # corner order (clockwise or not) does not matter
    reverse = polygon[::-1]
    assert points_in_polygon(points, reverse).tolist() == points_in_polygon(points, polygon).tolist()


def test_polygon_distance_by_hand():
    points = np.array([[0.5, 0.5], [2.0, 0.5], [-3.0, -4.0], [0.5, 1.25]])
    np.testing.assert_allclose(polygon_distance(points, np.array(SQUARE)), [0.0, 1.0, 5.0, 0.25])


def test_foot_points_are_bottom_centres():
    boxes = np.array([[100, 200, 300, 540], [0, 0, 1920, 1080]], dtype=np.float32)
    np.testing.assert_allclose(foot_points(boxes, 1920, 1080), [[200 / 1920, 0.5], [0.5, 1.0]])


def test_trapezoid_validation():
    assert parse_trapezoid("0.2,1,0.8,1,0.58,0.62,0.42,0.62") == DEFAULT_TRAPEZOID
    for bad in ("0.2,1,0.8,1", "a,b,c,d,e,f,g,h", "0,0,1,1,1,0,0,1", "0,0,1,0,2,0,3,0", "0,0,1,0,1,1,nan,1"):
        with pytest.raises(ValueError):
            parse_trapezoid(bad)


def test_occupancy_and_windows_hand_made():
    # image 100 x 100, trapezoid = the whole image's lower half; 12 frames
    lower = (0.0, 0.5, 1.0, 0.5, 1.0, 1.0, 0.0, 1.0)
    inside_box, outside_box = [40, 60, 60, 80], [40, 10, 60, 30]  # foot y 0.8 / 0.3
    crossing_inside = LabelledTrack(frames=np.array([3, 4, 5, 6]), boxes=np.array([inside_box] * 4),
                                    cross=np.array([0, 1, 1, 1]))  # inside from frame 3, crossing from 4
    crossing_outside = LabelledTrack(frames=np.array([0, 1, 2]), boxes=np.array([outside_box] * 3),
                                     cross=np.array([1, 1, 1]))
    unknown_inside = LabelledTrack(frames=np.array([10]), boxes=np.array([inside_box]), cross=np.array([-1]))
    occupancy = frame_occupancy(12, [crossing_inside, crossing_outside, unknown_inside], 100, 100, lower)
    assert occupancy.tolist() == [0, 0, 0, 0, 1, 1, 1, 0, 0, 0, -1, 0]

    windows = location_windows("v", occupancy, obs_frames=2, horizon_frames=3, stride_frames=1)
    # start s observes s, s+1 and predicts s+2..s+4; starts 6, 7 see the unknown frame 10 only -> dropped
    assert [(w.start, w.label, w.onset) for w in windows] == [
        (0, 1, True), (1, 1, True), (2, 1, True), (3, 1, False), (4, 1, False), (5, 0, False)]
    assert future_any(np.array([0, -1, 1])) == 1 and future_any(np.array([0, -1])) == -1
    assert cumulative_targets(np.array([0, -1, 1, 0])).tolist() == [0, -1, 1, 1]


def test_node_geometry_is_causal_and_by_hand():
    frames = np.array([0, 5, 10])
    boxes = np.array([[40, 60, 60, 80], [50, 60, 70, 90], [60, 60, 80, 100]], dtype=np.float32)
    geometry = node_geometry(frames, boxes, 100, 100, fps=10.0, polygon=trapezoid_polygon(SQUARE))
    column = {name: i for i, name in enumerate(NODE_GEOMETRY_FIELDS)}
    np.testing.assert_allclose(geometry[:, column["foot_x"]], [0.5, 0.6, 0.7])
    np.testing.assert_allclose(geometry[:, column["vel5_foot_x"]], [0.0, 0.2, 0.2], atol=1e-6)  # 0.1 per 0.5 s
    np.testing.assert_allclose(geometry[:, column["vel5_foot_y"]], [0.0, 0.2, 0.2], atol=1e-6)
    assert geometry[:, column["inside"]].tolist() == [1, 1, 1]
    later = node_geometry(frames[:2], boxes[:2], 100, 100, fps=10.0, polygon=trapezoid_polygon(SQUARE))
    np.testing.assert_array_equal(later, geometry[:2])


# model


def small_model(**kwargs) -> LocationGraphModel:
    torch.manual_seed(0)
    base = dict(context_dim=3, node_dim=4, hidden_size=8, edge_dim=5, horizon_frames=4, dropout=0.0)
    base.update(kwargs)
    return LocationGraphModel(LocationModelConfig(**base)).eval()


def test_edge_weight_is_sigmoid_of_inner_product():
    model = small_model(hidden_size=2, edge_dim=2)
    with torch.no_grad():
        model.edge_centre.weight.copy_(torch.eye(2))
        model.edge_centre.bias.zero_()
        model.edge_node.weight.copy_(torch.tensor([[1.0, 0.0], [0.0, -1.0]]))
        model.edge_node.bias.copy_(torch.tensor([0.5, 0.0]))
    centre = torch.tensor([[[1.0, 2.0]]])  # (1, 1, 2): f(c) = (1, 2)
    nodes = torch.tensor([[[[3.0, 1.0], [0.0, 0.0]]]])  # g(o1) = (3.5, -1), g(o2) = (0.5, 0)
    weights = model.edge_weights(centre, nodes, torch.tensor([[[True, False]]]))
    torch.testing.assert_close(weights, torch.tensor([[[torch.sigmoid(torch.tensor(1.5)).item(), 0.0]]]))


def test_forward_edges_use_centre_state_and_node_embedding():
    model = small_model()
    context, nodes = torch.randn(2, 3, 3), torch.randn(2, 3, 5, 4)
    mask = torch.rand(2, 3, 5) > 0.3
    out = model(context, nodes, mask)
    centre_state, _ = model.centre_gru(model.embed_context(context))
    node_state = model.embed_node(nodes) * mask.unsqueeze(-1)
    inner = (model.edge_centre(centre_state).unsqueeze(2) * model.edge_node(node_state)).sum(-1)
    torch.testing.assert_close(out["edge_weights"], torch.sigmoid(inner) * mask)
    assert out["frame_logits"].shape == out["cumulative_logits"].shape == (2, 4)
    assert model(context, nodes, mask, horizon_frames=2)["cumulative_logits"].shape == (2, 2)


def test_star_adjacency_by_hand():
    adjacency = star_adjacency(torch.tensor([[[0.5, 0.25]]]), torch.tensor([[[True, False]]]))
    expected = torch.tensor([[1.0, 0.5, 0.0], [0.5, 1.0, 0.0], [0.0, 0.0, 0.0]])
    torch.testing.assert_close(adjacency[0, 0], expected)


@pytest.mark.parametrize("norm", ["row", "none"])
def test_padded_nodes_change_nothing(norm):
    model = small_model(adjacency_norm=norm)
    context, nodes = torch.randn(3, 4, 3), torch.randn(3, 4, 3, 4)
    mask = torch.rand(3, 4, 3) > 0.4
    base = model(context, nodes, mask)
    padded_nodes = torch.cat([nodes, 100 * torch.randn(3, 4, 4, 4)], dim=2)  # 4 padded slots of garbage
    padded_mask = torch.cat([mask, torch.zeros(3, 4, 4, dtype=torch.bool)], dim=2)
    garbage = nodes.clone()
    garbage[~mask] = 50.0  # masked real slots hold garbage too
    padded_nodes[:, :, :3] = garbage
    out = model(context, padded_nodes, padded_mask)
    for key in ("frame_logits", "cumulative_logits"):
        torch.testing.assert_close(out[key], base[key])
    torch.testing.assert_close(out["edge_weights"][:, :, :3], base["edge_weights"])
    assert not out["edge_weights"][:, :, 3:].any()


@pytest.mark.slow
def test_planted_rule_is_learned():
    # label: some real node at the last frame has feature 0 > 1; the context is noise; 0..5 real nodes
    generator = torch.Generator().manual_seed(0)
    size, frames, slots = 320, 3, 5
    nodes = torch.randn(size, frames, slots, 4, generator=generator)
    mask = torch.arange(slots) < torch.randint(0, slots + 1, (size, 1, 1), generator=generator)
    mask = mask.expand(size, frames, slots)
    label = ((nodes[:, -1, :, 0] > 1.0) & mask[:, -1]).any(-1).float()  # (B,), about 30% positive
    context = torch.randn(size, frames, 3, generator=generator)
    torch.manual_seed(0)
    model = LocationGraphModel(LocationModelConfig(context_dim=3, node_dim=4, hidden_size=8, edge_dim=8,
                                                   horizon_frames=2, dropout=0.0))
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-2)
    train, test = slice(0, 240), slice(240, None)
    for _ in range(100):
        optimiser.zero_grad()
        logits = model(context[train], nodes[train], mask[train])["cumulative_logits"][:, -1]
        torch.nn.functional.binary_cross_entropy_with_logits(logits, label[train]).backward()
        optimiser.step()
    model.eval()
    with torch.no_grad():
        prob = torch.sigmoid(model(context[test], nodes[test], mask[test])["cumulative_logits"][:, -1])
    assert 0.2 < label[test].mean() < 0.8
    assert roc_auc_score(label[test].numpy(), prob.numpy()) > 0.9


# samples and runs on the tiny real cache


def test_sample_set_inputs_never_see_labels(tiny_cache):
    with open_cache(tiny_cache) as cache:
        samples = LocationSampleSet(cache, "val", 10, 6, 10, DEFAULT_TRAPEZOID, 4)
        videos = {row["video"] for row in cache.rows("val")}
    assert set(samples.videos) <= videos and len(samples) > 0
    batch = samples.batch(range(len(samples)))
    assert batch["nodes"].shape[2:] == (4, samples.node_dim) and batch["node_mask"].sum() > 0
    labels = samples.labels()
    assert set(labels.tolist()) <= {0, 1}
    np.testing.assert_array_equal(batch["cumulative"][:, -1].numpy(), labels)
    # flipping every occupancy target leaves every input as it was
    for video in samples.videos.values():
        video.occupancy = 1 - video.occupancy
    flipped = samples.batch(range(len(samples)))
    for key in ("context", "nodes", "node_mask"):
        assert torch.equal(batch[key], flipped[key])


def small_config(tiny_cache, out, **kwargs) -> LocationTrainConfig:
    base = dict(cache=tiny_cache, out=out, model="location", obs_frames=10, horizon_frames=6, stride_frames=10,
                max_nodes=4, epochs=2, batch_size=32, hidden_size=16, edge_dim=8, progress=False)
    base.update(kwargs)
    return train_config(**base)


def location_eval(cache, run, split="val", **options):
    return evaluate.run(EvalConfig(cache=cache, checkpoint=run, split=split, **options))


@pytest.fixture(scope="module")
def trained(tiny_cache, tmp_path_factory):
    out = tmp_path_factory.mktemp("location_run")
    return out, train.run(small_config(tiny_cache, out))


@pytest.mark.slow
def test_run_directory_and_checkpoint(trained):
    out, summary = trained
    assert {"model.pt", "last.pt", "config.json", "metrics.csv", "calibration.json", "train.log"} <= {
        p.name for p in out.iterdir()}
    with open(out / "metrics.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert [int(r["epoch"]) for r in rows] == [1, 2] and rows[0]["lr"] and rows[0]["val_accuracy"]
    config = json.loads((out / "config.json").read_text())
    assert config["protocol"] == "location" and config["model"]["horizon_frames"] == 6
    assert config["train"]["model"] == "location" and config["train"]["lr_schedule"] == "cosine"
    assert len(config["node_fields"]) == config["model"]["node_dim"]
    state = torch.load(out / "model.pt", weights_only=True)
    assert set(state) == {"state_dict", "config", "epoch"} and state["epoch"] == summary["best_epoch"]
    assert state["config"] == config
    rundir.load_network(registry.get("location"), state, out / "model.pt")
    assert summary["val"]["samples"] == summary["val_windows"] > 0 and summary["temperature"] > 0


@pytest.mark.slow
def test_location_trains_through_the_shared_trainer(tiny_cache, tmp_path, monkeypatch):
    """Early stopping, the LR schedule, resume and the non-finite guard are the trainer's, for location too."""
    stopped = train.run(small_config(tiny_cache, tmp_path / "stop", epochs=8, patience=1, lr=1e-9))
    assert stopped["stopped_early"] and stopped["epochs_run"] < 8
    whole = train.run(small_config(tiny_cache, tmp_path / "whole", epochs=3, lr_schedule="plateau"))
    first = train.run(small_config(tiny_cache, tmp_path / "part", epochs=3, lr_schedule="plateau"))
    again = train.run(small_config(tiny_cache, tmp_path / "part", epochs=3, lr_schedule="plateau", resume=True))
    assert again["resumed_from"] == 3 and first["history"][-1]["val_auc"] == whole["history"][-1]["val_auc"]
    from stipgraph.graphmodel.tasks import location

    monkeypatch.setattr(location.LocationLoss, "__call__", lambda self, out, batch: out["frame_logits"].sum() * np.nan)
    with pytest.raises(train.TrainingDiverged, match="training loss is nan at epoch 1, batch 1"):
        train.run(small_config(tiny_cache, tmp_path / "nan"))


@pytest.mark.slow
def test_eval_metrics_and_horizon(trained, tiny_cache, tmp_path):
    out, summary = trained
    result = location_eval(tiny_cache, out, json_out=tmp_path / "m.json")
    assert json.loads((tmp_path / "m.json").read_text()) == json.loads(json.dumps(result))
    assert result["protocol"] == "location" and result["horizon"] == 6
    for key in ("accuracy", "auc", "auc_benchmark", "f1", "precision", "recall", "ece", "samples", "positive_rate",
                "accuracy_mean", "accuracy_last", "onset", "baselines", "temperature", "ece_calibrated"):
        assert key in result
    assert result["accuracy"] == pytest.approx(summary["val"]["accuracy"])
    shorter = location_eval(tiny_cache, out, horizon_frames=3)
    assert shorter["horizon"] == 3 and shorter["samples"] >= result["samples"]
    with pytest.raises(InputError, match="horizon"):
        location_eval(tiny_cache, out, horizon_frames=7)
    with pytest.raises(InputError, match="split"):
        location_eval(tiny_cache, out, "dev")
    with pytest.raises(InputError, match="--protocol does not apply to a location run"):
        location_eval(tiny_cache, out, protocol="benchmark")


def test_refusals(tiny_cache, tmp_path):
    with pytest.raises(InputError, match="convex"):
        train.run(small_config(tiny_cache, tmp_path / "a", trapezoid=(0, 0, 1, 1, 1, 0, 0, 1)))
    with pytest.raises(InputError, match="no location windows"):
        train.run(small_config(tiny_cache, tmp_path / "b", obs_frames=5000))
