"""benchmarks/train.py and benchmarks/eval.py at toy sizes: each prints one JSON object with the ratios and
throughputs `make bench` reports, both sides of the training benchmark on the same windows."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def run_script(name: str, *args: str) -> dict:
    done = subprocess.run([sys.executable, str(BENCHMARKS / name), *args], capture_output=True, text=True,
                          timeout=600, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout)


@pytest.mark.slow
def test_training_benchmark_compares_both_sides_on_the_same_windows(tmp_path):
    result = run_script("train.py", "--frames", "16", "--width", "96", "--height", "64", "--obs", "4",
                        "--horizon", "4", "--stride", "4", "--input-size", "32", "--repeat", "1",
                        "--keep", str(tmp_path))
    assert result["same_windows"] and result["cached"]["windows"] > 0
    cached, end_to_end = result["cached"], result["end_to_end"]
    assert result["time_ratio"] == pytest.approx(end_to_end["seconds"] / cached["seconds"], rel=0.01)
    assert result["memory_ratio"] == pytest.approx(cached["training_peak_mb"] / end_to_end["training_peak_mb"],
                                                   abs=1e-3)
    assert end_to_end["images"] == 2 * 4 * end_to_end["windows"]
    assert end_to_end["parameters"] > 100 * cached["parameters"] > 0  # two ResNet-18 against the graph model
    assert result["preparation"]["stage_one_seconds"] > 0 and (tmp_path / "visual.h5").is_file()
    assert set(result["settings"]) >= {"batch_size", "threads", "input_size", "obs", "horizon"}


@pytest.mark.slow
def test_eval_benchmark_reports_windows_per_second(tiny_cache, tmp_path):
    result = run_script("eval.py", "--cache", str(tiny_cache), "--keep", str(tmp_path), "--repeat", "1",
                        "--horizon", "6")
    graph = result["models"]["graph"]
    assert graph["windows"] > 0 and result["windows_per_s"] == graph["predict_windows_per_s"] > 0
    assert graph["eval_windows_per_s"] == result["eval_windows_per_s"] > 0
    assert graph["eval_seconds"] >= graph["predict_seconds"] > 0
