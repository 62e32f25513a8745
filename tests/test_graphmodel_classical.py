"""Baselines: every crossing network of the registry keeps the forward contract and learns a planted
rule, and the classical models fit, write a run directory (skops, no pickle) and predict from it."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import skops.io
import torch
from support.model_inputs import build_model, random_model_inputs, small_model_config
from support.windows import classical_probabilities, samples_of, windows_of
from torch.nn import functional as F

from stipgraph.cache.reader import open_cache
from stipgraph.cache.spatial import context_spatial_vectors
from stipgraph.errors import InputError
from stipgraph.graphmodel.evaluation import evaluate
from stipgraph.graphmodel.settings import registry
from stipgraph.graphmodel.training import rundir, train
from stipgraph.graphmodel.settings.config import CrossingTrainConfig, EvalConfig
from stipgraph.graphmodel.models import classical as baselines
from stipgraph.graphmodel.settings.model import ModelConfig
from stipgraph.graphmodel.models.graph import CONTRACT_KEYS
from stipgraph.graphmodel.settings.options import train_config
from stipgraph.graphmodel.training.runlog import metric_columns
from stipgraph.graphmodel.tasks.crossing import VAL_COLUMNS, split_metrics
from stipgraph.graphmodel.tasks.crossing_samples import INPUT_KEYS
from stipgraph.protocols import AUX_NAMES

NEURAL_MODELS = [spec.name for spec in registry.MODELS.values() if spec.neural and spec.config is ModelConfig]
CLASSICAL_MODELS = [spec.name for spec in registry.MODELS.values() if not spec.neural]

torch.set_num_threads(2)


def random_inputs(batch=4, frames=6, n_objects=3, dims=(6, 4, 5), seed=0):
    return random_model_inputs(batch, frames, n_objects, dims, seed, absent_above=0.3, object_classes=0)


small_config = small_model_config


@pytest.mark.parametrize("name", NEURAL_MODELS)
def test_build_model_keeps_the_forward_contract(name):
    model = build_model(small_config(model=name)).eval()
    data = random_inputs()
    assert set(data) == set(INPUT_KEYS)
    out = model(**data)
    assert set(CONTRACT_KEYS) <= set(out)
    assert out["future_logits"].shape == (4, 7)
    assert out["observed_logits"].shape == (4, 6)
    assert out["aux_logits"].shape == (4, 6, len(AUX_NAMES))
    torch.testing.assert_close(model(**data, horizon_frames=3)["future_logits"], out["future_logits"][:, :3])
    with pytest.raises(ValueError):
        model(**data, horizon_frames=8)
    stats = {name: (np.zeros(dim), np.full(dim, 2.0)) for name, dim in
             (("pedestrian", 6), ("context", 4), ("objects", 5), ("spatial", 8), ("context_spatial", 8))}
    model.set_feature_stats(stats)
    assert "pedestrian_std" in model.state_dict()
    with pytest.raises(ValueError):
        build_model(small_config(model="constant_velocity"))


def test_box_gru_reads_the_pedestrian_only():
    model = build_model(small_config(model="gru_boxes")).eval()
    data = random_inputs()
    reference = model(**data)["future_logits"]
    others = dict(data, context=data["context"] * 3, objects=data["objects"] + 1, spatial=-data["spatial"],
                  context_spatial=data["context_spatial"] + 2)
    torch.testing.assert_close(model(**others)["future_logits"], reference)
    assert not torch.allclose(model(**dict(data, pedestrian=data["pedestrian"] + 1))["future_logits"], reference)


def test_cnn_is_causal_over_observed_frames():
    model = build_model(small_config(model="cnn1d")).eval()
    data = random_inputs()
    changed = dict(data, pedestrian=data["pedestrian"].clone())
    changed["pedestrian"][:, -1] += 3.0
    a, b = model(**data)["observed_logits"], model(**changed)["observed_logits"]
    torch.testing.assert_close(a[:, :-1], b[:, :-1])
    assert not torch.allclose(a[:, -1], b[:, -1])


def trend_scenes(n, frames, seed):
    """Label 1 iff pedestrian feature 0 rises over the window (its level alone says nothing)."""
    rng = np.random.default_rng(seed)
    labels = rng.integers(0, 2, n)
    slope = np.where(labels == 1, 1.0, -1.0) * rng.uniform(0.5, 1.0, n)
    t = np.linspace(-0.5, 0.5, frames)
    pedestrian = rng.normal(0, 1, (n, frames, 6))
    pedestrian[:, :, 0] = rng.normal(0, 1, (n, 1)) + slope[:, None] * t + rng.normal(0, 0.05, (n, frames))
    data = {key: torch.as_tensor(value) for key, value in random_inputs(n, frames, seed=seed).items()}
    data["pedestrian"] = torch.as_tensor(pedestrian, dtype=torch.float32)
    return data, torch.as_tensor(labels, dtype=torch.float32)


def pooled_object_scenes(n, frames, seed):
    """Label 1 iff some real object carries a high feature 0 (a pooled-objects rule)."""
    rng = np.random.default_rng(seed)
    labels = rng.integers(0, 2, n)
    data = random_inputs(n, frames, seed=seed)
    objects = data["objects"].clone()
    objects[..., 0] = torch.as_tensor(rng.uniform(-2.0, 0.0, objects.shape[:3]), dtype=torch.float32)
    carrier = torch.as_tensor(rng.integers(0, objects.shape[2], n))
    for i in np.flatnonzero(labels):
        objects[i, :, carrier[i], 0] = 2.5
        data["object_mask"][i, :, carrier[i]] = True
    data["objects"] = objects
    return data, torch.as_tensor(labels, dtype=torch.float32)


def fit_and_score(name, scenes, epochs, hidden=16, frames=6, horizon=3):
    torch.manual_seed(0)
    train_inputs, train_labels = scenes(384, frames, seed=0)
    test_inputs, test_labels = scenes(256, frames, seed=1)
    model = build_model(small_config(model=name, hidden_size=hidden, horizon_frames=horizon))
    optimiser = torch.optim.Adam(model.parameters(), lr=5e-3)
    generator = torch.Generator().manual_seed(0)
    for _ in range(epochs):
        for batch in torch.randperm(len(train_labels), generator=generator).split(64):
            optimiser.zero_grad()
            logits = model(**{k: v[batch] for k, v in train_inputs.items()})["future_logits"]
            F.binary_cross_entropy_with_logits(logits, train_labels[batch, None].expand(-1, horizon)).backward()
            optimiser.step()
    model.eval()
    with torch.no_grad():
        prob = torch.sigmoid(model(**test_inputs)["future_logits"][:, -1])
    return ((prob > 0.5).float() == test_labels).float().mean().item()


@pytest.mark.parametrize("name", ["gru_boxes", "cnn1d"])
@pytest.mark.slow
def test_pedestrian_baselines_learn_a_planted_trend(name):
    accuracy = fit_and_score(name, trend_scenes, epochs=12)
    assert accuracy > 0.9, accuracy  # chance is about 0.5


@pytest.mark.slow
def test_concat_learns_a_planted_object_rule():
    accuracy = fit_and_score("concat", pooled_object_scenes, epochs=8)
    assert accuracy > 0.9, accuracy


def moving_boxes(n, frames, seed):
    """Image-normalised boxes (n, frames, 4) moving with a constant velocity plus jitter."""
    rng = np.random.default_rng(seed)
    start = rng.uniform(0.05, 0.95, n)
    velocity = rng.uniform(-0.01, 0.01, n)
    t = np.arange(frames)
    cx = start[:, None] + velocity[:, None] * t + rng.normal(0, 0.0005, (n, frames))
    half_width, top, bottom = 0.02, 0.4, 0.7
    boxes = np.stack([cx - half_width, np.full_like(cx, top), cx + half_width, np.full_like(cx, bottom)], axis=-1)
    return boxes, start + velocity * (frames - 1), velocity


def test_constant_velocity_learns_where_the_box_will_be():
    frames, offsets = 10, np.arange(1, 21, dtype=np.float64)

    def data(seed):
        boxes, last, velocity = moving_boxes(600, frames, seed)
        future = last[:, None] + velocity[:, None] * offsets[None, :]  # (W, K) true future centres
        labels = (np.abs(future - 0.5) < 0.15).astype(np.int64)  # inside the central band
        return baselines.extrapolated_rows(boxes, offsets), labels.reshape(-1)

    rows, labels = data(0)
    estimator = baselines.make_estimator("constant_velocity", 0).fit(rows, labels)
    test_rows, test_labels = data(1)
    accuracy = (estimator.predict(test_rows) == test_labels).mean()
    assert 0.2 < test_labels.mean() < 0.8
    assert accuracy > 0.9, accuracy


@pytest.mark.slow
def test_boosted_learns_a_motion_rule():
    frames, offsets = 10, np.arange(1, 6, dtype=np.float64)

    def data(seed):
        boxes, _, velocity = moving_boxes(300, frames, seed)
        labels = np.repeat((np.abs(velocity) > 0.005).astype(np.int64), len(offsets))  # moving fast sideways
        return baselines.boosted_rows(boxes, offsets), labels

    rows, labels = data(0)
    assert rows.shape == (300 * 5, baselines.motion_features(moving_boxes(2, frames, 0)[0]).shape[1] + 1)
    estimator = baselines.make_estimator("boosted", 0).fit(rows, labels)
    test_rows, test_labels = data(1)
    assert (estimator.predict(test_rows) == test_labels).mean() > 0.9


def test_window_boxes_come_from_the_context_spatial_input(tiny_cache):
    with open_cache(tiny_cache) as cache:
        windows = windows_of(cache, "train", obs=10, horizon=10, stride=9)
        samples = samples_of(cache, "train", obs=10, horizon=10, stride=9)
        window = windows[0]
        arrays = cache.load_track(window.video, window.track)
        width, height = cache.video_size(window.video)
    boxes = baselines.window_boxes(samples)
    assert boxes.shape == (len(windows), 10, 4)
    expected = arrays.boxes[window.start : window.stop] / np.array([width, height, width, height])
    np.testing.assert_allclose(boxes[0], expected, atol=1e-5)


@pytest.mark.parametrize("name", CLASSICAL_MODELS)
@pytest.mark.parametrize("protocol", ["paper", "benchmark"])
@pytest.mark.slow
def test_classical_run_directory_and_prediction(tiny_cache, tmp_path: Path, name, protocol):
    paper = protocol == "paper"
    fewer_bags = {"gate_bags": 2} if name == "boosted_switching" else {}  # the default's 5 fits: a test of their own
    cfg = train_config(cache=tiny_cache, out=tmp_path / "run", model=name, protocol=protocol, subset="all",
                      obs_frames=10 if paper else None, horizon_frames=10, stride_frames=5, num_threads=1,
                      progress=False, **fewer_bags)
    summary = train.run(cfg)
    run = tmp_path / "run"
    for file in ("config.json", "model.skops", "metrics.csv", "calibration.json"):
        assert (run / file).is_file(), file
    assert not (run / "model.pt").exists() and not (run / "model.joblib").exists()
    assert skops.io.get_untrusted_types(file=run / "model.skops") == [] if name == "constant_velocity" else True
    run_config = json.loads((run / "config.json").read_text())
    assert {"train", "model", "cache", "max_objects", "fps", "train_windows", "val_windows"} <= set(run_config)
    assert run_config["train"]["model"] == name and run_config["model"]["horizon_frames"] == (10 if paper else 1)
    assert CrossingTrainConfig.from_dict(run_config["train"]).model == name
    with open(run / "metrics.csv") as handle:
        rows = list(csv.reader(handle))
    assert tuple(rows[0]) == metric_columns(VAL_COLUMNS) and len(rows) == 2
    resolved = cfg.resolved()
    with open_cache(tiny_cache) as cache:
        windows = windows_of(cache, "val", protocol, resolved.obs_frames, resolved.horizon_frames, "all", 5)
        samples = samples_of(cache, "val", protocol, resolved.obs_frames, resolved.horizon_frames, "all", 5)
    prob = classical_probabilities(run, samples)
    assert prob.shape == (len(windows), 10 if paper else 1)
    assert np.all((prob >= 0) & (prob <= 1))
    assert split_metrics(protocol, samples, prob)["accuracy_mean"] == pytest.approx(summary["val"]["accuracy_mean"])
    if paper:
        np.testing.assert_allclose(classical_probabilities(run / "model.skops", samples, 4), prob[:, :4])
    result = evaluate.run(EvalConfig(cache=tiny_cache, checkpoint=run, split="val", num_threads=1))  # `stipgraph eval`
    assert result["accuracy_mean"] == pytest.approx(summary["val"]["accuracy_mean"])


def test_a_classical_run_folder_holds_no_code(tiny_cache, tmp_path: Path):
    """Every file is what config.json says: a skops file of known types, no pickle, no network's weights."""
    run = tmp_path / "run"
    train.run(train_config(cache=tiny_cache, out=run, model="boosted", obs_frames=10, horizon_frames=6,
                           num_threads=1, progress=False))
    rundir.load_run(run)
    (run / "model.joblib").write_bytes(b"any pickle")
    with pytest.raises(InputError, match="pickle"):
        rundir.load_run(run)
    (run / "model.joblib").unlink()
    torch.save({"state_dict": {}}, run / "model.pt")
    with pytest.raises(InputError, match="mixes two runs"):
        rundir.load_run(run)
    (run / "model.pt").unlink()
    payload = skops.io.load(run / "model.skops", trusted=skops.io.get_untrusted_types(file=run / "model.skops"))
    payload["fitted"]["estimator"] = SimpleNamespace(a=1)  # a type no classical run has
    skops.io.dump(payload, run / "model.skops")
    with pytest.raises(InputError, match="types a classical run never has"):
        rundir.load_run(run)
    with pytest.raises(InputError, match="nowhere: no such run folder; give the folder `stipgraph train --out` wrote"):
        rundir.load_run(tmp_path / "nowhere")


