"""Distributed training: torchrun with 2 CPU processes (gloo) trains what one process trains, writes the same
run folder from rank 0, resumes bit-for-bit after SIGKILL; the helpers' sharding, weighting, broadcasting and
seeding; classical models fit on rank 0 alone; one process is left exactly as it was."""

from __future__ import annotations

import csv
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from support.ddp_worker import Values, run_rank

from stipgraph.cli import main
from stipgraph.errors import InputError
from stipgraph.graphmodel.training import distributed, train
from stipgraph.graphmodel.settings.options import train_config

pytestmark = pytest.mark.skipif(not torch.distributed.is_available() or not torch.distributed.is_gloo_available(),
                                reason="needs torch.distributed with gloo")

BATCH = 25
"""126 train windows in the tiny cache: shares of 13 and 12, and a last batch of one window (rank 1's share
empty, so it runs a stand-in at weight 0)."""
OPTIONS = {"obs_frames": ("--obs", 10), "horizon_frames": ("--horizon", 6), "stride_frames": ("--stride", 10),
           "epochs": ("--epochs", 3), "batch_size": ("--batch-size", BATCH), "lr_schedule": ("--lr-schedule", "plateau"),
           "hidden_size": ("--set", "hidden_size=16"), "edge_dim": ("--set", "edge_dim=8"),
           "num_threads": ("--set", "num_threads=1"), "dropout": ("--set", "dropout=0")}
"""One run's settings as the command line gives them; dropout off, as each rank draws its own masks."""
VALUES = {"obs_frames": 10, "horizon_frames": 6, "stride_frames": 10, "epochs": 3, "batch_size": BATCH,
          "lr_schedule": "plateau", "hidden_size": 16, "edge_dim": 8, "num_threads": 1, "dropout": 0.0}


