"""Temperature scaling: synthetic over/under-confident and calibrated logits; a trained run's
calibration.json, eval before/after ECE, the val-only temperature, reliability diagrams."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from stipgraph.errors import InputError
from stipgraph.graphmodel.scoring import calibrate
from stipgraph.graphmodel.evaluation import evaluate
from stipgraph.graphmodel.training import train
from stipgraph.graphmodel.settings.config import EvalConfig
from stipgraph.graphmodel.scoring.metrics import expected_calibration_error
from stipgraph.graphmodel.settings.options import train_config
from stipgraph.io import sha256_file

PNG = b"\x89PNG\r\n\x1a\n"


def synthetic(n: int = 20000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Calibrated logits by construction: y ~ Bernoulli(sigmoid(z))."""
    rng = np.random.default_rng(seed)
    z = rng.normal(0.0, 2.0, n)
    y = (rng.random(n) < 1.0 / (1.0 + np.exp(-z))).astype(np.int64)
    return z, y


def test_calibrated_logits_keep_a_temperature_near_one():
    z, y = synthetic()
    temperature = calibrate.fit_temperature(z, y)
    assert temperature == pytest.approx(1.0, abs=0.05)
    assert calibrate.fit_temperature(z, y) == temperature  # deterministic


def test_over_confident_logits_are_softened_and_ece_drops():
    z, y = synthetic()
    record = calibrate.calibration_record(5.0 * z, y, protocol="paper")
    assert record["temperature"] > 1 and record["temperature"] == pytest.approx(5.0, rel=0.05)
    assert record["ece_after"] < record["ece_before"] / 3
    assert record["nll_after"] < record["nll_before"]
    assert record["protocol"] == "paper" and record["samples"] == z.size and not record["at_bound"]
    after = calibrate.apply_temperature(5.0 * z, record["temperature"])
    assert expected_calibration_error(y, after) == pytest.approx(record["ece_after"])


def test_under_confident_logits_are_sharpened():
    z, y = synthetic()
    temperature = calibrate.fit_temperature(0.25 * z, y)
    assert temperature == pytest.approx(0.25, rel=0.05)


def test_degenerate_inputs():
    assert calibrate.fit_temperature([], []) == 1.0
    assert calibrate.fit_temperature([1.0, 2.0], [1, 1]) == 1.0  # one class: nothing to fit
    with pytest.raises(ValueError, match="finite"):
        calibrate.fit_temperature([np.nan, 1.0], [0, 1])
    with pytest.raises(ValueError, match="0 and 1"):
        calibrate.fit_temperature([0.0, 1.0], [0, 2])
    noise = calibrate.calibration_record([-5.0, 5.0, -5.0, 5.0], [1, 0, 1, 0])
    assert noise["at_bound"] and noise["temperature"] == pytest.approx(calibrate.TEMPERATURE_BOUNDS[1], rel=1e-3)


def test_probability_helpers_and_reliability_bins():
    p = np.array([0.0, 0.05, 0.5, 0.73, 1.0])
    assert np.allclose(calibrate.apply_temperature(calibrate.logits_from_probabilities(p), 1.0), p, atol=1e-6)
    assert np.all(np.isfinite(calibrate.apply_temperature(np.array([-1e4, 1e4]), 0.05)))
    z, y = synthetic(2000)
    bins = calibrate.reliability_bins(y, calibrate.apply_temperature(z, 1.0))
    assert sum(bins["count"]) == 2000 and len(bins["count"]) == len(bins["mean_predicted"]) <= 10
    assert all(abs(a - b) < 0.1 for a, b in zip(bins["mean_predicted"], bins["fraction_positive"]))
    assert calibrate.reliability_bins([], []) == {"mean_predicted": [], "fraction_positive": [], "count": []}


@pytest.fixture(scope="module")
def run_dir(tiny_cache, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    train.run(train_config(cache=tiny_cache, out=out, obs_frames=10, horizon_frames=6, epochs=2, batch_size=32,
                          hidden_size=16, edge_dim=8, num_threads=1, progress=False))
    return out


def test_training_writes_a_val_calibration_tied_to_model_pt(run_dir):
    record = json.loads((run_dir / "calibration.json").read_text())
    assert record["fitted_on"] == "val" and record["temperature"] > 0
    assert record["fingerprint"] == sha256_file(run_dir / "model.pt")
    assert (record["protocol"], record["horizon"]) == ("paper", 6)


def test_eval_reports_ece_before_and_after_and_draws_the_diagram(run_dir, tiny_cache, tmp_path):
    record = json.loads((run_dir / "calibration.json").read_text())
    cfg = EvalConfig(cache=tiny_cache, checkpoint=run_dir, json_out=tmp_path / "val.json")
    cfg.reliability_out = tmp_path / "figures" / "reliability.png"  # EvalConfig may not declare it yet
    result = evaluate.run(cfg)
    assert result["temperature"] == record["temperature"]
    assert result["ece"] == pytest.approx(record["ece_before"])
    assert result["ece_calibrated"] == pytest.approx(record["ece_after"])
    assert result["calibration"]["fitted_on"] == "val" and "ece_calibrated" in result["onset"]
    assert sum(result["reliability"]["before"]["count"]) == result["samples"] * result["horizon"]
    assert cfg.reliability_out.read_bytes().startswith(PNG)
    assert json.loads((tmp_path / "val.json").read_text()) == result


@pytest.mark.slow
def test_other_splits_use_the_val_temperature_refitted_only_on_val(run_dir, tiny_cache, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    expected = json.loads((copy / "calibration.json").read_text())["temperature"]
    (copy / "calibration.json").unlink()
    result = evaluate.run(EvalConfig(cache=tiny_cache, checkpoint=copy, split="train", horizon_frames=3))
    assert result["temperature"] == pytest.approx(expected, rel=1e-9)
    refitted = json.loads((copy / "calibration.json").read_text())
    assert (refitted["fitted_on"], refitted["horizon"]) == ("val", 6)
    stale = dict(refitted, fingerprint="0" * 64, temperature=123.0)
    (copy / "calibration.json").write_text(json.dumps(stale))
    again = evaluate.run(EvalConfig(cache=tiny_cache, checkpoint=copy, split="train", horizon_frames=3))
    assert again["temperature"] == pytest.approx(expected, rel=1e-9)
    (copy / "calibration.json").write_text("{broken")
    with pytest.raises(InputError, match="calibration.json"):
        evaluate.run(EvalConfig(cache=tiny_cache, checkpoint=copy))


def test_benchmark_eval_of_a_paper_run_is_calibrated_with_the_paper_val_temperature(run_dir, tiny_cache):
    expected = json.loads((run_dir / "calibration.json").read_text())["temperature"]
    result = evaluate.run(EvalConfig(cache=tiny_cache, checkpoint=run_dir, protocol="benchmark", subset="all"))
    assert result["temperature"] == expected and result["ece_calibrated"] is not None
    assert sum(result["reliability"]["after"]["count"]) == result["samples"]
