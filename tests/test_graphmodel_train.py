"""Training on the tiny real cache: run directory contents, checkpoint loading, determinism, refusals."""

from __future__ import annotations

import csv
import fractions
import importlib.util
import json
import shutil

import pytest
import torch
from support.windows import samples_of

from stipgraph.cache.reader import open_cache
from stipgraph.errors import InputError
from stipgraph.graphmodel.settings import registry
from stipgraph.graphmodel.training import rundir, train
from stipgraph.graphmodel.settings.options import train_config
from stipgraph.graphmodel.tasks import crossing


def small_config(tiny_cache, out, **kwargs):
    base = dict(cache=tiny_cache, out=out, obs_frames=10, horizon_frames=6, stride_frames=10, epochs=2,
                batch_size=32, hidden_size=16, edge_dim=8, num_threads=1, progress=False)
    base.update(kwargs)
    return train_config(**base)


@pytest.fixture(scope="module")
def trained(tiny_cache, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    return out, train.run(small_config(tiny_cache, out))


def test_writes_run_directory(trained, tiny_cache):
    out, summary = trained
    assert {"model.pt", "config.json", "metrics.csv"} <= {p.name for p in out.iterdir()}
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]
    with open(out / "metrics.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert [int(r["epoch"]) for r in rows] == [1, 2]
    assert sum(int(r["best"]) for r in rows) >= 1
    assert all(float(r["train_loss"]) > 0 for r in rows)
    config = json.loads((out / "config.json").read_text())
    assert config["train"]["obs_frames"] == 10 and config["train"]["protocol"] == "paper"
    assert config["model"]["horizon_frames"] == 6
    with open_cache(tiny_cache) as cache:
        assert config["cache"]["config_hash"] == cache.attrs["config_hash"]
        assert config["cache"]["pedestrian_dim"] == cache.pedestrian_dim
        assert config["max_objects"] >= cache.attrs["config_json"]["max_objects"]
    assert summary["best_epoch"] in (1, 2)
    assert summary["val"]["samples"] == summary["val_windows"] > 0
    assert float(rows[0]["lr"]) == pytest.approx(1e-3) and float(rows[1]["lr"]) < float(rows[0]["lr"])  # cosine
    assert config["train"]["patience"] == 5 and config["train"]["lr_schedule"] == "cosine"
    log = (out / "train.log").read_text()
    assert "start: seed 0" in log and "done: kept epoch" in log
    tensorboard = importlib.util.find_spec("tensorboard") is not None
    assert ("tensorboard is not installed" in log) != tensorboard and (out / "tensorboard").is_dir() == tensorboard


def test_tensorboard_has_the_epochs_of_metrics_csv(trained):
    pytest.importorskip("tensorboard")  # a dev extra: installed by `make install`
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out, _ = trained
    events = EventAccumulator(str(out / "tensorboard"))
    events.Reload()
    with open(out / "metrics.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert {"val/auc", "val/loss", "train/train_loss", "train/lr"} <= set(events.Tags()["scalars"])
    scalars = events.Scalars("val/auc")
    assert [s.step for s in scalars] == [int(r["epoch"]) for r in rows]
    assert [s.value for s in scalars] == pytest.approx([float(r["val_auc"]) for r in rows], rel=1e-6)


def test_checkpoint_loads_with_weights_only(trained, tiny_cache):
    out, summary = trained
    state = torch.load(out / "model.pt", weights_only=True)
    assert set(state) == {"state_dict", "config", "epoch"}
    assert state["epoch"] == summary["best_epoch"]
    assert state["config"] == json.loads((out / "config.json").read_text())
    model = rundir.load_network(registry.get("graph"), state, out / "model.pt")
    assert "pedestrian_mean" in state["state_dict"]
    # standardisation buffers hold train-split statistics
    with open_cache(tiny_cache) as cache:
        stats = samples_of(cache, "train", obs=10, horizon=6).feature_stats()
    torch.testing.assert_close(model.pedestrian_mean, torch.as_tensor(stats["pedestrian"][0]))


def test_a_weights_file_that_is_not_weights_is_one_line_and_never_unpickled(trained, tiny_cache, tmp_path):
    out, _ = trained
    shutil.copytree(out, tmp_path / "run")
    weights = tmp_path / "run" / "model.pt"
    torch.save({"state_dict": {}, "config": {}, "epoch": fractions.Fraction(1, 2)}, weights)
    with pytest.raises(InputError, match="holds pickled Python objects.*never unpickles") as error:
        rundir.load_run(tmp_path / "run")
    assert "\n" not in str(error.value) and "weights_only" not in str(error.value)
    torch.jit.trace(torch.nn.Linear(2, 2), torch.zeros(1, 2)).save(str(weights))
    with pytest.raises(InputError, match="is a TorchScript archive"):
        rundir.load_run(tmp_path / "run")
    weights.write_bytes(b"not a torch file")
    with pytest.raises(InputError, match=r"model.pt: not a readable checkpoint \(damaged"):
        rundir.load_run(tmp_path / "run")


def test_same_seed_same_metrics(tiny_cache, tmp_path):
    first = train.run(small_config(tiny_cache, tmp_path / "a", epochs=1))
    second = train.run(small_config(tiny_cache, tmp_path / "b", epochs=1))

    def drop(rows: list[dict]) -> list[dict]:
        return [{k: v for k, v in r.items() if k != "seconds"} for r in rows]

    assert drop(first["history"]) == drop(second["history"])
    a = torch.load(tmp_path / "a" / "model.pt", weights_only=True)["state_dict"]
    b = torch.load(tmp_path / "b" / "model.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    other = train.run(small_config(tiny_cache, tmp_path / "c", epochs=1, seed=1))
    assert drop(other["history"]) != drop(first["history"])


def test_denser_training_windows_leave_the_val_windows_alone(tiny_cache, tmp_path):
    sparse = train.run(small_config(tiny_cache, tmp_path / "sparse", epochs=1))
    dense = train.run(small_config(tiny_cache, tmp_path / "dense", epochs=1, train_stride_frames=2))
    assert dense["train_windows"] >= 4 * sparse["train_windows"]  # stride 10 -> 2: about five times the windows
    assert dense["val"]["samples"] == sparse["val"]["samples"]
    with pytest.raises(InputError, match="train_stride_frames"):
        train.run(small_config(tiny_cache, tmp_path / "x", train_stride_frames=0))


def test_benchmark_protocol_trains(tiny_cache, tmp_path):
    summary = train.run(small_config(tiny_cache, tmp_path, protocol="benchmark", obs_frames=None, subset="all",
                                     epochs=1))
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["train"]["obs_frames"] == 16 and config["model"]["horizon_frames"] == 1
    assert summary["val"]["accuracy_mean"] == summary["val"]["accuracy_last"]


def test_no_train_windows_is_an_input_error(tiny_cache, tmp_path):
    with pytest.raises(InputError, match="no paper windows.*'train'"):
        train.run(small_config(tiny_cache, tmp_path, obs_frames=100000))


def test_empty_val_is_an_input_error(tiny_cache, tmp_path, monkeypatch):
    real = crossing.split_windows  # train builds its sample sets through crossing.sample_set
    monkeypatch.setattr(crossing, "split_windows",
                        lambda cache, split, *a: [] if split == "val" else real(cache, split, *a))
    with pytest.raises(InputError, match="'val'"):
        train.run(small_config(tiny_cache, tmp_path))


def test_bad_option_is_an_input_error(tiny_cache, tmp_path):
    with pytest.raises(InputError, match="protocol"):
        train.run(small_config(tiny_cache, tmp_path, protocol="nope"))
