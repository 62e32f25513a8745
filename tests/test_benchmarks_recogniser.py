"""benchmarks/recogniser.py: out-of-fold recognition AUC of learners on a real (small) cache, as JSON."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "recogniser.py"


def test_recogniser_diagnostic_scores_every_learner_on_every_feature_set(tiny_cache):
    args = [sys.executable, str(SCRIPT), "--cache", str(tiny_cache), "--folds", "2", "--obs", "10", "--horizon", "6",
            "--learners", "logistic", "mlp_alpha_1"]
    done = subprocess.run(args, capture_output=True, text=True, timeout=300, check=False,
                          env={**os.environ, "OMP_WAIT_POLICY": "PASSIVE"})
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert set(result["auc"]) == {"motion", "motion+ego", "motion+ego+context"}
    assert all(set(scores) == {"logistic", "mlp_alpha_1"} for scores in result["auc"].values())
    assert all(0.0 <= score <= 1.0 for scores in result["auc"].values() for score in scores.values())
    assert 0 < result["crossing_now"] < result["known"] <= result["windows"]
