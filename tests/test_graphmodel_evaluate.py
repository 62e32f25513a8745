"""Evaluation of a tiny trained run: its metric keys, horizons, JSON output, refusals."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from stipgraph.errors import InputError
from stipgraph.graphmodel.evaluation import evaluate
from stipgraph.graphmodel.training import train
from stipgraph.graphmodel.settings.config import EvalConfig
from stipgraph.graphmodel.settings.options import train_config

DESIGN_KEYS = {"protocol", "split", "horizon", "samples", "accuracy_mean", "accuracy_last", "auc", "auc_benchmark",
               "f1", "precision", "recall", "ece", "onset"}
ONSET_KEYS = DESIGN_KEYS - {"protocol", "split", "horizon", "onset"}


@pytest.fixture(scope="module")
def run_dir(tiny_cache, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    train.run(train_config(cache=tiny_cache, out=out, obs_frames=10, horizon_frames=6, epochs=1, batch_size=32,
                          hidden_size=16, edge_dim=8, num_threads=1, progress=False))
    return out


def test_val_metrics_have_design_keys_and_json(run_dir, tiny_cache, tmp_path):
    json_out = tmp_path / "deep" / "val.json"
    result = evaluate.run(EvalConfig(cache=tiny_cache, checkpoint=run_dir, json_out=json_out))
    assert DESIGN_KEYS <= set(result)
    assert ONSET_KEYS <= set(result["onset"])
    assert (result["protocol"], result["split"], result["horizon"]) == ("paper", "val", 6)
    assert result["samples"] > 0
    assert len(result["accuracy_per_frame"]) == 6
    assert result["accuracy_last"] == result["accuracy_per_frame"][-1]
    assert json.loads(json_out.read_text()) == result
    again = evaluate.run(EvalConfig(cache=tiny_cache, checkpoint=run_dir / "model.pt"))
    assert again == {**result}


def test_shorter_horizon_and_benchmark(run_dir, tiny_cache):
    result = evaluate.run(EvalConfig(cache=tiny_cache, checkpoint=run_dir, horizon_frames=3))
    assert result["horizon"] == 3 and len(result["accuracy_per_frame"]) == 3
    bench = evaluate.run(EvalConfig(cache=tiny_cache, checkpoint=run_dir, protocol="benchmark", subset="all"))
    assert bench["protocol"] == "benchmark" and bench["accuracy_mean"] == bench["accuracy_last"]
    assert DESIGN_KEYS - {"onset"} <= set(bench)


def test_refuses_a_longer_horizon(run_dir, tiny_cache):
    with pytest.raises(InputError, match="horizon 7 frames"):
        evaluate.run(EvalConfig(cache=tiny_cache, checkpoint=run_dir, horizon_frames=7))


def test_refuses_unknown_or_empty_split(run_dir, tiny_cache):
    with pytest.raises(InputError, match="unknown split"):
        evaluate.run(EvalConfig(cache=tiny_cache, checkpoint=run_dir, split="dev"))
    with pytest.raises(InputError, match=r"has no videos in split 'test' \(it has train, val.*\); give --split val"):
        evaluate.run(EvalConfig(cache=tiny_cache, checkpoint=run_dir, split="test"))


def _retarget(run_dir, tmp_path, key, value, files=("config.json", "model.pt")):
    """A copy of the run whose recorded training cache differs in `key`."""
    copy = tmp_path / "copy"
    shutil.copytree(run_dir, copy)
    if "config.json" in files:
        config = json.loads((copy / "config.json").read_text())
        config["cache"][key] = value
        (copy / "config.json").write_text(json.dumps(config))
    if "model.pt" in files:
        state = torch.load(copy / "model.pt", weights_only=True)
        state["config"]["cache"][key] = value
        torch.save(state, copy / "model.pt")
    return copy


@pytest.mark.parametrize("key, value", [("config_hash", "0123456789abcdef"), ("dataset", "pie"),
                                        ("pedestrian_dim", 3), ("object_dim", 99)])
def test_refuses_a_mismatched_cache(run_dir, tiny_cache, tmp_path, key, value):
    copy = _retarget(run_dir, tmp_path, key, value)
    with pytest.raises(InputError, match=f"cache {key}") as error:
        evaluate.run(EvalConfig(cache=tiny_cache, checkpoint=copy))
    assert f"the run {copy} was trained on" in str(error.value)  # which run, as an ensemble of several needs


def test_refuses_disagreeing_run_files(run_dir, tiny_cache, tmp_path):
    copy = _retarget(run_dir, tmp_path, "config_hash", "0123456789abcdef", files=("config.json",))
    with pytest.raises(InputError, match="disagree"):
        evaluate.run(EvalConfig(cache=tiny_cache, checkpoint=copy))


def test_refuses_a_missing_or_broken_run(tiny_cache, tmp_path, run_dir):
    with pytest.raises(InputError, match="config.json"):
        evaluate.run(EvalConfig(cache=tiny_cache, checkpoint=tmp_path))
    with pytest.raises(InputError, match="nowhere: no such run folder"):
        evaluate.run(EvalConfig(cache=tiny_cache, checkpoint=tmp_path / "nowhere"))
    copy = tmp_path / "broken"
    shutil.copytree(run_dir, copy)
    (copy / "model.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="model.pt"):
        evaluate.run(EvalConfig(cache=tiny_cache, checkpoint=copy))


def _edit_model_config(run_dir, tmp_path, edit):
    """A copy of the run whose model config (in config.json and model.pt alike) went through `edit`."""
    copy = tmp_path / "edited"
    shutil.copytree(run_dir, copy)
    config = json.loads((copy / "config.json").read_text())
    edit(config["model"])
    (copy / "config.json").write_text(json.dumps(config))
    state = torch.load(copy / "model.pt", weights_only=True)
    state["config"] = config
    torch.save(state, copy / "model.pt")
    return copy


def test_refuses_a_model_config_with_unknown_fields(run_dir, tiny_cache, tmp_path):
    copy = _edit_model_config(run_dir, tmp_path, lambda model: model.update(pedestrian_lstm=True))
    with pytest.raises(InputError, match="does not know: pedestrian_lstm") as error:
        evaluate.run(EvalConfig(cache=tiny_cache, checkpoint=copy))
    assert "config.json" in str(error.value) and "\n" not in str(error.value)  # read from config.json first


def test_refuses_a_model_config_lacking_required_fields(run_dir, tiny_cache, tmp_path):
    copy = _edit_model_config(run_dir, tmp_path, lambda model: model.pop("pedestrian_dim"))
    with pytest.raises(InputError, match="lacks required fields: pedestrian_dim"):
        evaluate.run(EvalConfig(cache=tiny_cache, checkpoint=copy))


def test_refuses_weights_that_do_not_fit_the_model_config(run_dir, tiny_cache, tmp_path):
    copy = _edit_model_config(run_dir, tmp_path, lambda model: model.update(hidden_size=24))
    with pytest.raises(InputError, match="weights do not fit") as error:
        evaluate.run(EvalConfig(cache=tiny_cache, checkpoint=copy))
    assert "model.pt" in str(error.value) and "\n" not in str(error.value)


def test_classical_runs_are_trained_and_evaluated_through_the_same_entry_points(tiny_cache, tmp_path):
    summary = train.run(train_config(cache=tiny_cache, out=tmp_path, model="constant_velocity", obs_frames=10,
                                    horizon_frames=6, num_threads=1, progress=False))
    assert summary["val"]["samples"] > 0 and not (tmp_path / "last.pt").exists()
    result = evaluate.run(EvalConfig(cache=tiny_cache, checkpoint=tmp_path, horizon_frames=3))
    assert result["horizon"] == 3 and result["epoch"] is None
    assert result["temperature"] > 0 and result["calibration"]["fitted_on"] == "val"
    assert (tmp_path / "calibration.json").is_file()


@pytest.mark.slow
def test_report_figures_from_eval_json_and_metrics_csv(run_dir, tiny_cache, tmp_path):
    from stipgraph.graphmodel.evaluation import report

    paper = tmp_path / "val.json"
    bench = tmp_path / "bench.json"
    evaluate.run(EvalConfig(cache=tiny_cache, checkpoint=run_dir, json_out=paper))
    evaluate.run(EvalConfig(cache=tiny_cache, checkpoint=run_dir, protocol="benchmark", subset="all", json_out=bench))
    written = report.write_report(tmp_path / "figures", run_dir=run_dir, results=[paper, bench])
    assert [p.name for p in written] == ["training_curves.png", "horizon_curves.png", "val.reliability.png",
                                         "bench.reliability.png"]
    assert all(p.read_bytes().startswith(b"\x89PNG") for p in written)
    with pytest.raises(InputError, match="no per-frame curves"):
        report.horizon_curves([report.load_result(bench)], tmp_path / "x.png")
    with pytest.raises(InputError, match="missing.csv: cannot read"):
        report.training_curves(tmp_path / "missing.csv", tmp_path / "y.png")
