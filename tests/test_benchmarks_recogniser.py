"""benchmarks/recogniser.py: out-of-fold recognition AUC of learners on a real (small) cache, as JSON."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "recogniser.py"


@pytest.mark.slow
def test_recogniser_diagnostic_scores_every_learner_on_every_feature_set(tiny_cache, tmp_path):
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE"}
    window = ["--folds", "2", "--obs", "10", "--horizon", "6"]
    subprocess.run([sys.executable, "-m", "stipgraph", "cv", "--cache", str(tiny_cache), "--model", "boosted",
                    "--protocol", "paper", *window, "--json", str(tmp_path / "boosted.json"), "--no-progress"],
                   capture_output=True, text=True, timeout=300, check=True, env=env)
    (tmp_path / "again.json").write_text((tmp_path / "boosted.json").read_text())  # the same predictions twice
    args = [sys.executable, str(SCRIPT), "--cache", str(tiny_cache), *window, "--learners", "logistic", "mlp_alpha_1",
            "--bootstrap", "200", "--cv", str(tmp_path / "boosted.json"), "--cv", str(tmp_path / "again.json")]
    done = subprocess.run(args, capture_output=True, text=True, timeout=300, check=False, env=env)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    again = result["cv_first_future_frame"][str(tmp_path / "again.json")]
    assert again["minus_first_cv"] == {"mean": 0.0, "ci95": [0.0, 0.0]}  # paired on the same draws
    assert again["auc"] == result["cv_first_future_frame"][str(tmp_path / "boosted.json")]["auc"]
    assert set(result["auc"]) == {"motion", "motion+ego", "motion+ego+context"}
    assert all(set(scores) == {"logistic", "mlp_alpha_1"} for scores in result["auc"].values())
    for scores in result["auc"].values():
        for score in scores.values():
            low, high = score["ci95"]
            assert 0.0 <= low <= score["auc"] <= high <= 1.0
            assert set(score["minus_first_cv"]) == {"mean", "ci95"}
    assert 0 < result["crossing_now"] < result["known"] <= result["windows"]
