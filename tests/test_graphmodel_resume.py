"""Crash-safe training: SIGKILL between or inside epochs, then resume, ends bit-for-bit like an
uninterrupted run; early stopping, a non-finite loss, resume refusals; the test split is never read."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from conftest import SMALL_TRAIN, SMALL_VAL

from stipgraph.cache.reader import FeatureCache, open_cache
from stipgraph.errors import InputError
from stipgraph.graphmodel.training import engine, train
from stipgraph.graphmodel.settings.config import LABELLED_SPLITS, TrainConfig
from stipgraph.graphmodel.settings.options import train_config
from stipgraph.graphmodel.training.run_replace import REPLACED_DIR
from stipgraph.graphmodel.training.rundir import LAST_FILE, load_run
from stipgraph.graphmodel.training.runlog import METRICS_FILE
from stipgraph.graphmodel.tasks.crossing import CROSSING, WindowLoss

TEST_VIDEO = SMALL_VAL[2]

CHILD = """
import json, sys
from stipgraph.graphmodel.training import train
from stipgraph.graphmodel.settings.options import train_config
fields, options = json.loads(sys.argv[1])
train.run(train_config(**fields, **options, resume=True))
"""
"""The child process: `train.run` with the options the CLI's `train --resume` passes."""


@pytest.fixture(scope="module")
def split_cache(make_jaad_root, tmp_path_factory) -> Path:
    """A geometry cache whose index has train, val and test videos."""
    from stipgraph.extract.config import FeaturesConfig
    from stipgraph.extract.run import run_features

    root = make_jaad_root(train=SMALL_TRAIN, val=SMALL_VAL[:2], unsplit=[TEST_VIDEO])
    (root / "split_ids" / "default" / "test.txt").write_text(f"{TEST_VIDEO}\n")
    out = tmp_path_factory.mktemp("split_cache") / "jaad.h5"
    cache = run_features(FeaturesConfig(dataset="jaad", root=root, out=out, progress=False))
    with open_cache(cache) as opened:
        assert {row["split"] for row in opened.rows()} == {"train", "val", "test"}
    return cache


def fields(cache: Path, out: Path, **kwargs) -> dict:
    base = dict(cache=str(cache), out=str(out), obs_frames=10, horizon_frames=6, stride_frames=10, epochs=4,
                batch_size=32, hidden_size=16, edge_dim=8, num_threads=1, progress=False)
    base.update(kwargs)
    return base


def config(cache: Path, out: Path, options: dict | None = None, resume: bool = False, **kwargs) -> TrainConfig:
    """A training config with the training settings `options` on top of `kwargs`."""
    return train_config(**fields(cache, out, **kwargs), **(options or {}), resume=resume)


def metric_rows(path: Path) -> list[dict]:
    with open(path, newline="") as handle:
        return [{k: v for k, v in row.items() if k != "seconds"} for row in csv.DictReader(handle)]


def without_seconds(history: list[dict]) -> list[dict]:
    return [{k: v for k, v in row.items() if k != "seconds"} for row in history]


