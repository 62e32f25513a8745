"""Stage two's commands as a hostile caller drives them: no command writes over its own inputs or a run's
own files (eval, ensemble, compare, train, cv); `--from-cv` and `compare` check the whole JSON they read
before any work; a cv resumed over a damaged fold file redoes that fold; `--init` of a pickle or a foreign
file is one line. Every refusal is one line and exit code 2, and every file is left as it was."""

from __future__ import annotations

import json
import shutil
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner, Result
from support.online_runs import train_run

from stipgraph.cli import main
from stipgraph.graphmodel.experiments.cv import OOF_FILE, POOLED_FILE, run_cv
from stipgraph.graphmodel.settings.config import CVConfig
from stipgraph.graphmodel.settings.options import train_config

torch.set_num_threads(1)


def invoke(*args: object) -> Result:
    return CliRunner().invoke(main, [str(a) for a in args])


def one_line(result: Result, *needles: str) -> str:
    assert result.exit_code == 2, (result.output, result.exception)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in result.output, result.output
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def runs(tiny_cache, tmp_path_factory):
    """Two one-epoch graph runs (the second a copy of the first in another folder)."""
    first = train_run(tiny_cache, tmp_path_factory.mktemp("hostile_runs") / "a")
    second = first.parent / "b"
    shutil.copytree(first, second)
    return first, second


@pytest.mark.parametrize("target", ["config.json", "model.pt", "calibration.json", "last.pt"])
def test_eval_never_writes_over_the_runs_own_files(runs, tiny_cache, target):
    run, _ = runs
    before = snapshot(run)
    one_line(invoke("eval", "--cache", tiny_cache, "--checkpoint", run, "--json", run / target), "is a file of a run")
    one_line(invoke("eval", "--cache", tiny_cache, "--checkpoint", run, "--reliability", run / target),
             "is a file of a run")
    assert snapshot(run) == before


def test_eval_refuses_its_cache_and_one_file_for_two_outputs(runs, tiny_cache, tmp_path):
    run, _ = runs
    one_line(invoke("eval", "--cache", tiny_cache, "--checkpoint", run, "--json", tiny_cache), "is an input")
    one_line(invoke("eval", "--cache", tiny_cache, "--checkpoint", run, "--json", tiny_cache.with_suffix(".parquet")),
             "is an input")
    same = tmp_path / "x.json"
    one_line(invoke("eval", "--cache", tiny_cache, "--checkpoint", run, "--json", same, "--reliability", same),
             "name one file")


def test_ensemble_never_writes_over_a_members_files(runs, tiny_cache):
    first, second = runs
    before = snapshot(second)
    one_line(invoke("ensemble", "--cache", tiny_cache, "--checkpoint", first, "--checkpoint", second,
                    "--json", second / "config.json"), "is a file of a run")
    assert snapshot(second) == before


def test_compare_never_writes_over_its_inputs(tmp_path):
    first, second = tmp_path / "a.json", tmp_path / "b.json"
    for path in (first, second):
        path.write_text('{"value": {}}')
    one_line(invoke("compare", first, second, "--json", first), "is an input of this command")
    one_line(invoke("compare", first, second, "--json", tmp_path / "." / "b.json"), "is an input of this command")
    assert first.read_text() == second.read_text() == '{"value": {}}'


def test_train_never_writes_into_the_run_it_initialises_from(runs, tiny_cache):
    run, _ = runs
    before = snapshot(run)
    one_line(invoke("train", "--cache", tiny_cache, "--out", run, "--init", run), "is the run this command reads")
    one_line(invoke("train", "--cache", tiny_cache, "--out", run, "--init", run / "model.pt"),
             "is the run this command reads")
    assert snapshot(run) == before


def cv_json(tmp_path: Path, **changes) -> Path:
    result = {"train": {"model": "graph"}, "model": "graph", "calibration": {"temperature": 1.3}, "cache": {}}
    result.update(changes)
    path = tmp_path / "cv.json"
    path.write_text(json.dumps(result))
    return path


@pytest.mark.parametrize("changes, needle", [
    ({"calibration": {"temperature": -1}}, "positive finite temperature (it is -1)"),
    ({"calibration": {"temperature": 0}}, "positive finite temperature"),
    ({"calibration": {"temperature": "1.2"}}, "positive finite temperature"),
    ({"calibration": {"temperature": True}}, "positive finite temperature"),
    ({"calibration": "oops"}, "its calibration is str"),
    ({"calibration": None}, "its calibration is NoneType"),
    ({"model": 5}, "its model 5 is none of"),
    ({"model": "no_such_model"}, "its model 'no_such_model' is none of"),
    ({"train": []}, "its train is list"),
    ({"cache": "x"}, "its cache is str"),
])
def test_from_cv_checks_the_whole_json_before_any_work(tiny_cache, tmp_path, changes, needle):
    path = cv_json(tmp_path, **changes)
    one_line(invoke("train", "--cache", tiny_cache, "--out", tmp_path / "run", "--from-cv", path), needle, "cv.json")
    assert not (tmp_path / "run").exists()


