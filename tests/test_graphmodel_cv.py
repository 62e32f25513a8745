"""Cross-validation: folds disjoint by video over train and val, the test split never read, intervals
that hold their mean, a killed cv resuming to the same result, and the final train-and-val run."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import TEST_VIDEO

from stipgraph.cache.reader import FeatureCache, open_cache
from stipgraph.cli import main
from stipgraph.errors import InputError
from stipgraph.graphmodel.evaluation import evaluate
from stipgraph.graphmodel.training import train
from stipgraph.graphmodel.settings.config import EvalConfig
from stipgraph.graphmodel.experiments.cv import CVConfig, assign_folds, run_cv
from stipgraph.graphmodel.settings.options import train_config

SETTINGS = dict(obs_frames=10, horizon_frames=6, stride_frames=10, epochs=2, batch_size=32, hidden_size=16,
                edge_dim=8, num_threads=1, progress=False)


def cv_config(cache: Path, folder: Path, folds: int = 3, **settings) -> CVConfig:
    options = {**SETTINGS, **settings}
    if settings.get("model") == "boosted":  # a classical model: no network settings
        options = {k: v for k, v in options.items() if k not in ("hidden_size", "edge_dim", "batch_size")}
    return CVConfig(train=train_config(cache=cache, out=folder, **options), json_out=folder / "cv.json",
                    out=folder / "folds", folds=folds, bootstrap=200, progress=False)


def without_seconds(result: dict) -> dict:
    """A cv's results without its timing and the path of its pooled file."""
    return {key: value for key, value in result.items() if key not in ("seconds", "pooled_file")}


def test_folds_are_disjoint_by_video_and_hold_both_classes():
    rng = np.random.default_rng(0)
    videos = np.repeat([f"v{i}" for i in range(20)], 7)
    labels = rng.integers(0, 2, len(videos))
    folds = assign_folds(videos, labels, 5, seed=0)
    assert sorted(v for fold in folds for v in fold) == sorted(set(videos))
    for fold in folds:
        assert len({int(label) for label in labels[np.isin(videos, fold)]}) == 2
    assert assign_folds(videos, labels, 5, seed=0) == folds and assign_folds(videos, labels, 5, seed=1) != folds
    with pytest.raises(InputError, match="folds must be in 2..20"):
        assign_folds(videos, labels, 21, seed=0)


@pytest.fixture(scope="module")
def cross_validated(split_cache, tmp_path_factory):
    folder = tmp_path_factory.mktemp("run")
    return folder, run_cv(cv_config(split_cache, folder))


def test_cv_covers_train_and_val_videos_once_and_never_the_test_split(split_cache, tmp_path, monkeypatch):
    loaded, splits = set(), []
    real_load, real_rows = FeatureCache.load_track, FeatureCache.rows

    def load_track(self, video, track):
        loaded.add(video)
        return real_load(self, video, track)

    def rows(self, split=None, kinds=None, videos=None):
        splits.extend([split] if split is None or isinstance(split, str) else split)
        return real_rows(self, split, kinds, videos)

    monkeypatch.setattr(FeatureCache, "load_track", load_track)
    monkeypatch.setattr(FeatureCache, "rows", rows)
    result = run_cv(cv_config(split_cache, tmp_path, model="boosted"))
    assert loaded and TEST_VIDEO not in loaded and None not in splits and "test" not in splits
    held = [video for fold in result["per_fold"] for video in fold["videos"]]
    assert len(held) == len(set(held)) and TEST_VIDEO not in held
    with open_cache(split_cache) as cache:
        labelled = {row["video"] for row in cache.rows(("train", "val")) if row["kind"] == "beh"}
    assert set(held) <= labelled and result["windows"] == sum(fold["windows"] for fold in result["per_fold"])
    for fold in result["per_fold"]:
        trained_on = json.loads((tmp_path / "folds" / f"r0_f{fold['fold']}" / "run" / "config.json").read_text())
        assert not set(trained_on["train"]["videos"]) & set(fold["videos"])  # never trained on what it scores


def test_cv_json_has_every_eval_key_with_intervals_that_hold_their_mean(cross_validated):
    folder, result = cross_validated
    assert json.loads((folder / "cv.json").read_text()) == json.loads(json.dumps(result))
    for key in ("accuracy_mean", "accuracy_last", "auc", "auc_benchmark", "f1", "precision", "recall", "ece"):
        assert key in result["value"]
        block = result["metrics"][key]
        assert block["ci95"][0] <= block["mean"] <= block["ci95"][1], key
    for subset in ("onset", "crossing"):
        assert result["value"][subset]["samples"] > 0 and "accuracy_mean" in result["metrics"][subset]
    assert len(result["metrics"]["accuracy_per_frame"]) == 6
    assert result["calibration"]["fitted_on"] == "cv" and result["calibration"]["temperature"] > 0
    assert all(fold["epochs_run"] == 2 for fold in result["per_fold"])  # nothing selected on the held-out fold