class PlantedSamples:
    """What `boosted_switching` reads from a sample set, for windows with a planted two-state rule:
    crossing now iff context feature 0 is on at the last frame; a pedestrian not crossing starts
    iff the box moves fast sideways; one crossing keeps crossing iff context feature 1 is on."""

    def __init__(self, n, frames, horizon, seed):
        rng = np.random.default_rng(seed)
        boxes, _, velocity = moving_boxes(n, frames, seed)
        now = rng.integers(0, 2, n)
        keeps = rng.integers(0, 2, n)
        context = rng.normal(0, 1, (n, frames, 3))
        context[:, -1, 0] = now
        context[:, :, 1] = keeps[:, None]
        starts = np.abs(velocity) > 0.005
        self.future = np.where(now == 1, keeps, starts).astype(np.int64)[:, None].repeat(horizon, axis=1)
        self.observed = np.zeros((n, frames), np.int64)
        self.observed[:, -1] = now
        self.windows = [SimpleNamespace(video="v", track=str(i), start=0, stop=frames) for i in range(n)]
        self.tracks = {str(i): SimpleNamespace(context=context[i], context_spatial=context_spatial_vectors(
            boxes[i] * [1000, 500, 1000, 500], 1000, 500)) for i in range(n)}
        self.dims = {"context": 3}

    def track(self, window):
        return self.tracks[window.track]

    def future_targets(self):
        return self.future

    def observed_targets(self):
        return self.observed, np.ones_like(self.observed, dtype=bool)


