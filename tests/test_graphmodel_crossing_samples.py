"""Samples from a real tiny cache: shapes and contents of a batch, targets, and no label in any input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from stipgraph.cache.reader import open_cache
from stipgraph.cache.spatial import context_spatial_vectors
from stipgraph.graphmodel.tasks.crossing_samples import (
    INPUT_KEYS,
    TARGET_KEYS,
    SampleSet,
)
from stipgraph.protocols import AUX_NAMES, binarise_behaviour, make_windows


class RelabelledCache:
    """The same cache with every label of every track replaced: flipped, randomised or dropped."""

    def __init__(self, cache, how: str):
        self.cache = cache
        self.how = how
        self.rng = np.random.default_rng(0)

    def __getattr__(self, name):
        return getattr(self.cache, name)

    def load_track(self, video, track):
        arrays = self.cache.load_track(video, track)
        if self.how == "drop":
            labels = {}
        elif self.how == "flip":
            labels = {k: np.where(v >= 0, 1 - np.clip(v, 0, 1), v).astype(np.int8) for k, v in arrays.labels.items()}
        else:
            labels = {k: self.rng.integers(-1, 4, v.shape).astype(np.int8) for k, v in arrays.labels.items()}
        return dataclasses.replace(arrays, labels=labels)


class ShiftedPedestrianCache(RelabelledCache):
    """The same cache with the pedestrian features moved: inputs must change."""

    def load_track(self, video, track):
        arrays = self.cache.load_track(video, track)
        return dataclasses.replace(arrays, pedestrian=arrays.pedestrian + 1.0)


def all_windows(cache, protocol, obs=8, horizon=5, subset="all"):
    windows = make_windows(cache.track_targets(), protocol, obs, horizon, subset=subset, stride_frames=7)
    assert windows, f"tiny cache has no {protocol} windows"
    return windows


@pytest.mark.parametrize("protocol", ["paper", "benchmark"])
@pytest.mark.parametrize("how", ["flip", "random", "drop"])
def test_labels_never_reach_inputs(tiny_cache, protocol, how):
    with open_cache(tiny_cache) as cache:
        windows = all_windows(cache, protocol, obs=16 if protocol == "benchmark" else 8)
        real = SampleSet(cache, windows, protocol)
        relabelled = SampleSet(RelabelledCache(cache, how), windows, protocol)
        shifted = SampleSet(ShiftedPedestrianCache(cache, how), windows, protocol)
    indices = list(range(len(windows)))
    a, b, c = real.batch(indices), relabelled.batch(indices), shifted.batch(indices)
    for key in INPUT_KEYS:
        assert torch.equal(a[key], b[key]), key
    assert not torch.equal(a["pedestrian"], c["pedestrian"])
    known = a["observed_mask"]
    assert known.any()
    if how == "drop":
        assert not b["observed_mask"].any() and not b["aux_mask"].any()
    else:
        assert not torch.equal(a["observed"][known], b["observed"][known])


def test_batch_matches_the_cache(tiny_cache):
    obs, horizon = 8, 5
    with open_cache(tiny_cache) as cache:
        windows = all_windows(cache, "paper", obs, horizon)
        n_max = cache.attrs["config_json"]["max_objects"]
        samples = SampleSet(cache, windows, "paper", max_objects=n_max)
        largest = SampleSet(cache, windows, "paper").max_objects
        window = windows[len(windows) // 2]
        arrays = cache.load_track(window.video, window.track)
        context = cache.load_context(window.video)
        dims = (cache.pedestrian_dim, cache.context_dim, cache.object_dim)
    i = len(windows) // 2
    batch = samples.batch([i, 0])
    assert set(INPUT_KEYS) | set(TARGET_KEYS) <= set(batch)
    n = samples.max_objects
    assert largest == max(t.max_objects for t in samples.store.scan()) <= n_max
    assert n == n_max
    assert batch["pedestrian"].shape == (2, obs, dims[0])
    assert batch["context"].shape == (2, obs, dims[1])
    assert batch["objects"].shape == (2, obs, n, dims[2])
    assert batch["spatial"].shape == (2, obs, n, 8)
    assert batch["object_mask"].shape == (2, obs, n) and batch["object_mask"].dtype == torch.bool
    assert batch["context_spatial"].shape == (2, obs, 8)
    assert batch["future"].shape == (2, horizon)
    assert batch["aux"].shape == (2, obs, len(AUX_NAMES))
    span = slice(window.start, window.stop)
    np.testing.assert_array_equal(batch["pedestrian"][0].numpy(), arrays.pedestrian[span])
    np.testing.assert_array_equal(batch["context"][0].numpy(), context[arrays.frames[span]])
    offsets = arrays.object_offsets
    for t in range(obs):
        rows = slice(offsets[window.start + t], offsets[window.start + t + 1])
        count = rows.stop - rows.start
        assert batch["object_mask"][0, t].sum().item() == count
        np.testing.assert_array_equal(batch["objects"][0, t, :count].numpy(), arrays.object_features[rows])
        np.testing.assert_array_equal(batch["spatial"][0, t, :count].numpy(), arrays.object_spatial[rows])
        assert torch.all(batch["objects"][0, t, count:] == 0)
    cross = arrays.labels["cross"]
    np.testing.assert_array_equal(batch["future"][0].numpy(), cross[window.stop : window.stop + horizon])
    np.testing.assert_array_equal(batch["observed"][0].numpy(), cross[span])
    assert batch["label"][0].item() == window.label == cross[window.stop + horizon - 1]
    assert batch["onset"][0].item() == window.onset


def test_benchmark_targets_are_the_window_label(tiny_cache):
    with open_cache(tiny_cache) as cache:
        windows = all_windows(cache, "benchmark", obs=16)
        samples = SampleSet(cache, windows, "benchmark")
    batch = samples.batch(range(len(windows)))
    assert batch["future"].shape == (len(windows), 1)
    torch.testing.assert_close(batch["future"][:, 0], batch["label"])
    behaviour = _behaviour_tracks(tiny_cache)
    bystanders = torch.tensor([(w.video, w.track) not in behaviour for w in windows])
    assert bystanders.any() and not bystanders.all()
    assert not batch["observed_mask"][bystanders].any()
    assert not batch["aux_mask"][bystanders].any()
    assert batch["observed_mask"][~bystanders].all()


def _behaviour_tracks(path):
    with open_cache(path) as cache:
        return {(row["video"], row["track"]) for row in cache.index if row["kind"] == "beh"}


def test_feature_stats_cover_loaded_tracks(tiny_cache):
    with open_cache(tiny_cache) as cache:
        windows = all_windows(cache, "paper")
        samples = SampleSet(cache, windows, "paper")
    stats = samples.feature_stats()
    pedestrian = np.concatenate([t.pedestrian for t in samples.store.scan()])
    np.testing.assert_allclose(stats["pedestrian"][0], pedestrian.mean(axis=0), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(stats["pedestrian"][1], pedestrian.std(axis=0), rtol=1e-4, atol=1e-5)
    assert set(stats) == {"pedestrian", "context", "objects", "spatial", "context_spatial"}


def test_binarise_behaviour():
    labels = {
        "action": np.array([0, 1, -1], np.int8),  # standing, walking, unknown
        "look": np.array([1, 0, 1], np.int8),
        "hand_gesture": np.array([0, 4, 2], np.int8),
        "reaction": np.array([3, 0, -1], np.int8),
    }
    out = binarise_behaviour(labels, 3)
    expected = np.array(
        [
            [0, 1, -1, 0, 1],
            [1, 0, -1, 1, 0],
            [-1, 1, -1, 1, -1],
        ]
    )
    np.testing.assert_array_equal(out, expected)


def test_context_spatial_vector_is_pedestrian_vs_image():
    out = context_spatial_vectors(np.array([[100.0, 50.0, 300.0, 250.0]]), 1000, 500)
    np.testing.assert_allclose(out[0], [-0.1, -0.1, 0.7, 0.5, 0.3, 0.2, 1.0, 1.0], atol=1e-6)


def test_batch_carries_object_classes(tiny_cache):
    with open_cache(tiny_cache) as cache:
        windows = all_windows(cache, "paper")
        samples = SampleSet(cache, windows, "paper")
        window = windows[0]
        arrays = cache.load_track(window.video, window.track)
        assert samples.n_object_classes == len(cache.attrs["object_classes"]) > 0
    batch = samples.batch([0])
    assert batch["object_class"].dtype == torch.int64
    assert batch["object_class"].shape == batch["object_mask"].shape
    offsets = arrays.object_offsets
    for t in range(window.obs):
        rows = slice(offsets[window.start + t], offsets[window.start + t + 1])
        count = rows.stop - rows.start
        np.testing.assert_array_equal(batch["object_class"][0, t, :count].numpy(), arrays.object_class[rows])
        assert torch.all(batch["object_class"][0, t, count:] == 0)