def torchrun(cache: Path, out: Path, *extra: str, env: dict[str, str] | None = None,
             wait: bool = True) -> subprocess.CompletedProcess | subprocess.Popen:
    """`torchrun --standalone --nproc-per-node 2 -m stipgraph train ...` with OPTIONS (the same interpreter)."""
    flags = [str(part) for flag, value in OPTIONS.values() for part in (flag, value)]
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
               "-m", "stipgraph", "train", "--recipe", "paper", "--cache", str(cache), "--out", str(out), *flags,
               *extra]
    environ = dict(os.environ, OMP_NUM_THREADS="1", **(env or {}))
    if not wait:
        return subprocess.Popen(command, env=environ, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    done = subprocess.run(command, env=environ, capture_output=True, text=True, timeout=600, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    return done


def metric_rows(out: Path) -> list[dict[str, str]]:
    with open(out / "metrics.csv", newline="") as handle:
        return [{k: v for k, v in row.items() if k != "seconds"} for row in csv.DictReader(handle)]


def run_config(out: Path) -> dict:
    config = json.loads((out / "config.json").read_text())
    for runtime in ("out", "progress"):
        config["train"].pop(runtime)
    return config


def files(out: Path) -> set[str]:
    return {str(p.relative_to(out)) for p in out.iterdir() if p.name != "tensorboard"} | (
        {"tensorboard"} if (out / "tensorboard").is_dir() else set())


@pytest.fixture(scope="module")
def runs(tiny_cache, tmp_path_factory) -> dict[str, object]:
    """The same training in one process (train.run) and in two (torchrun, the command line)."""
    folder = tmp_path_factory.mktemp("ddp")
    single = train.run(train_config(cache=tiny_cache, out=folder / "single", progress=False, **VALUES))
    done = torchrun(tiny_cache, folder / "two")
    return {"single": folder / "single", "two": folder / "two", "summary": single, "stdout": done.stdout,
            "folder": folder}


@pytest.mark.slow
def test_two_processes_train_what_one_process_trains(runs):
    """Close means: losses within 1e-5 (relative), val metrics within 1e-4, weights within 1e-5.

    Both runs visit the same windows in the same batches and steps, and the step's gradient is the batch mean in
    both (the 13 + 12 shares weighted 26/25 and 24/25, the one-window batch 2 and 0); only the floating-point
    order of the sums differs (two share sums, all-reduced), which after three epochs moves weights by ~1e-7.
    With dropout on, each rank draws its own masks, so the runs would agree in distribution only.
    """
    single, two = runs["single"], runs["two"]
    assert runs["summary"]["train_windows"] % BATCH == 1  # the empty-share case is exercised
    assert files(two) == files(single)
    assert not [p for p in two.rglob("*") if p.name.endswith(".tmp")]
    assert run_config(two) == run_config(single)
    rows_one, rows_two = metric_rows(single), metric_rows(two)
    assert [r["epoch"] for r in rows_two] == [r["epoch"] for r in rows_one] == ["1", "2", "3"]
    for one, other in zip(rows_one, rows_two):
        assert one["best"] == other["best"] and one["lr"] == other["lr"]
        for key in ("train_loss", "val_loss"):
            assert float(other[key]) == pytest.approx(float(one[key]), rel=1e-5), key
        for key in ("val_auc", "val_accuracy_mean", "val_accuracy_last", "val_f1", "val_ece"):
            assert float(other[key]) == pytest.approx(float(one[key]), abs=1e-4), key
    weights = [torch.load(folder / "last.pt", weights_only=True)["model"] for folder in (single, two)]
    for name, tensor in weights[0].items():
        torch.testing.assert_close(weights[1][name], tensor, atol=1e-5, rtol=0)
    kept = [torch.load(folder / "model.pt", weights_only=True)["epoch"] for folder in (single, two)]
    assert kept[0] == kept[1]
    calibrations = [json.loads((folder / "calibration.json").read_text()) for folder in (single, two)]
    assert calibrations[1]["temperature"] == pytest.approx(calibrations[0]["temperature"], rel=1e-3)
    assert "patience 5 on 2 processes (gloo)" in (two / "train.log").read_text()
    assert runs["stdout"].count("best epoch") == 1  # rank 0 alone reports


def _children(pid: int) -> list[int]:
    found = []
    for status in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = status.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            found.append(int(status.parent.name))
    return found


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="finds the workers through /proc")
def test_two_processes_killed_then_resumed_equal_an_uninterrupted_run(runs, tiny_cache):
    """SIGKILL to torchrun and both workers while they sleep after epoch 1 (last.pt written), then
    `--resume` with two processes: metrics, kept model and last state bit-for-bit those of the uninterrupted run."""
    out = runs["folder"] / "killed"
    process = torchrun(tiny_cache, out, env={train.SLOW_EPOCH_ENV: "120"}, wait=False)
    deadline = time.monotonic() + 300
    while not (out / "metrics.csv").is_file() or len(metric_rows(out)) < 1:
        assert process.poll() is None, f"training ended (rc {process.returncode}) before it could be killed"
        assert time.monotonic() < deadline, "no epoch within 300 s"
        time.sleep(0.05)
    workers = _children(process.pid)  # torchrun starts each worker in its own process group
    for pid in [*workers, process.pid]:
        os.kill(pid, signal.SIGKILL)
    process.wait()
    assert len(workers) == 2 and int(torch.load(out / "last.pt", weights_only=True)["epoch"]) == 1
    assert not (out / "calibration.json").exists()

    torchrun(tiny_cache, out, "--resume")
    reference = runs["two"]
    assert metric_rows(out) == metric_rows(reference)
    for name in ("model.pt", "last.pt"):
        got, expected = (torch.load(folder / name, weights_only=True) for folder in (out, reference))
        states = (got["state_dict"], expected["state_dict"]) if name == "model.pt" else (got["model"], expected["model"])
        assert set(states[0]) == set(states[1])
        assert all(torch.equal(states[0][key], states[1][key]) for key in states[0]), name
    assert "resume after epoch 1 on 2 processes (gloo)" in (out / "train.log").read_text()


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.mark.slow
def test_rank_zero_results_errors_and_batch_losses_reach_every_rank(tmp_path):
    """Two gloo ranks (torch.multiprocessing, torchrun's environment variables): `from_main` gives rank 0's result
    everywhere, and its error too (PeerFailed elsewhere); `combine` turns each share's mean into the batch mean."""
    torch.multiprocessing.spawn(run_rank, args=(2, _free_port(), str(tmp_path)), nprocs=2, join=True)
    found = [json.loads((tmp_path / f"rank{rank}.json").read_text()) for rank in (0, 1)]
    assert [f["context"] for f in found] == [[0, 2, "gloo", True], [1, 2, "gloo", True]]
    assert [f["from_main"] for f in found] == ["computed by rank 0"] * 2
    assert found[0]["error"] == ["InputError", "no such file"]
    assert found[1]["error"] == ["PeerFailed", "rank 0 stopped: no such file"]
    values = np.array([1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0])
    order = Values(list(values)).order(True, np.random.default_rng(0))
    wholes = [order[0:3], order[3:6], order[6:7]]
    for step, whole in enumerate(wholes):
        ranks = [f["losses"][step] for f in found]
        assert [r[0] for r in ranks] == pytest.approx([values[whole].mean()] * 2)  # the batch mean on both ranks
        assert sum(r[1] for r in ranks) / 2 == pytest.approx(values[whole].mean())  # what DDP's averaging sees
    assert found[1]["losses"][2][2] == 0.0 and found[1]["losses"][2][3] == [int(order[6])]  # stand-in at weight 0


def test_shares_partition_every_batch():
    samples = Values([float(v) for v in range(10)])
    for world in (2, 3, 4):
        shards = [distributed.Shard(rank, world) for rank in range(world)]
        streams = [[(batch["index"].tolist(), shard.weight) for batch in shard.batches(samples, 4, np.random.default_rng(3))]
                   for shard in shards]
        order = samples.order(True, np.random.default_rng(3)).tolist()
        assert {len(stream) for stream in streams} == {3}  # every rank takes part in every step
        for step, begin in enumerate(range(0, 10, 4)):
            whole = order[begin : begin + 4]
            shares = [stream[step] for stream in streams]
            real = [indices for indices, weight in shares if weight > 0]
            assert sorted(i for indices in real for i in indices) == sorted(whole)  # disjoint, together the batch
            assert sum(weight for _, weight in shares) == pytest.approx(world)
            assert all(indices == whole[:1] for indices, weight in shares if weight == 0)


def test_one_process_is_left_as_it_was():
    context = distributed.SINGLE
    model = torch.nn.Linear(2, 1)
    assert not context.active and context.is_main and context.describe() == ""
    assert context.wrap(model, lambda: pytest.fail("no probe for one process")) is model
    assert context.shard() is None and context.device("cuda") == "cuda"
    state = torch.get_rng_state()
    context.seed_epoch(0, 3)
    assert torch.equal(torch.get_rng_state(), state)
    assert context.from_main(lambda: 7) == 7
    with pytest.raises(InputError, match="bad"):
        context.from_main(lambda: (_ for _ in ()).throw(InputError("bad")))
    with distributed.session("cpu") as opened:
        assert opened is distributed.SINGLE and not torch.distributed.is_initialized()


def test_environment_and_per_rank_seeds(monkeypatch):
    assert distributed.environment({}) == (0, 1, 0)
    assert distributed.environment({"RANK": "3", "WORLD_SIZE": "4", "LOCAL_RANK": "1"}) == (3, 4, 1)
    with pytest.raises(InputError, match="whole numbers"):
        distributed.environment({"WORLD_SIZE": "two"})
    draws = {}
    for rank in (0, 1):
        for epoch in (1, 2):
            distributed.Context(rank=rank, world_size=2, backend="gloo").seed_epoch(5, epoch)
            draws[rank, epoch] = torch.rand(3)
    distributed.Context(rank=1, world_size=2, backend="gloo").seed_epoch(5, 2)
    assert torch.equal(torch.rand(3), draws[1, 2])  # a resumed epoch draws what it drew
    assert len({tuple(v.tolist()) for v in draws.values()}) == 4
    assert distributed.Context(rank=1, world_size=2, local_rank=1).device("cuda") == "cuda:1"


def test_unused_parameters_are_found_without_a_trace():
    torch.manual_seed(0)
    model = torch.nn.ModuleDict({"used": torch.nn.Linear(3, 1), "head": torch.nn.Linear(3, 1)})
    x = torch.randn(4, 3)
    state = torch.get_rng_state()
    unused = distributed.unused_parameters(model, lambda: torch.nn.functional.dropout(model["used"](x)).sum())
    assert unused == ["head.weight", "head.bias"]
    assert torch.equal(torch.get_rng_state(), state)
    assert all(p.grad is None for p in model.parameters())


def test_classical_models_fit_on_rank_zero_alone(tiny_cache, tmp_path, monkeypatch):
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("WORLD_SIZE", "2")
    out = tmp_path / "run"
    result = CliRunner().invoke(main, ["train", "--cache", str(tiny_cache), "--out", str(out),
                                       "--model", "constant_velocity", "--obs", "10", "--horizon", "6"])
    assert result.exit_code == 0, result.output
    assert result.stderr.strip() == "rank 1: model constant_velocity is classical and is fitted on rank 0 alone"
    assert result.stdout == "" and not out.exists()