def pooled_beside(json_path: Path, windows: int = 4, **changes) -> None:
    arrays = {"window_video": np.array(["v1", "v1", "v2", "v2"][:windows]), "window_track": np.array(["t"] * windows),
              "window_start": np.arange(windows, dtype=np.int64), "labels": np.array([0, 1, 0, 1][:windows]),
              "prob": np.full((1, windows), 0.5), "videos": np.array(["v1", "v1", "v2", "v2"][:windows]),
              "onset": np.zeros(windows, bool)}
    arrays.update(changes)
    folder = json_path.with_suffix(".folds")
    folder.mkdir(exist_ok=True)
    np.savez(folder / POOLED_FILE, **arrays)


@pytest.mark.parametrize("result, needle", [
    ({"value": [1, 2], "windows": 4}, "its value is list"),
    ({"value": {"auc": "high"}, "windows": 4}, "its value.auc is 'high'"),
    ({"value": {"auc": float("nan")}, "windows": 4}, "its value.auc is nan"),
    ({"value": {"onset": 3}, "windows": 4}, "its value.onset is int"),
    ({"value": {"onset": {"auc": [0.5]}}, "windows": 4}, "its value.onset.auc is [0.5]"),
    ({"value": {}, "windows": "4"}, "its windows is '4'"),
    ({"value": {}, "windows": 4, "pooled_file": 7}, "its pooled_file is 7"),
    ([1, 2], "not a `stipgraph cv` JSON"),
])
def test_compare_refuses_a_json_of_the_wrong_types_in_one_line(tmp_path, result, needle):
    good = tmp_path / "good.json"
    good.write_text(json.dumps({"value": {"auc": 0.5}, "windows": 4}))
    pooled_beside(good)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(result))
    pooled_beside(bad)
    one_line(invoke("compare", good, bad, "--bootstrap", "5"), needle, "bad.json")
    one_line(invoke("compare", bad, good, "--bootstrap", "5"), needle, "bad.json")


@pytest.mark.parametrize("changes, needle", [
    ({"prob": np.full((1, 4), 1.5)}, "prob is not finite probabilities"),
    ({"prob": np.full((1, 4), np.nan)}, "prob is not finite probabilities"),
    ({"prob": np.full((1, 3), 0.5)}, "prob is not finite probabilities"),
    ({"prob": np.array(["a", "b", "c", "d"])[None]}, "prob is not finite probabilities"),
    ({"labels": np.array([0, 1, 2, 1])}, "labels are not -1, 0 or 1"),
    ({"onset": np.zeros(3, bool)}, "differ in length"),
    ({"window_start": np.array([0.5, 1, 2, 3])}, "window_start is not whole numbers"),
])
def test_compare_refuses_damaged_pooled_arrays_in_one_line(tmp_path, changes, needle):
    good = tmp_path / "good.json"
    good.write_text(json.dumps({"value": {"auc": 0.5}, "windows": 4}))
    pooled_beside(good)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"value": {"auc": 0.5}, "windows": 4}))
    pooled_beside(bad, **changes)
    one_line(invoke("compare", good, bad, "--bootstrap", "5"), needle, POOLED_FILE)
    assert invoke("compare", good, good, "--bootstrap", "5").exit_code == 0


@pytest.mark.slow
def test_init_of_a_pickle_or_a_foreign_file_is_one_line(tiny_cache, tmp_path):
    pickled = tmp_path / "pickled" / "model.pt"
    pickled.parent.mkdir()
    torch.save({"state_dict": {"w": Fraction(1, 2)}}, pickled)  # needs the unpickler's full powers to load
    foreign = tmp_path / "foreign.pt"
    foreign.write_bytes(b"not a torch file at all")
    for source, needle in ((pickled, "holds pickled Python objects"), (pickled.parent, "holds pickled Python objects"),
                           (foreign, "not a readable checkpoint")):
        one_line(invoke("train", "--cache", tiny_cache, "--out", tmp_path / "run", "--init", source, "--epochs", "1",
                        "--set", "hidden_size=8", "--set", "num_threads=1"), needle)


@pytest.mark.slow
@pytest.mark.parametrize("damage", [b"", b"PK\x03\x04 cut short", None])
def test_a_cv_resumed_over_a_damaged_fold_file_redoes_that_fold(split_cache, tmp_path, damage):
    settings = {"model": "boosted", "obs_frames": 10, "horizon_frames": 6, "stride_frames": 10, "epochs": 1,
                "num_threads": 1, "progress": False}
    config = CVConfig(train=train_config(cache=split_cache, out=tmp_path / "folds", **settings),
                      json_out=tmp_path / "cv.json", out=tmp_path / "folds", folds=2, bootstrap=20, progress=False)
    first = run_cv(config)
    fold = tmp_path / "folds" / "r0_f1" / OOF_FILE
    if damage is None:  # an archive whose arrays disagree in length
        with np.load(fold) as data:
            arrays = dict(data)
        arrays["window_start"] = arrays["window_start"][:-1]
        np.savez(fold, **arrays)
    else:
        fold.write_bytes(damage)
    again = run_cv(config)
    drop = ("seconds", "pooled_file")
    assert {k: v for k, v in again.items() if k not in drop} == {k: v for k, v in first.items() if k not in drop}
    with np.load(fold) as data:
        assert len(data["window_start"]) == first["per_fold"][1]["windows"]