def start_child(cache: Path, out: Path, options: dict, hook: dict[str, float], **kwargs) -> subprocess.Popen:
    env = dict(os.environ, **{name: str(seconds) for name, seconds in hook.items()})
    argument = json.dumps([fields(cache, out, **kwargs), options])
    return subprocess.Popen([sys.executable, "-c", CHILD, argument], env=env, cwd=Path(__file__).parent,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def kill_after_epochs(process: subprocess.Popen, out: Path, epochs: int, delay: float = 0.0,
                      timeout: float = 180.0) -> int:
    """SIGKILL `process` `delay` seconds after metrics.csv shows `epochs` epochs; returns the epochs on disk."""
    deadline = time.monotonic() + timeout
    metrics = out / METRICS_FILE
    while not metrics.is_file() or len(metric_rows(metrics)) < epochs:
        if process.poll() is not None:
            pytest.fail(f"training ended (rc {process.returncode}) before it could be killed: "
                        f"{process.stderr.read().decode()}")
        if time.monotonic() > deadline:
            process.kill()
            process.wait()
            pytest.fail(f"no {epochs} epochs within {timeout} s")
        time.sleep(0.01)
    time.sleep(delay)
    assert process.poll() is None, "training finished before the kill"
    process.send_signal(signal.SIGKILL)
    process.wait()
    process.stderr.close()
    assert process.returncode == -signal.SIGKILL
    return int(torch.load(out / LAST_FILE, weights_only=True)["epoch"])


def assert_same_state(a: dict, b: dict) -> None:
    assert set(a) == set(b)
    for key in a:
        assert torch.equal(a[key], b[key]), key


@pytest.mark.slow
@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs SIGKILL")
@pytest.mark.parametrize("case", [
    {"killed_after": 1, "between": True, "options": {"lr_schedule": "cosine", "patience": 0}, "epochs": 4},
    {"killed_after": 1, "between": False, "options": {"lr_schedule": "plateau", "patience": 2}, "epochs": 5},
], ids=["between-epochs-cosine", "inside-an-epoch-plateau"])
def test_sigkill_then_resume_equals_an_uninterrupted_run(split_cache, tmp_path, case):
    options, epochs = case["options"], case["epochs"]
    reference = train.run(config(split_cache, tmp_path / "reference", options, epochs=epochs))

    out = tmp_path / "killed"
    between = case["between"]
    # between: asleep after epoch k's files are written; inside: about the 3rd of 4 batches of epoch k + 1
    # (later if this process saw metrics.csv late; any moment before the end will do)
    hook = {train.SLOW_EPOCH_ENV: 60.0} if between else {train.SLOW_BATCH_ENV: 0.4}
    process = start_child(split_cache, out, options, hook, epochs=epochs)
    on_disk = kill_after_epochs(process, out, case["killed_after"], delay=0.0 if between else 1.0)
    assert (on_disk == case["killed_after"]) if between else (case["killed_after"] <= on_disk)
    assert on_disk < reference["epochs_run"]
    assert not (out / "calibration.json").exists()

    resumed = train.run(config(split_cache, out, options, epochs=epochs, resume=True))
    assert resumed["resumed_from"] == on_disk
    assert resumed["val"] == reference["val"]
    assert resumed["best_epoch"] == reference["best_epoch"]
    assert resumed["stopped_early"] == reference["stopped_early"]
    assert without_seconds(resumed["history"]) == without_seconds(reference["history"])
    assert metric_rows(out / "metrics.csv") == metric_rows(tmp_path / "reference" / "metrics.csv")
    best = torch.load(out / "model.pt", weights_only=True)
    expected = torch.load(tmp_path / "reference" / "model.pt", weights_only=True)
    assert best["epoch"] == expected["epoch"]
    assert_same_state(best["state_dict"], expected["state_dict"])
    assert_same_state(torch.load(out / "last.pt", weights_only=True)["model"],
                      torch.load(tmp_path / "reference" / "last.pt", weights_only=True)["model"])
    assert resumed["temperature"] == reference["temperature"]
    configs = [json.loads((folder / "config.json").read_text()) for folder in (out, tmp_path / "reference")]
    for run_config in configs:
        run_config["train"].pop("out")
    assert configs[0] == configs[1]
    assert not [p.name for p in out.iterdir() if p.name.endswith(".tmp")]


def test_last_state_loads_with_weights_only_and_resuming_a_finished_run_trains_nothing(split_cache, tmp_path):
    first = train.run(config(split_cache, tmp_path, epochs=2))
    last = torch.load(tmp_path / "last.pt", weights_only=True)
    assert last["epoch"] == 2 and last["finished"] and not last["stopped_early"]
    assert last["rng"]["numpy"]["bit_generator"] == "PCG64" and isinstance(last["rng"]["torch"], torch.Tensor)
    assert last["config"] == json.loads((tmp_path / "config.json").read_text())
    weights = (tmp_path / "model.pt").read_bytes()
    again = train.run(config(split_cache, tmp_path, epochs=2, resume=True))
    assert (tmp_path / "model.pt").read_bytes() == weights
    assert without_seconds(again["history"]) == without_seconds(first["history"])
    assert again["val"] == first["val"] and again["temperature"] == first["temperature"]


def test_resume_refuses_other_settings_and_starts_afresh_without_state(split_cache, tmp_path):
    train.run(config(split_cache, tmp_path, epochs=1))
    with pytest.raises(InputError, match=r"cannot resume with other settings \(lr 0.001 -> 0.01\)"):
        train.run(config(split_cache, tmp_path, epochs=1, lr=0.01, resume=True))
    with pytest.raises(InputError, match="patience 5 -> 1"):
        train.run(config(split_cache, tmp_path, {"patience": 1}, epochs=1, resume=True))
    fresh = tmp_path / "fresh"
    summary = train.run(config(split_cache, fresh, epochs=1, resume=True))
    assert summary["resumed_from"] is None and summary["epochs_run"] == 1
    assert "no last.pt: started afresh" in (fresh / "train.log").read_text()


def test_fresh_start_replaces_the_previous_runs_state(split_cache, tmp_path):
    train.run(config(split_cache, tmp_path, epochs=2))
    summary = train.run(config(split_cache, tmp_path, epochs=1, seed=3))
    assert summary["resumed_from"] is None
    assert torch.load(tmp_path / "last.pt", weights_only=True)["epoch"] == 1
    assert [int(r["epoch"]) for r in metric_rows(tmp_path / "metrics.csv")] == [1]


def run_files(out: Path) -> dict[str, bytes]:
    """The bytes of every file a run wrote (TensorBoard's event files aside: they name their host and time)."""
    return {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}


def test_a_failed_retrain_puts_the_previous_run_back(split_cache, tmp_path):
    train.run(config(split_cache, tmp_path, epochs=1))
    before = run_files(tmp_path)
    assert {"model.pt", "last.pt", "config.json", "metrics.csv", "train.log"} <= set(before)
    with pytest.raises(train.TrainingDiverged, match="the run the folder held before is put back") as error:
        train.run(config(split_cache, tmp_path, epochs=2, lr=1e30, grad_clip=0.0))
    assert "nothing kept" not in str(error.value)
    assert run_files(tmp_path) == before and not (tmp_path / REPLACED_DIR).exists()
    with pytest.raises(InputError, match="no_such_run: not a readable checkpoint"):
        train.run(config(split_cache, tmp_path, epochs=1, init=str(tmp_path / "no_such_run")))
    assert run_files(tmp_path) == before and not (tmp_path / REPLACED_DIR).exists()
    assert load_run(tmp_path).epoch == 1


def test_an_interrupted_retrain_keeps_the_previous_run_until_one_finishes(split_cache, tmp_path, monkeypatch):
    train.run(config(split_cache, tmp_path, epochs=1))
    before = run_files(tmp_path)
    real_epoch, epochs = engine.train_one_epoch, [0]

    def interrupted(*args, **kwargs):
        epochs[0] += 1
        if epochs[0] == 2:
            raise KeyboardInterrupt
        return real_epoch(*args, **kwargs)

    monkeypatch.setattr(engine, "train_one_epoch", interrupted)
    with pytest.raises(KeyboardInterrupt):
        train.run(config(split_cache, tmp_path, epochs=3, seed=5))
    assert run_files(tmp_path / REPLACED_DIR) == before  # the earlier run waits
    assert torch.load(tmp_path / LAST_FILE, weights_only=True)["epoch"] == 1  # the new one can be resumed
    with pytest.raises(train.TrainingDiverged, match="put back"):  # a fresh retrain fails: the earlier run is back
        train.run(config(split_cache, tmp_path, epochs=2, lr=1e30, grad_clip=0.0))
    assert run_files(tmp_path) == before and not (tmp_path / REPLACED_DIR).exists()
    epochs[0] = 0
    with pytest.raises(KeyboardInterrupt):
        train.run(config(split_cache, tmp_path, epochs=3, seed=5))
    summary = train.run(config(split_cache, tmp_path, epochs=3, seed=5, resume=True))
    assert summary["resumed_from"] == 1 and summary["epochs_run"] == 3
    assert not (tmp_path / REPLACED_DIR).exists() and load_run(tmp_path).config["train"]["seed"] == 5


@pytest.mark.parametrize("model", ["graph", "boosted"])
def test_a_cross_validation_of_another_cache_is_refused_before_training(split_cache, tmp_path, model, monkeypatch):
    base = dict(cache=str(split_cache), out=str(tmp_path), obs_frames=10, horizon_frames=6, stride_frames=10,
                num_threads=1, progress=False, model=model, **({"epochs": 1} if model == "graph" else {}))
    train.run(train_config(**base))
    before = run_files(tmp_path)
    with open_cache(split_cache) as cache:
        identity = dict(cache.identity(), config_hash="another")
    cv_json = tmp_path.parent / f"{tmp_path.name}_cv.json"
    cv_json.write_text(json.dumps({"train": {}, "model": model, "calibration": {"temperature": 1.0},
                                   "cache": identity}))
    monkeypatch.setattr(engine, "train_one_epoch", lambda *a, **k: pytest.fail("trained before the check"))
    monkeypatch.setattr(train.classical, "fit", lambda *a, **k: pytest.fail("fitted before the check"))
    with pytest.raises(InputError, match="this cross-validation ran on another cache"):
        train.run(train_config(**base, train_splits=("train", "val"), from_cv=str(cv_json)))
    assert run_files(tmp_path) == before


def test_early_stopping_after_patience_epochs(split_cache, tmp_path, monkeypatch):
    scores = iter([(0.9, 0.9), (0.8, 0.8), (0.7, 0.7), (0.95, 0.95)])
    monkeypatch.setattr(CROSSING, "score", lambda metrics: next(scores))
    summary = train.run(config(split_cache, tmp_path, {"patience": 2}, epochs=10))
    assert summary["stopped_early"] and summary["epochs_run"] == 3 and summary["best_epoch"] == 1
    assert torch.load(tmp_path / "model.pt", weights_only=True)["epoch"] == 1
    assert "early stop" in (tmp_path / "train.log").read_text()


def test_non_finite_loss_stops_with_one_line_and_keeps_the_last_good_epoch(split_cache, tmp_path, monkeypatch):
    epochs, real_epoch, real_loss = [0], engine.train_one_epoch, WindowLoss.__call__
    calls = {}

    def counting_epoch(*args, **kwargs):
        epochs[0] += 1
        return real_epoch(*args, **kwargs)

    def poisoned(self, out, batch):
        loss = real_loss(self, out, batch)
        if torch.is_inference_mode_enabled():
            return loss
        calls[epochs[0]] = calls.get(epochs[0], 0) + 1
        return loss * float("nan") if (epochs[0], calls[epochs[0]]) == (2, 2) else loss

    monkeypatch.setattr(engine, "train_one_epoch", counting_epoch)
    monkeypatch.setattr(WindowLoss, "__call__", poisoned)
    with pytest.raises(train.TrainingDiverged) as error:
        train.run(config(split_cache, tmp_path, epochs=4))
    message = str(error.value)
    assert isinstance(error.value, InputError) and "\n" not in message
    assert "training loss is nan at epoch 2, batch 2" in message and "kept last.pt of epoch 1" in message
    assert torch.load(tmp_path / "last.pt", weights_only=True)["epoch"] == 1
    assert torch.load(tmp_path / "model.pt", weights_only=True)["epoch"] == 1
    assert [int(r["epoch"]) for r in metric_rows(tmp_path / "metrics.csv")] == [1]
    assert not (tmp_path / "calibration.json").exists()
    assert not [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_an_absurd_learning_rate_stops_in_the_first_epoch(split_cache, tmp_path):
    with pytest.raises(train.TrainingDiverged, match=r"at epoch 1, batch \d+ \(lr 1e\+30\).*nothing kept"):
        train.run(config(split_cache, tmp_path, epochs=2, lr=1e30, grad_clip=0.0))
    assert not (tmp_path / "last.pt").exists() and not (tmp_path / "model.pt").exists()


def test_training_never_reads_the_test_split(split_cache, tmp_path, monkeypatch):
    with open_cache(split_cache) as cache:
        test_videos = {row["video"] for row in cache.rows(split="test")}
    assert test_videos == {TEST_VIDEO}
    asked, loaded = [], set()
    real_targets, real_rows, real_load, real_context = (FeatureCache.track_targets, FeatureCache.rows,
                                                        FeatureCache.load_track, FeatureCache.load_context)

    def rows(self, split=None, kinds=None, videos=None):
        asked.extend([split] if split is None or isinstance(split, str) else split)
        return real_rows(self, split, kinds, videos)

    def track_targets(self, split=None, kinds=None, videos=None):
        asked.extend([split] if split is None or isinstance(split, str) else split)
        return real_targets(self, split, kinds, videos)

    def load_track(self, video, track):
        loaded.add(video)
        return real_load(self, video, track)

    def load_context(self, video):
        loaded.add(video)
        return real_context(self, video)

    monkeypatch.setattr(FeatureCache, "rows", rows)
    monkeypatch.setattr(FeatureCache, "track_targets", track_targets)
    monkeypatch.setattr(FeatureCache, "load_track", load_track)
    monkeypatch.setattr(FeatureCache, "load_context", load_context)
    train.run(config(split_cache, tmp_path, epochs=1))
    assert asked and set(asked) <= set(LABELLED_SPLITS)
    assert loaded and not loaded & test_videos


def test_bad_training_options_are_input_errors(split_cache, tmp_path):
    for options, pattern in (({"patience": -1}, "patience"), ({"lr_schedule": "step"}, "lr_schedule"),
                             ({"min_lr": 1.0}, "min_lr")):
        with pytest.raises(InputError, match=pattern):
            train.run(config(split_cache, tmp_path, options, epochs=1))
