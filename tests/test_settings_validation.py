"""Bad training and model settings (`--set`, the options of train and cv) as one line naming the setting and
exit code 2, before anything is written; the `--set` values that are fine taken as given; and a cv folder
left by a cv that finished no fold replaced by a rerun with other options."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import torch
from click.testing import CliRunner

from stipgraph.cli import main
from stipgraph.errors import InputError
from stipgraph.graphmodel.training import train
from stipgraph.graphmodel.settings.config import CrossingTrainConfig
from stipgraph.graphmodel.experiments.cv import CV_CONFIG_FILE, OOF_FILE, CVConfig, run_cv
from stipgraph.graphmodel.settings.config import SIZE, fields_with
from stipgraph.graphmodel.settings.model import ModelConfig
from stipgraph.graphmodel.settings.options import train_config

FAST = ["--obs", "10", "--horizon", "6", "--epochs", "1", "--batch-size", "16"]
"""Small windows and one epoch, so a run that is let through is short."""


def invoke(*args: Any):
    return CliRunner().invoke(main, [str(a) for a in args])


def assert_one_line(result, *needles: str) -> str:
    """Exit code 2, a single `error: ...` line holding every needle, and no traceback."""
    lines = result.output.strip().splitlines()
    assert result.exit_code == 2, result.output
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    assert "Traceback" not in result.output
    for needle in needles:
        assert needle in lines[0], result.output
    return lines[0]


@pytest.fixture()
def captured(monkeypatch) -> list:
    """The configs `stipgraph train` hands to training, which is not run (a summary is returned instead)."""
    configs: list = []

    def run(cfg):
        configs.append(cfg)
        return {"best_epoch": 1}

    monkeypatch.setattr(train, "run", run)
    return configs


@pytest.mark.parametrize("setting, needles", [
    ("hidden_size=-3", ["hidden_size must be a positive whole number, not -3"]),
    ("hidden_size=0", ["hidden_size must be a positive whole number, not 0"]),
    ("edge_dim=0", ["edge_dim must be a positive whole number, not 0"]),
    ("wide_hidden=0", ["wide_hidden must be a positive whole number, not 0"]),
    ("cnn_kernel=-1", ["cnn_kernel must be a positive whole number"]),
    ("device=foo", ["device must be cpu, cuda or cuda:N, not 'foo'"]),
    ("aux_weights=[1,2]", ["aux_weights must be a JSON object", "not [1, 2]"]),
    ("aux_weights=foo", ["aux_weights must be a JSON object", "look", "not 'foo'"]),
    ('aux_weights={"look": "x"}', ["aux_weights must give each name a number >= 0"]),
    ("grad_clip=-1", ["grad_clip must be a number >= 0 (0: no clipping), not -1.0"]),
    ("num_threads=0", ["num_threads must be a positive whole number, not 0"]),
    ("train_splits=val", ["train_splits must be train or train,val, not 'val'"]),
])
def test_bad_settings_of_train_are_one_line_before_anything_is_written(tiny_cache, tmp_path, setting, needles):
    out = tmp_path / "run"
    line = assert_one_line(invoke("train", "--cache", tiny_cache, "--out", out, *FAST, "--set", setting), *needles)
    assert "v,a,l" not in line and "dictionary update sequence" not in line
    assert not out.exists()


def test_cuda_where_there_is_none_is_one_line_saying_so(tiny_cache, tmp_path, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    out = tmp_path / "run"
    assert_one_line(invoke("train", "--cache", tiny_cache, "--out", out, *FAST, "--set", "device=cuda"),
                    "device cuda: CUDA is not available here")
    assert not out.exists()


@pytest.mark.parametrize("name", fields_with(ModelConfig, SIZE))
@pytest.mark.parametrize("value", [0, -1, 2.5, True])
def test_model_config_refuses_a_size_that_is_not_a_positive_whole_number(name, value):
    with pytest.raises(ValueError, match=f"^{name} must be a positive whole number"):
        ModelConfig(pedestrian_dim=4, context_dim=3, object_dim=9, **{name: value})


def test_grad_clip_zero_means_no_clipping_and_is_accepted_but_a_negative_one_is_not():
    base = dict(cache=Path("c.h5"), out=Path("r"))
    assert CrossingTrainConfig(**base, grad_clip=0.0).resolved().grad_clip == 0.0
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="grad_clip must be a number >= 0"):
            CrossingTrainConfig(**base, grad_clip=bad).resolved()
    with pytest.raises(ValueError, match="num_threads must be a positive whole number, not 0"):
        CrossingTrainConfig(**base, num_threads=0).resolved()


def test_train_splits_as_text_are_split_at_commas_not_into_characters():
    base = dict(cache=Path("c.h5"), out=Path("r"))
    assert CrossingTrainConfig(**base, train_splits="train,val").resolved().train_splits == ("train", "val")
    with pytest.raises(ValueError, match="not 'val'$"):
        CrossingTrainConfig(**base, train_splits="val").resolved()


def test_comma_separated_tuples_and_a_lone_seed_are_taken(tiny_cache, tmp_path, captured):
    done = invoke("train", "--cache", tiny_cache, "--out", tmp_path / "run", "--set", "train_splits=train,val",
                  "--set", "seed=3", "--set", "videos=video_0012,video_0157")
    assert done.exit_code == 0, done.output
    config = captured[-1]
    assert config.train_splits == ("train", "val") and config.seed == 3
    assert config.videos == ("video_0012", "video_0157")
    again = invoke("train", "--cache", tiny_cache, "--out", tmp_path / "run", "--set", "train_splits=train")
    assert again.exit_code == 0 and captured[-1].train_splits == ("train",) and captured[-1].seed == 0


def test_a_setting_given_twice_names_both_places(tiny_cache, tmp_path, captured):
    assert_one_line(invoke("train", "--cache", tiny_cache, "--out", tmp_path / "run", "--seed", "2", "--set", "seed=3"),
                    "seed is given twice, by --seed and by --set")
    assert_one_line(invoke("train", "--cache", tiny_cache, "--out", tmp_path / "run", "--horizon", "20",
                           "--set", "horizon_frames=20"), "horizon_frames is given twice, by --horizon and by --set")
    assert_one_line(invoke("train", "--cache", tiny_cache, "--out", tmp_path / "run", "--set", "seed=3",
                           "--set", "seed=4"), "seed is given twice, by two --set items")
    assert not captured


def test_from_cv_names_the_real_flags_to_drop(tiny_cache, tmp_path, captured):
    cv_json = tmp_path / "cv.json"
    line = assert_one_line(invoke("train", "--cache", tiny_cache, "--out", tmp_path / "run", "--from-cv", cv_json,
                                  "--horizon", "60", "--obs", "12", "--set", "lr=0.1"), "drop --horizon, --obs, --set")
    assert "--horizon-frames" not in line and "--obs-frames" not in line
    assert not captured and not (tmp_path / "run").exists()


def test_a_horizon_given_with_the_benchmark_protocol_is_refused_not_ignored(tiny_cache, tmp_path, captured):
    for command in (["train", "--out", tmp_path / "run"], ["cv", "--json", tmp_path / "cv.json"]):
        assert_one_line(invoke(*command, "--cache", tiny_cache, "--protocol", "benchmark", "--horizon", "60"),
                        "--horizon does not apply to --protocol benchmark")
    assert not captured and not (tmp_path / "cv.folds").exists()
    done = invoke("train", "--cache", tiny_cache, "--out", tmp_path / "run", "--protocol", "benchmark")
    assert done.exit_code == 0, done.output
    assert captured[-1].resolved().horizon_frames == 1


def test_a_cv_with_a_bad_setting_writes_nothing(split_cache, tmp_path):
    cv_json = tmp_path / "cv.json"
    assert_one_line(invoke("cv", "--cache", split_cache, "--json", cv_json, "--folds", "2", "--no-progress", *FAST,
                           "--set", "hidden_size=-1"), "hidden_size must be a positive whole number, not -1")
    assert not cv_json.exists() and not cv_json.with_suffix(".folds").exists()


def boosted_cv(cache: Path, folder: Path, obs_frames: int) -> CVConfig:
    """A quick cv (a classical model, two folds) in `folder`."""
    settings = train_config(cache=cache, out=folder, model="constant_velocity", obs_frames=obs_frames,
                            horizon_frames=6, num_threads=1, progress=False)
    return CVConfig(train=settings, json_out=folder / "cv.json", out=folder / "folds", folds=2, bootstrap=50,
                    progress=False)


def test_a_cv_folder_with_no_finished_fold_is_replaced_by_a_rerun_with_other_options(split_cache, tmp_path):
    folds = tmp_path / "folds"
    (folds / "r0_f0" / "run").mkdir(parents=True)
    (folds / "r0_f0" / "run" / "last.pt").write_bytes(b"of the crashed cv")  # its first fold, unfinished
    (folds / CV_CONFIG_FILE).write_text(json.dumps({"format": 1, "train": {"hidden_size": -1}, "folds": 2}))
    (folds / "notes.txt").write_text("not the cv's")
    result = run_cv(boosted_cv(split_cache, tmp_path, obs_frames=10))
    assert result["folds"] == 2 and (tmp_path / "cv.json").is_file()
    assert (folds / "r0_f0" / OOF_FILE).is_file() and not (folds / "r0_f0" / "run" / "last.pt").exists()
    assert json.loads((folds / CV_CONFIG_FILE).read_text())["train"]["obs_frames"] == 10
    assert (folds / "notes.txt").read_text() == "not the cv's"
    with pytest.raises(InputError, match="other options"):  # now it holds finished folds: kept
        run_cv(boosted_cv(split_cache, tmp_path, obs_frames=12))
    assert (folds / "r0_f0" / OOF_FILE).is_file()
