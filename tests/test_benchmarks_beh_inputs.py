"""benchmarks/beh_inputs.py: out-of-fold figures of class-balanced learners per input group on JAAD_beh windows of a
real (small) cache, as JSON, a cross-validated model's beside them."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "beh_inputs.py"


@pytest.mark.slow
def test_beh_inputs_scores_every_group_and_pairs_against_the_cv_model(tiny_cache, tmp_path):
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE"}
    subprocess.run([sys.executable, "-m", "stipgraph", "cv", "--cache", str(tiny_cache), "--model", "boosted",
                    "--protocol", "benchmark", "--subset", "beh", "--appearance", "orientation", "--folds", "2",
                    "--json", str(tmp_path / "boosted.json"), "--no-progress"],
                   capture_output=True, text=True, timeout=300, check=True, env=env)
    (tmp_path / "again.json").write_text((tmp_path / "boosted.json").read_text())  # the same predictions twice
    args = [sys.executable, str(SCRIPT), "--cache", str(tiny_cache), "--folds", "2", "--bootstrap", "200",
            "--control-draws", "3", "--cv", str(tmp_path / "boosted.json"), "--cv", str(tmp_path / "again.json")]
    done = subprocess.run(args, capture_output=True, text=True, timeout=300, check=False, env=env)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    first, again = result["cv"][str(tmp_path / "boosted.json")], result["cv"][str(tmp_path / "again.json")]
    assert again["auc_benchmark_minus_first_cv"] == {"mean": 0.0, "ci95": [0.0, 0.0]}  # paired on the same draws
    assert {name: again[name] for name in ("auc_benchmark", "f1", "accuracy")} == {
        name: first[name] for name in ("auc_benchmark", "f1", "accuracy")}
    assert "orientation, last frame" in result["inputs"] and "box motion" in result["inputs"]
    assert all(set(scores) == {"logistic", "boosted"} for scores in result["inputs"].values())
    for scores in result["inputs"].values():
        for score in scores.values():
            for name in ("auc_benchmark", "f1", "accuracy"):
                low, high = score[name]["ci95"]
                assert 0.0 <= low <= score[name]["value"] <= high <= 1.0, (name, score)
            assert set(score["auc_benchmark_minus_first_cv"]) == {"mean", "ci95"}
    for scores in result["control"].values():  # three random codes per track, each scored like a group
        low, high = scores["auc_benchmark"]["range"]
        assert len(scores["auc_benchmark"]["draws"]) == 3 and low == min(scores["auc_benchmark"]["draws"]) <= high
    assert set(result["control"]) == {"logistic", "boosted"}
    assert 0 < result["crossing"] < result["windows"]
