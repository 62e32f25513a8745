"""`--appearance`: the per-box orientation and appearance flags of a real JAAD cache appended to the pedestrian
node (flags, unknown as 0, then a known column per group), for the networks and the boosted models; `none`
reads nothing and draws nothing; training hides whole windows at random, eval and cv can hide every window;
no flag of a frame after a window's last observed frame reaches its prediction; a cache without the group is
one line."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from support.online_runs import train_run

from stipgraph.cache.reader import open_cache
from stipgraph.cache.schema import APPEARANCE_FIELDS, ORIENTATION_FIELDS
from stipgraph.cli import main
from stipgraph.datasets import synth
from stipgraph.errors import InputError
from stipgraph.extract.config import FeaturesConfig
from stipgraph.extract.run import run_features
from stipgraph.graphmodel.models import classical
from stipgraph.graphmodel.settings.options import train_config, train_config_from_cv
from stipgraph.graphmodel.tasks.appearance import appearance_columns, column_names
from stipgraph.graphmodel.tasks.crossing_samples import SampleSet
from stipgraph.graphmodel.training import rundir
from stipgraph.protocols import make_windows

torch.set_num_threads(1)
OBS, HORIZON = 10, 6


def windows_of(cache, stride=7):
    windows = make_windows(cache.track_targets(), "paper", OBS, HORIZON, subset="beh", stride_frames=stride)
    assert windows
    return windows


def invoke(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_columns_are_the_flags_unknown_as_zero_then_known():
    flags = np.array([[1, 0, 0, 0], [-1, -1, -1, -1], [0, 0, 1, 0]], np.int8)
    columns = appearance_columns([flags])
    assert columns.dtype == np.float32
    assert columns.tolist() == [[1, 0, 0, 0, 1], [0, 0, 0, 0, 0], [0, 0, 1, 0, 1]]
    assert column_names(("orientation",)) == (*ORIENTATION_FIELDS, "orientation_known")
    assert len(column_names(("orientation", "appearance"))) == 26 == 4 + 1 + len(APPEARANCE_FIELDS) + 1


@pytest.mark.parametrize("choice, width", [("orientation", 5), ("all", 26)])
def test_sample_sets_append_the_cached_flags(tiny_cache, choice, width):
    groups = ("orientation",) if choice == "orientation" else ("orientation", "appearance")
    with open_cache(tiny_cache) as cache:
        windows = windows_of(cache)
        plain = SampleSet(cache, windows, "paper")
        widened = SampleSet(cache, windows, "paper", appearance=groups)
        assert widened.dims["pedestrian"] == plain.dims["pedestrian"] + width == cache.pedestrian_dim + width
        first, second = plain.batch(range(len(windows))), widened.batch(range(len(windows)))
        assert torch.equal(second["pedestrian"][..., : cache.pedestrian_dim], first["pedestrian"])
        for key in first:
            if key != "pedestrian":
                assert torch.equal(first[key], second[key]), key
        known = 0
        for index, window in enumerate(windows):
            arrays = cache.load_track(window.video, window.track)
            expected = appearance_columns([getattr(arrays, group)[window.start : window.stop] for group in groups])
            np.testing.assert_array_equal(second["pedestrian"][index, :, cache.pedestrian_dim :].numpy(), expected)
            known += int(expected[:, 4].sum())
        assert known > 0  # the tiny cache's behaviour tracks have orientation records
        mean, _ = widened.feature_stats()["pedestrian"]
        assert mean.shape == (cache.pedestrian_dim + width,)


def test_none_reads_the_cache_rows_as_they_are(tiny_cache):
    with open_cache(tiny_cache) as cache:
        windows = windows_of(cache)
        samples = SampleSet(cache, windows, "paper", appearance=(), appearance_dropout=0.5)
        batch = samples.batch(range(len(windows)))
        for index, window in enumerate(windows):
            stored = cache.load_track(window.video, window.track).pedestrian[window.start : window.stop]
            np.testing.assert_array_equal(batch["pedestrian"][index].numpy(), stored)
        rng, reference = np.random.default_rng(3), np.random.default_rng(3)
        samples.order(shuffle=True, rng=rng)
        reference.shuffle(np.arange(len(windows)))
        assert rng.bit_generator.state == reference.bit_generator.state  # no dropout draw without columns


def test_dropout_hides_whole_windows_of_training_epochs_only(tiny_cache):
    with open_cache(tiny_cache) as cache:
        windows = windows_of(cache, stride=3)
        samples = SampleSet(cache, windows, "paper", appearance=("orientation",), appearance_dropout=0.5)
        visible = samples.batch(range(len(windows)))["pedestrian"][..., -5:]
        assert visible[..., -1].any()
        samples.order(shuffle=True, rng=np.random.default_rng(0))
        dropped = samples.batch(range(len(windows)))["pedestrian"][..., -5:]
        hidden = (dropped == 0).all(dim=2).all(dim=1)  # (W,) every column of every frame 0
        changed = (dropped != visible).any(dim=2).any(dim=1)
        assert torch.equal(changed, hidden & visible.any(dim=2).any(dim=1))
        assert 0.3 < hidden.float().mean() < 0.7
        samples.order(shuffle=False)
        assert torch.equal(samples.batch(range(len(windows)))["pedestrian"][..., -5:], visible)
        every = samples.hidden_appearance().batch(range(len(windows)))["pedestrian"]
        assert not every[..., -5:].any()
        assert torch.equal(every[..., :-5], samples.batch(range(len(windows)))["pedestrian"][..., :-5])


@pytest.fixture(scope="module")
def runs(tiny_cache, tmp_path_factory):
    """A graph network and a boosted_switching model trained with --appearance orientation on the tiny cache."""
    folder = tmp_path_factory.mktemp("appearance_runs")
    graph = train_run(tiny_cache, folder / "graph", appearance="orientation")
    boosted = folder / "switching"
    from stipgraph.graphmodel.training import train

    train.run(train_config(cache=tiny_cache, out=boosted, model="boosted_switching", obs_frames=OBS,
                           horizon_frames=HORIZON, appearance="orientation", gate_bags=2, num_threads=1,
                           progress=False))
    return {"graph": graph, "boosted_switching": boosted}


def test_runs_record_the_groups_and_read_their_width(runs, tiny_cache):
    with open_cache(tiny_cache) as cache:
        dim = cache.pedestrian_dim
    for run_dir in runs.values():
        config = json.loads((run_dir / "config.json").read_text())
        assert config["train"]["appearance"] == "orientation"
        assert config["cache"]["pedestrian_dim"] == dim  # the cache's identity, unchanged
    network = rundir.load_run(runs["graph"]).network
    assert network.config.pedestrian_dim == dim + 5
    assert json.loads((runs["boosted_switching"] / "config.json").read_text())["model"]["appearance"] == "orientation"


class FutureFlagsCache:
    """The same cache with every appearance flag of each track's boxes after `cutoff[(video, track)]` (a row)
    changed: flipped where known, set to a random 0/1 where unknown."""

    def __init__(self, cache, cutoff):
        self.cache, self.cutoff = cache, cutoff
        self.rng = np.random.default_rng(0)

    def __getattr__(self, name):
        return getattr(self.cache, name)

    def load_track(self, video, track):
        arrays = self.cache.load_track(video, track)
        after = self.cutoff[(video, track)]
        changed = {}
        for group in ("orientation", "appearance"):
            values = getattr(arrays, group).copy()
            tail = values[after:]
            values[after:] = np.where(tail >= 0, 1 - tail, self.rng.integers(0, 2, tail.shape)).astype(np.int8)
            changed[group] = values
        return dataclasses.replace(arrays, **changed)


@pytest.mark.parametrize("model", ["graph", "boosted_switching"])
def test_no_future_flag_reaches_a_window(runs, tiny_cache, model):
    """The first window of every track, scored with every flag after its last observed frame changed: the
    same probabilities, bit for bit (and changing the observed frames' flags does change them)."""
    loaded = rundir.load_run(runs[model])
    with open_cache(tiny_cache) as cache:
        first = {}
        for window in windows_of(cache, stride=5):
            first.setdefault((window.video, window.track), window)
        windows = list(first.values())
        cutoff = {key: window.stop for key, window in first.items()}
        before = loaded.predict(SampleSet(cache, windows, "paper", appearance=("orientation",)), HORIZON)
        changed = SampleSet(FutureFlagsCache(cache, cutoff), windows, "paper", appearance=("orientation",))
        assert any((changed.track(w).pedestrian[w.stop :, -5:] != 0).any() for w in windows)
        after = loaded.predict(changed, HORIZON)
        np.testing.assert_array_equal(after["future_logits"], before["future_logits"])
        earlier = {key: window.start for key, window in first.items()}
        moved = loaded.predict(SampleSet(FutureFlagsCache(cache, earlier), windows, "paper",
                                         appearance=("orientation",)), HORIZON)
        assert not np.array_equal(moved["future_logits"], before["future_logits"])


@pytest.mark.parametrize("model", ["graph", "boosted_switching"])
def test_eval_hides_the_group_and_says_so(runs, tiny_cache, tmp_path, model):
    shown, hidden = tmp_path / "shown.json", tmp_path / "hidden.json"
    for out, extra in ((shown, ()), (hidden, ("--hide-appearance",))):
        result = invoke("eval", "--cache", tiny_cache, "--checkpoint", runs[model], "--bootstrap", 0,
                        "--json", out, *extra)
        assert result.exit_code == 0, result.output
    one, two = json.loads(shown.read_text()), json.loads(hidden.read_text())
    assert (one["appearance"], one["appearance_hidden"], two["appearance_hidden"]) == ("orientation", False, True)
    assert one["samples"] == two["samples"]
    assert one["accuracy_mean"] != two["accuracy_mean"] or one["auc"] != two["auc"]


def test_hidden_eval_of_a_run_without_appearance_is_one_line_and_it_ensembles_with_one(runs, tiny_cache, tmp_path):
    from stipgraph.graphmodel.evaluation.ensemble import run_ensemble

    run_dir = train_run(tiny_cache, tmp_path / "plain", model="gru_boxes")
    result = invoke("eval", "--cache", tiny_cache, "--checkpoint", run_dir, "--hide-appearance")
    assert result.exit_code == 2
    assert "reads no appearance flags" in result.output and len(result.output.strip().splitlines()) == 1
    mixed = run_ensemble(tiny_cache, [run_dir, runs["graph"], runs["boosted_switching"]])
    assert mixed["samples"] > 0 and mixed["auc"] is not None


def test_none_with_or_without_dropout_trains_the_same_weights(tiny_cache, tmp_path):
    """`--appearance none` draws nothing: its dropout setting leaves the weights bit-identical."""
    first = train_run(tiny_cache, tmp_path / "a", appearance_dropout=0.0)
    second = train_run(tiny_cache, tmp_path / "b", appearance_dropout=0.5)
    one, two = (torch.load(run / "model.pt", weights_only=True)["state_dict"] for run in (first, second))
    assert one.keys() == two.keys() and all(torch.equal(one[k], two[k]) for k in one)


@pytest.mark.parametrize("model", ["gru_boxes", "concat", "boosted"])
def test_every_model_reads_the_columns(tiny_cache, tmp_path, model):
    settings = {"model": model} if model != "boosted" else {"model": model, "epochs": 1}
    if model == "boosted":
        from stipgraph.graphmodel.training import train

        run_dir = tmp_path / model
        train.run(train_config(cache=tiny_cache, out=run_dir, model=model, obs_frames=OBS, horizon_frames=HORIZON,
                               appearance="all", num_threads=1, progress=False))
    else:
        run_dir = train_run(tiny_cache, tmp_path / model, appearance="all", **settings)
    loaded = rundir.load_run(run_dir)
    with open_cache(tiny_cache) as cache:
        samples = loaded.spec.task.sample_set(cache, "val", loaded.train)
        assert samples.appearance_width == 26
        shown = loaded.predict(samples, HORIZON)["future_logits"]
        hidden = loaded.predict(samples.hidden_appearance(), HORIZON)["future_logits"]
    assert shown.shape == hidden.shape and np.isfinite(hidden).all()
    if model == "boosted":
        assert classical.appearance_features(samples).shape == (len(samples), 5 * 26)


def test_constant_velocity_refuses_appearance(tiny_cache, tmp_path):
    result = invoke("train", "--cache", tiny_cache, "--out", tmp_path / "cv", "--model", "constant_velocity",
                    "--appearance", "orientation")
    assert result.exit_code == 2 and "box alone" in result.output


def test_a_cache_without_the_group_is_one_line(tmp_path):
    root = synth.generate("pie", tmp_path / "root", videos=2, seed=1, frames=60, write_videos=False)
    cache = run_features(FeaturesConfig(dataset="pie", root=root, out=tmp_path / "pie.h5", progress=False))
    result = invoke("train", "--cache", cache, "--out", tmp_path / "run", "--model", "boosted",
                    "--appearance", "orientation")
    assert result.exit_code == 2
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and str(cache) in lines[0] and "its appearance groups: none" in lines[0], lines


def test_from_cv_carries_the_appearance(tmp_path):
    record = {"model": "boosted_switching", "train": {"cache": "x.h5", "out": "o", "model": "boosted_switching",
                                                      "appearance": "orientation", "appearance_dropout": 0.2},
              "calibration": {"temperature": 1.0}, "cache": {}}
    path = tmp_path / "cv.json"
    path.write_text(json.dumps(record))
    config = train_config_from_cv(path, cache=tmp_path / "x.h5", out=tmp_path / "final")
    assert (config.appearance, config.appearance_dropout, config.train_splits) == ("orientation", 0.2,
                                                                                   ("train", "val"))


def test_runs_and_cvs_recorded_before_the_setting_resume(tiny_cache, tmp_path):
    """A last.pt or cv record written before `appearance` existed ran as its default: resuming it is no change."""
    from stipgraph.graphmodel.experiments import cv as cross_validation
    from stipgraph.graphmodel.settings.config import CVConfig
    from stipgraph.graphmodel.training import train

    run_dir = train_run(tiny_cache, tmp_path / "run", model="gru_boxes")
    last = torch.load(run_dir / "last.pt", weights_only=False)
    for key in ("appearance", "appearance_dropout"):
        del last["config"]["train"][key]
    torch.save(last, run_dir / "last.pt")
    summary = train.run(train_config(cache=tiny_cache, out=run_dir, model="gru_boxes", obs_frames=OBS,
                                     horizon_frames=HORIZON, epochs=1, batch_size=32, hidden_size=16, edge_dim=8, num_threads=1,
                                     progress=False, resume=True))
    assert summary["resumed_from"] == 1
    settings = train_config(cache=tiny_cache, out=tmp_path / "folds", model="boosted").resolved()
    config = CVConfig(train=settings, json_out=tmp_path / "cv.json", out=tmp_path / "folds")
    identity = {**cross_validation._identity(config, settings), "cache": {}}
    older = json.loads(json.dumps(identity))
    del older["train"]["appearance"], older["train"]["appearance_dropout"]
    (tmp_path / "folds" / "r0_f0").mkdir(parents=True)
    (tmp_path / "folds" / "r0_f0" / "oof.npz").write_bytes(b"")  # a finished fold
    (tmp_path / "folds" / "cv_config.json").write_text(json.dumps(older))
    assert cross_validation._open_folder(config, identity) == tmp_path / "folds"
    other = dict(identity, train=dict(identity["train"], appearance="orientation"))
    with pytest.raises(InputError, match="other options"):
        cross_validation._open_folder(config, other)


def test_the_dropout_of_runs_that_read_no_appearance_is_no_change(tiny_cache, tmp_path):
    """A run or cv recorded with the old default dropout (0.3) and no appearance resumes under the new one (0.5):
    the dropout hides nothing there. With orientation, the same two dropouts are other options."""
    from stipgraph.graphmodel.experiments import cv as cross_validation
    from stipgraph.graphmodel.settings.config import CVConfig
    from stipgraph.graphmodel.training import train

    run_dir = train_run(tiny_cache, tmp_path / "run", model="gru_boxes", appearance_dropout=0.3)
    summary = train.run(train_config(cache=tiny_cache, out=run_dir, model="gru_boxes", obs_frames=OBS,
                                     horizon_frames=HORIZON, epochs=1, batch_size=32, hidden_size=16, edge_dim=8,
                                     num_threads=1, progress=False, resume=True))
    assert summary["resumed_from"] == 1
    settings = train_config(cache=tiny_cache, out=tmp_path / "folds", model="boosted").resolved()
    assert settings.appearance_dropout == 0.5
    config = CVConfig(train=settings, json_out=tmp_path / "cv.json", out=tmp_path / "folds")
    identity = {**cross_validation._identity(config, settings), "cache": {}}
    (tmp_path / "folds" / "r0_f0").mkdir(parents=True)
    (tmp_path / "folds" / "r0_f0" / "oof.npz").write_bytes(b"")  # a finished fold
    older = dict(identity, train=dict(identity["train"], appearance_dropout=0.3))
    (tmp_path / "folds" / "cv_config.json").write_text(json.dumps(older))
    assert cross_validation._open_folder(config, identity) == tmp_path / "folds"
    oriented = dict(identity, train=dict(identity["train"], appearance="orientation"))
    (tmp_path / "folds" / "cv_config.json").write_text(json.dumps(dict(older, train=dict(older["train"],
                                                                                      appearance="orientation"))))
    with pytest.raises(InputError, match="other options"):
        cross_validation._open_folder(config, oriented)


def test_a_node_of_appearance_alone_reads_the_flags_and_no_box_column():
    """`pedestrian_inputs appearance`: the pedestrian node reads the last `appearance_width` columns alone, so a
    change of any other pedestrian column moves no logit, and a change of a flag does."""
    from support.model_inputs import build_model, random_model_inputs, small_model_config

    torch.manual_seed(0)
    model = build_model(small_model_config(appearance_width=2, pedestrian_inputs="appearance")).eval()
    inputs = random_model_inputs(batch=2, frames=6, seed=1, present_objects=1)
    with torch.no_grad():
        base = model(**inputs)["future_logits"]
        boxes = {**inputs, "pedestrian": inputs["pedestrian"].clone()}
        boxes["pedestrian"][..., :-2] += 3.0
        flags = {**inputs, "pedestrian": inputs["pedestrian"].clone()}
        flags["pedestrian"][..., -1] += 3.0
        assert torch.equal(model(**boxes)["future_logits"], base)
        assert not torch.allclose(model(**flags)["future_logits"], base)
    assert model.embed_pedestrian[0].in_features == 2


def test_a_node_of_appearance_alone_needs_the_group(tiny_cache, tmp_path):
    result = invoke("train", "--cache", tiny_cache, "--out", tmp_path / "run", "--set", "pedestrian_inputs=appearance",
                    "--epochs", "1")
    assert result.exit_code == 2 and "needs --appearance" in result.output, result.output
    assert len(result.output.strip().splitlines()) == 1