@pytest.mark.slow
def test_boosted_switching_learns_a_planted_two_state_rule():
    horizon = 4
    train_set, test_set = PlantedSamples(400, 10, horizon, 0), PlantedSamples(300, 10, horizon, 1)
    fitted = baselines.fit_switching(train_set, "paper", horizon, seed=0)
    assert set(fitted) == {"gate", "start", "stay"}
    prob = baselines.switching_probabilities(fitted, test_set, "paper", horizon)
    assert prob.shape == (300, horizon)
    accuracy = ((prob > 0.5) == test_set.future).mean()
    assert accuracy > 0.9, accuracy  # chance about 0.5; the box alone cannot tell crossing now
    gate = baselines.recognised(fitted, test_set)
    assert ((gate > 0.5) == test_set.observed[:, -1]).mean() > 0.95


@pytest.mark.slow
def test_boosted_switching_fits_its_recogniser_on_denser_train_windows(tiny_cache, tmp_path: Path, monkeypatch):
    seen = {}
    original = baselines.fit_switching

    def recording(samples, protocol, horizon, seed, gate_samples=None, gate_bags=1):
        seen["experts"], seen["gate"], seen["bags"] = samples, gate_samples, gate_bags
        return original(samples, protocol, horizon, seed, gate_samples, gate_bags)

    monkeypatch.setattr(baselines, "fit_switching", recording)
    cfg = train_config(cache=tiny_cache, out=tmp_path / "run", model="boosted_switching", obs_frames=10,
                      horizon_frames=6, stride_frames=10, gate_stride_frames=2, gate_bags=2, num_threads=1,
                      progress=False)
    summary = train.run(cfg)
    assert len(seen["gate"]) > len(seen["experts"]) == summary["train_windows"]
    with open_cache(tiny_cache) as cache:
        train_videos = {row["video"] for row in cache.rows("train")}
    assert {w.video for w in seen["gate"].windows} <= train_videos  # the recogniser never sees val
    bags = cfg.architecture.get("gate_bags", baselines.SwitchingConfig.gate_bags)
    assert seen["bags"] == bags
    run_config = rundir.read_run_config(tmp_path / "run" / "config.json")
    fitted, _ = rundir.load_estimator(tmp_path / "run", run_config)
    assert len(fitted["estimator"]["gate"]) == bags


