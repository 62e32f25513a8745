"""`stipgraph ensemble`: the mean of members' probabilities, scored like eval; mismatched members refused."""

from __future__ import annotations

import json
import shutil

import pytest
from click.testing import CliRunner
from support.windows import classical_probabilities, probabilities_of, samples_of

from stipgraph.cache.reader import open_cache
from stipgraph.cli import main
from stipgraph.graphmodel.evaluation import evaluate
from stipgraph.graphmodel.training import train
from stipgraph.graphmodel.settings.config import EvalConfig
from stipgraph.graphmodel.evaluation.ensemble import run_ensemble
from stipgraph.graphmodel.settings.options import train_config
from stipgraph.graphmodel.tasks.crossing import split_metrics

SETTINGS = dict(obs_frames=10, horizon_frames=6, stride_frames=10, num_threads=1, progress=False)


@pytest.fixture(scope="module")
def runs(tiny_cache, tmp_path_factory):
    folder = tmp_path_factory.mktemp("ensemble")
    graph = folder / "graph"
    train.run(train_config(cache=tiny_cache, out=graph, epochs=2, hidden_size=16, edge_dim=8, **SETTINGS))
    boosted = folder / "boosted"
    train.run(train_config(cache=tiny_cache, out=boosted, model="boosted", **SETTINGS))
    bench = folder / "bench"
    train.run(train_config(cache=tiny_cache, out=bench, model="boosted", protocol="benchmark",
                                        num_threads=1, progress=False))
    return graph, boosted, bench


def test_ensemble_scores_the_mean_of_its_members(tiny_cache, runs, tmp_path):
    graph, boosted, _ = runs
    result = run_ensemble(tiny_cache, [graph, boosted], split="val", json_out=tmp_path / "e.json", num_threads=1)
    assert json.loads((tmp_path / "e.json").read_text())["auc"] == result["auc"]
    with open_cache(tiny_cache) as cache:
        samples = samples_of(cache, "val", obs=10, horizon=6)
    mean = (probabilities_of(graph, samples) + classical_probabilities(boosted, samples)) / 2
    expected = split_metrics("paper", samples, mean)
    for key in ("accuracy_mean", "auc", "f1", "ece", "samples"):
        assert result[key] == pytest.approx(expected[key]), key
    assert result["members"] == [str(graph), str(boosted)] and result["horizon"] == 6
    alone = evaluate.run(EvalConfig(cache=tiny_cache, checkpoint=graph, split="val", num_threads=1))
    copy = shutil.copytree(graph, tmp_path / "graph_copy")  # the same weights in another run folder
    twice = run_ensemble(tiny_cache, [graph, copy], split="val", num_threads=1)
    assert twice["auc"] == pytest.approx(alone["auc"]) and twice["accuracy_mean"] == pytest.approx(alone["accuracy_mean"])
    assert run_ensemble(tiny_cache, [graph, boosted], horizon=3, num_threads=1)["horizon"] == 3


@pytest.mark.parametrize("case, message", [
    ("protocol", "members differ in protocol"),
    ("single", "at least two --checkpoint"),
    ("horizon", "shortest member's horizon"),
    ("twice", "the same run is given twice"),
])
def test_bad_ensembles_are_one_clear_line(tiny_cache, runs, case, message):
    graph, boosted, bench = runs
    args = {"protocol": [graph, bench], "single": [graph], "horizon": [graph, boosted],
            "twice": [graph, boosted, graph / "model.pt"]}[case]
    options = ["ensemble", "--cache", str(tiny_cache)] + [part for run in args for part in ("--checkpoint", str(run))]
    if case == "horizon":
        options += ["--horizon", "7"]
    result = CliRunner().invoke(main, options)
    assert result.exit_code == 2, result.output
    assert message in result.output
