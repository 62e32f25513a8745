"""benchmarks/stream.py runs and prints the JSON object its docs describe (a few steps of a small model)."""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from stipgraph.export import write_onnx
from stipgraph.graphmodel.models.online import OnlineGraphStep

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "stream.py"


@pytest.mark.slow
def test_stream_benchmark_prints_latencies_and_settings():
    args = [sys.executable, str(SCRIPT), "--pedestrians", "1", "3", "--recipe", "paper", "--hidden", "16", "--obs", "5",
            "--horizon", "4",
            "--steps", "3", "--warmup", "1", "--rounds", "1", "--stride", "2"]
    done = subprocess.run(args, capture_output=True, text=True, timeout=300, check=False,
                          env={**os.environ, "OMP_WAIT_POLICY": "PASSIVE"})
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert set(result["latency_ms"]) == {"1", "3"}
    assert all(set(value) == {"p50", "p99"} and value["p50"] > 0 for value in result["latency_ms"].values())
    assert set(result["variants"]) == {"eager", "torchscript", "onnxruntime", "window"}
    assert result["reported_variant"] == "onnxruntime" and result["machine"]["onnxruntime"]
    assert result["settings"]["hidden_size"] == 16 and result["settings"]["chains_per_pedestrian"] == 3
    assert result["settings"]["threads"] == 1 and len(result["machine"]["loadavg_before"]) == 3


def _stream_module(monkeypatch):
    monkeypatch.syspath_prepend(str(SCRIPT.parent))  # the script's own imports (machine.py) beside it
    spec = importlib.util.spec_from_file_location("stream_benchmark", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_stream_benchmark_times_an_exported_step_beside_its_own_and_refuses_another_network(tmp_path, monkeypatch):
    common = ["--recipe", "paper", "--hidden", "16", "--obs", "5", "--horizon", "4"]
    stream = _stream_module(monkeypatch)
    options = argparse.Namespace(checkpoint=None, recipe="paper", hidden=16, edge=None, box_motion=False, horizon=4)
    step = OnlineGraphStep(stream.build(options), 5)
    write_onnx(step, tuple(step.example_inputs(2, 3).values()), tmp_path / "earlier.onnx")
    args = [sys.executable, str(SCRIPT), "--pedestrians", "2", *common, "--steps", "3", "--warmup", "1",
            "--rounds", "1", "--variants", "eager", "--onnx", str(tmp_path / "earlier.onnx")]
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE"}
    done = subprocess.run(args, capture_output=True, text=True, timeout=300, check=False, env=env)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert set(result["variants"]) == {"eager", "onnx:earlier.onnx"}
    assert result["variants"]["onnx:earlier.onnx"]["2"]["steps"] == 3
    other = args[:]
    other[other.index("--obs") + 1] = "7"  # seven chains a pedestrian: the file's state no longer fits
    done = subprocess.run(other, capture_output=True, text=True, timeout=300, check=False, env=env)
    assert done.returncode == 2 and "earlier.onnx" in done.stderr and "Traceback" not in done.stderr