def pinhole_boxes(lateral_m, depth_m, person_m=1.7, focal=0.8):
    """Image-normalised boxes (1, T, 4) of a person at lateral offsets and depths (metres) per frame."""
    lateral_m, depth_m = np.broadcast_arrays(np.asarray(lateral_m, float), np.asarray(depth_m, float))
    cx, height = 0.5 + focal * lateral_m / depth_m, focal * person_m / depth_m
    width, cy = height / 3, 0.55 * np.ones_like(cx)
    return np.stack([cx - width / 2, cy - height / 2, cx + width / 2, cy + height / 2], axis=-1)[None]


def test_ego_lateral_motion_removes_the_drift_of_driving_forward():
    frames = np.arange(30)
    walking_m = 0.05  # metres per frame, 1.5 m/s at 30 fps
    still = baselines.ego_lateral_features(pinhole_boxes(3.0, 30.0 - 0.4 * frames))  # car at 12 m/s, person still
    walk = baselines.ego_lateral_features(pinhole_boxes(3.0 - walking_m * frames, 20.0))  # car stopped, person walks
    both = baselines.ego_lateral_features(pinhole_boxes(3.0 - walking_m * frames, 30.0 - 0.2 * frames))  # 6 m/s
    lags = len(baselines.EGO_LATERAL_LAGS)
    speed = slice(0, 3 * lags, 3)  # the per-lag speeds, in person heights per frame
    expected = -walking_m / 1.7
    np.testing.assert_allclose(walk[0, speed], expected, rtol=1e-6)
    assert np.abs(still[0, speed]).max() < 0.05 * abs(expected)
    np.testing.assert_allclose(both[0, speed], expected, rtol=0.15)  # the scale changes over the longer lags
    np.testing.assert_allclose(both[0, speed][:2], expected, rtol=0.03)
    raw = baselines._centre_size(pinhole_boxes(3.0, 30.0 - 0.4 * frames))[0]
    assert (raw[-1, 0] - raw[-2, 0]) / raw[-1, 3] > 0.5 * abs(expected)  # uncompensated, a still person drifts
    assert walk[0, 3 * lags + 1] > 0  # toward the centre line, summed over the window
    assert still.shape == (1, 3 * lags + 3)


@pytest.mark.slow
def test_recogniser_bags_resample_videos_and_average():
    rng = np.random.default_rng(0)
    features = rng.normal(size=(600, 3))
    labels = (features[:, 0] + 0.3 * rng.normal(size=600) > 0).astype(np.int64)
    videos = np.repeat([f"v{i}" for i in range(20)], 30)
    bags = baselines.fit_recogniser(features, labels, videos, seed=0, bags=3)
    again = baselines.fit_recogniser(features, labels, videos, seed=0, bags=3)
    assert len(bags) == 3
    probe = rng.normal(size=(50, 3))
    outputs = [bag.predict_proba(probe)[:, 1] for bag in bags]
    assert not np.allclose(outputs[0], outputs[1])  # different bootstrap samples
    for first, second in zip(bags, again):
        np.testing.assert_array_equal(first.predict_proba(probe), second.predict_proba(probe))  # seeded
    assert ((np.mean(outputs, axis=0) > 0.5) == (probe[:, 0] > 0)).mean() > 0.85
    single = baselines.fit_recogniser(features, labels, np.repeat("v", 600), seed=0, bags=2)
    assert len(single) == 2  # one video: every bootstrap holds it, the fit still runs
