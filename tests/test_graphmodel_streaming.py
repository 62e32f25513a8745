"""Streaming sample sets: same numbers as resident ones, bounded track memory, each track read about once per epoch."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from stipgraph.cache.reader import open_cache
from stipgraph.cli import main
from stipgraph.graphmodel.training import train
from stipgraph.graphmodel.settings.options import train_config
from stipgraph.graphmodel.tasks.crossing_samples import SampleSet
from stipgraph.graphmodel.tasks.statistics import RunningStats
from stipgraph.protocols import make_windows

TINY_MB = 0.2
"""A budget far below the tiny cache's track bytes, so the set must stream."""


def _windows(cache):
    return make_windows(cache.track_targets(), "paper", 8, 5, subset="all", stride_frames=7)


@pytest.fixture()
def pair(tiny_cache):
    with open_cache(tiny_cache) as cache:
        windows = _windows(cache)
        resident = SampleSet(cache, windows, "paper", resident_mb=0)
        streaming = SampleSet(cache, windows, "paper", resident_mb=TINY_MB)
    yield resident, streaming
    streaming.close()


def test_running_stats_equal_the_stats_of_all_rows():
    rng = np.random.default_rng(3)
    chunks = [rng.normal(5.0, 2.0, (n, 3)) * [1.0, 100.0, 1e-3] for n in (1, 7, 0, 40, 2)]
    stats = RunningStats(3)
    for chunk in chunks:
        stats.add(chunk)
    mean, std = stats.result()
    rows = np.concatenate(chunks)
    np.testing.assert_allclose(mean, rows.mean(axis=0), rtol=1e-6)
    np.testing.assert_allclose(std, rows.std(axis=0), rtol=1e-5)


def test_streaming_set_gives_the_resident_numbers(pair):
    resident, streaming = pair
    assert not resident.streaming and streaming.streaming
    assert streaming.store.stored_bytes > TINY_MB * 1e6
    assert streaming.max_objects == resident.max_objects and streaming.dims == resident.dims
    for name, (mean, std) in resident.feature_stats().items():
        np.testing.assert_allclose(streaming.feature_stats()[name][0], mean, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(streaming.feature_stats()[name][1], std, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(streaming.future_targets(), resident.future_targets())
    for got, want in zip(streaming.observed_targets(), resident.observed_targets()):
        np.testing.assert_array_equal(got, want)
    indices = [len(resident) - 1, 0, len(resident) // 2]
    a, b = resident.batch(indices), streaming.batch(indices)
    assert set(a) == set(b)
    for key in a:
        torch.testing.assert_close(b[key], a[key])


def test_streaming_holds_at_most_its_budget_and_reads_each_track_about_once(pair):
    resident, streaming = pair
    largest_track = max(sum(v.nbytes for v in vars(t).values()) for t in resident.store.scan())
    loads_before = streaming.store.loads
    seen = []
    for batch in streaming.batches(16, shuffle=True, rng=np.random.default_rng(1)):
        seen.extend(batch["index"].tolist())
        assert streaming.store.held_bytes <= max(TINY_MB * 1e6, largest_track)
    assert sorted(seen) == list(range(len(streaming)))  # every window once, in a shuffled order
    assert seen != sorted(seen)
    n_tracks = len(streaming.store.keys)
    assert streaming.store.loads - loads_before <= 2 * n_tracks
    assert streaming.store.peak_bytes <= max(TINY_MB * 1e6, largest_track)
    assert resident.store.peak_bytes > TINY_MB * 1e6  # the resident set holds everything


@pytest.mark.slow
def test_training_streams_when_the_split_exceeds_its_budget(tiny_cache, tmp_path):
    cfg = train_config(cache=tiny_cache, out=tmp_path / "run", obs_frames=8, horizon_frames=5, stride_frames=7,
                      subset="all", epochs=2, hidden_size=16, edge_dim=8, num_threads=1, progress=False,
                      resident_mb=TINY_MB)
    summary = train.run(cfg)
    assert summary["epochs_run"] == 2 and summary["val"]["auc"] is not None
    again = train.run(cfg)  # streaming order is seeded too: the run repeats exactly
    assert again["val"] == summary["val"]


@pytest.mark.slow
def test_cli_set_overrides_reach_the_run_config(tiny_cache, tmp_path):
    out = tmp_path / "run"
    result = CliRunner().invoke(main, [
        "train", "--cache", str(tiny_cache), "--out", str(out), "--obs", "8", "--horizon", "5", "--epochs", "1",
        "--graph-layers", "3", "--adjacency-norm", "none", "--resident-mb", "0.2",
        "--set", "pedestrian_gru=false", "--set", "hidden_size=8", "--set", "graph_type=fully_connected",
        "--set", "aux_weights={\"look\": 2}",
    ])
    assert result.exit_code == 0, result.output
    config = json.loads((out / "config.json").read_text())
    assert config["model"]["graph_layers"] == 3 and config["model"]["adjacency_norm"] == "none"
    assert config["model"]["pedestrian_gru"] is False and config["model"]["hidden_size"] == 8
    assert config["model"]["graph_type"] == "fully_connected"
    assert config["train"]["aux_weights"] == {"look": 2} and config["train"]["resident_mb"] == 0.2


@pytest.mark.parametrize("args, message", [
    (["--set", "no_such_field=1"], "--model graph has no setting 'no_such_field'; docs/training.md"),
    (["--set", "hiden_size=8"], "has no setting 'hiden_size'; did you mean hidden_size"),
    (["--set", "dropout"], "expected NAME=VALUE, e.g. --set dropout=0.3"),
    (["--epochs", "2.5"], "Invalid value for '--epochs': '2.5' is not a whole number >= 1"),
    (["--set", "temporal=maybe"], "expected true or false"),
    (["--set", "hidden_size=big"], "hidden_size=big"),
    (["--set", "out=elsewhere"], "has no setting 'out'"),
    (["--graph-layers", "2", "--set", "graph_layers=1"], "given twice"),
    (["--model", "location", "--features", "pedestrian_only"], "--features does not apply to --model location"),
    (["--model", "location", "--protocol", "benchmark"], "--protocol does not apply to --model location"),
    (["--model", "location", "--set", "graph_type=fully_connected"], "--model location has no setting 'graph_type'"),
    (["--trapezoid", "0,1,1,1,0.6,0.6,0.4,0.6"], "--trapezoid does not apply to --model graph"),
    (["--model", "boosted", "--set", "gate_bags=2"], "--model boosted has no setting 'gate_bags'"),
])
def test_bad_overrides_are_one_clear_line(tiny_cache, tmp_path, args, message):
    result = CliRunner().invoke(main, ["train", "--cache", str(tiny_cache), "--out", str(tmp_path / "r"), *args])
    assert result.exit_code == 2, result.output
    assert message in result.output
    assert len(result.output.strip().splitlines()) == 1 and len(result.output) < 300
    assert not (tmp_path / "r").exists()
