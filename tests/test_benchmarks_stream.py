"""benchmarks/stream.py runs and prints the JSON object its docs describe (a few steps of a small model)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "stream.py"


def test_stream_benchmark_prints_latencies_and_settings():
    args = [sys.executable, str(SCRIPT), "--pedestrians", "1", "3", "--hidden", "16", "--obs", "5", "--horizon", "4",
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