def test_a_rerun_keeps_finished_folds_and_other_options_are_refused(cross_validated, split_cache):
    folder, result = cross_validated
    started = time.perf_counter()
    again = run_cv(cv_config(split_cache, folder))
    assert without_seconds(again) == without_seconds(result) and time.perf_counter() - started < 60
    with pytest.raises(InputError, match="other options"):
        run_cv(cv_config(split_cache, folder, epochs=3))


CHILD = """
import sys
from pathlib import Path
sys.path.insert(0, sys.argv[2])
from test_graphmodel_cv import cv_config
from stipgraph.graphmodel.experiments.cv import run_cv
run_cv(cv_config(Path(sys.argv[1]), Path(sys.argv[3])))
"""


@pytest.mark.slow
@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs SIGKILL")
def test_a_killed_cv_resumes_to_the_uninterrupted_result(split_cache, cross_validated, tmp_path):
    _, reference = cross_validated
    env = dict(os.environ, **{train.SLOW_EPOCH_ENV: "4"})  # time to kill it asleep after an epoch
    process = subprocess.Popen([sys.executable, "-c", CHILD, str(split_cache), str(Path(__file__).parent),
                                str(tmp_path)], env=env, cwd=Path(__file__).parent, stderr=subprocess.PIPE)
    inside = tmp_path / "folds" / "r0_f1" / "run" / "last.pt"  # the second fold, after its first epoch
    deadline = time.monotonic() + 240
    while not inside.exists():
        assert process.poll() is None, process.stderr.read().decode()
        assert time.monotonic() < deadline, "the second fold did not start in time"
        time.sleep(0.05)
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert (tmp_path / "folds" / "r0_f0" / "oof.npz").exists() and not (tmp_path / "folds" / "r0_f1" / "oof.npz").exists()
    resumed = run_cv(cv_config(split_cache, tmp_path))
    assert without_seconds(resumed) == without_seconds(reference)
    with np.load(resumed["pooled_file"]) as again, np.load(reference["pooled_file"]) as first:
        assert sorted(again.files) == sorted(first.files)
        assert all(np.array_equal(again[name], first[name]) for name in first.files)


def test_final_run_on_train_and_val_takes_the_cv_settings_and_temperature(cross_validated, split_cache, tmp_path):
    folder, result = cross_validated
    summary = train.run(train_config(cache=split_cache, out=tmp_path / "both", train_splits=("train", "val"),
                                     **SETTINGS))
    assert summary["val_windows"] == 0 and summary["epochs_run"] == 2 and summary["best_epoch"] == 2
    assert not (tmp_path / "both" / "calibration.json").exists()
    with open_cache(split_cache) as cache:
        videos = {row["video"] for row in cache.rows(("train", "val"))}
    config = json.loads((tmp_path / "both" / "config.json").read_text())
    assert config["train"]["train_splits"] == ["train", "val"] and TEST_VIDEO not in videos - {TEST_VIDEO}
    runner = CliRunner()
    final = tmp_path / "final"
    done = runner.invoke(main, ["train", "--cache", str(split_cache), "--out", str(final), "--from-cv",
                                str(folder / "cv.json")])
    assert done.exit_code == 0, done.output
    calibration = json.loads((final / "calibration.json").read_text())
    assert calibration["fitted_on"] == "cv" and calibration["temperature"] == result["calibration"]["temperature"]
    scored = evaluate.run(EvalConfig(cache=split_cache, checkpoint=final, split="test", bootstrap=50))
    assert scored["temperature"] == calibration["temperature"] and scored["ci95"]["accuracy_mean"]["ci95"]
    printed = runner.invoke(main, ["eval", "--cache", str(split_cache), "--checkpoint", str(final), "--split", "test",
                                   "--bootstrap", "40"])
    assert printed.exit_code == 0 and "95% interval" in printed.output, printed.output
    bare = runner.invoke(main, ["eval", "--cache", str(split_cache), "--checkpoint", str(final), "--split", "test",
                                "--bootstrap", "0"])
    assert bare.exit_code == 0 and "95% interval" not in bare.output, bare.output
    refused = runner.invoke(main, ["train", "--cache", str(split_cache), "--out", str(tmp_path / "x"), "--from-cv",
                                   str(folder / "cv.json"), "--lr", "0.1"])
    assert refused.exit_code == 2 and "drop --lr" in refused.output


def test_cv_command_prints_intervals_and_refuses_bad_folds(split_cache, tmp_path):
    runner = CliRunner()
    args = ["cv", "--cache", str(split_cache), "--model", "constant_velocity", "--obs", "10", "--horizon", "6",
            "--json", str(tmp_path / "cv.json"), "--no-progress", "--bootstrap", "100"]
    done = runner.invoke(main, [*args, "--folds", "2"])
    assert done.exit_code == 0, done.output
    assert "auc" in done.output and "[" in done.output and "95% interval" in done.output
    refused = runner.invoke(main, [*args, "--folds", "50", "--json", str(tmp_path / "other.json")])
    assert refused.exit_code == 2 and "folds must be in 2.." in refused.output


def test_cv_refuses_torchrun(split_cache, tmp_path, monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "2")
    with pytest.raises(InputError, match="without torchrun"):
        run_cv(cv_config(split_cache, tmp_path))
