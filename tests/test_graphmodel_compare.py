"""Paired comparison of two cross-validations: the same bootstrap draws for both, so a model that is better
on every video is shown ahead with an interval far narrower than the two unpaired ones, a model compared
with itself differs by exactly zero, and cross-validations of other windows are refused."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner
from test_graphmodel_cv import cv_config

from stipgraph.cli import main
from stipgraph.errors import InputError
from stipgraph.graphmodel.scoring.bootstrap import metric_intervals
from stipgraph.graphmodel.experiments.compare import Pooled, load_pooled, lookup, paired, verdict
from stipgraph.graphmodel.experiments.cv import run_cv


def planted(seed: int = 0, videos: int = 30, per_video: int = 12) -> tuple[Pooled, Pooled]:
    """Two models on the same windows: `good` separates the classes a little better than `plain` in every
    video, while videos differ a lot in how hard they are (a per-video offset both models share)."""
    rng = np.random.default_rng(seed)
    names = np.repeat([f"v{i:02d}" for i in range(videos)], per_video)
    labels = rng.integers(0, 2, len(names))
    hardness = rng.normal(0, 1.5, videos)[np.repeat(np.arange(videos), per_video)]
    noise = rng.normal(0, 1.0, len(names))
    signal = np.where(labels == 1, 1.0, -1.0)
    plain = 1 / (1 + np.exp(-(signal + hardness + noise)))
    good = 1 / (1 + np.exp(-(1.25 * signal + hardness + noise)))
    keys = [(str(v), f"t{i}", i) for i, v in enumerate(names)]
    onset = rng.random(len(names)) < 0.5

    def pooled(name: str, prob: np.ndarray) -> Pooled:
        return Pooled(name=name, keys=keys, labels=labels, prob=prob[None], videos=names, onset=onset,
                      value={"auc": 0.0})

    return pooled("good", good), pooled("plain", plain)


def test_a_model_better_on_every_video_is_shown_ahead_with_a_narrower_interval():
    good, plain = planted()
    result = paired(good, plain, draws=400)
    band = lookup(result["difference"], "auc")
    assert verdict(band) == "first" and band["ci95"][0] > 0
    assert verdict(band, higher_is_better=False) == "second"
    alone = [metric_intervals(p.labels, p.prob[0], p.videos, p.onset, draws=400)["auc"]["ci95"] for p in (good, plain)]
    assert alone[0][0] < alone[1][1]  # the unpaired intervals overlap: side by side they show nothing
    assert band["ci95"][1] - band["ci95"][0] < 0.5 * min(high - low for low, high in alone)
    assert lookup(result["difference"], "onset.auc") is not None


def test_a_model_against_itself_differs_by_exactly_zero():
    good, _ = planted()
    result = paired(good, good, draws=100)
    band = lookup(result["difference"], "accuracy_mean")
    assert band["mean"] == 0.0 and band["ci95"] == [0.0, 0.0] and verdict(band) == "none"


def test_other_windows_or_labels_are_refused():
    good, plain = planted()
    shorter = Pooled(**{**plain.__dict__, "keys": plain.keys[:-1]})
    with pytest.raises(InputError, match="other windows"):
        paired(good, shorter)
    flipped = Pooled(**{**plain.__dict__, "labels": 1 - plain.labels})
    with pytest.raises(InputError, match="other labels"):
        paired(good, flipped)


def test_compare_command_pairs_two_cross_validations_of_the_same_windows(split_cache, tmp_path):
    first = run_cv(cv_config(split_cache, tmp_path / "graph", folds=2, epochs=1))
    second = run_cv(cv_config(split_cache, tmp_path / "boosted", folds=2, model="boosted"))
    out = tmp_path / "compare.json"
    done = CliRunner().invoke(main, ["compare", str(tmp_path / "graph" / "cv.json"), str(tmp_path / "boosted" / "cv.json"),
                                     "--bootstrap", "100", "--json", str(out)])
    assert done.exit_code == 0, done.output
    assert "accuracy_mean" in done.output and "first - second" in done.output
    result = json.loads(out.read_text())
    assert result["windows"] == first["windows"] == second["windows"]
    expected = first["value"]["accuracy_mean"] - second["value"]["accuracy_mean"]
    assert result["value"]["accuracy_mean"] == pytest.approx(expected)
    low, high = result["difference"]["accuracy_mean"]["ci95"]
    assert -1 <= low <= high <= 1
    assert load_pooled(tmp_path / "graph" / "cv.json").prob.shape[0] == 1


@pytest.mark.slow
def test_compare_refuses_other_windows_and_a_missing_pooled_file(split_cache, tmp_path):
    run_cv(cv_config(split_cache, tmp_path / "h6", folds=2, model="boosted"))
    run_cv(cv_config(split_cache, tmp_path / "h4", folds=2, model="boosted", horizon_frames=4))
    runner = CliRunner()
    done = runner.invoke(main, ["compare", str(tmp_path / "h6" / "cv.json"), str(tmp_path / "h4" / "cv.json")])
    assert done.exit_code == 2 and "other windows" in done.output
    (tmp_path / "h4" / "folds" / "pooled.npz").replace(tmp_path / "h6" / "folds" / "pooled.npz")
    done = runner.invoke(main, ["compare", str(tmp_path / "h6" / "cv.json"), str(tmp_path / "h4" / "cv.json")])
    assert done.exit_code == 2 and "belongs to another one" in done.output  # h6's file replaced by h4's
    done = runner.invoke(main, ["compare", str(tmp_path / "h4" / "cv.json"), str(tmp_path / "h6" / "cv.json")])
    assert done.exit_code == 2 and "no pooled.npz" in done.output and "cv.json" in done.output


def write_cross_validation(folder, name: str, pooled: Pooled):
    """A `stipgraph cv` JSON and its folds folder's pooled.npz, as cv writes them, for `pooled`'s windows."""
    json_path = folder / f"{name}.json"
    json_path.write_text(json.dumps({"value": pooled.value, "windows": len(pooled.keys)}))
    (folder / f"{name}.folds").mkdir()
    videos, tracks, starts = zip(*pooled.keys)
    np.savez(folder / f"{name}.folds" / "pooled.npz", window_video=np.array(videos), window_track=np.array(tracks),
             window_start=np.array(starts), labels=pooled.labels, prob=pooled.prob, videos=pooled.videos,
             onset=pooled.onset)
    return json_path


@pytest.mark.parametrize("damage", ["cut", "foreign", "array missing"])
def test_a_damaged_pooled_file_is_one_line_naming_it(tmp_path, damage):
    good, plain = planted(videos=6, per_video=4)
    first, second = write_cross_validation(tmp_path, "a", good), write_cross_validation(tmp_path, "b", plain)
    runner = CliRunner()
    assert runner.invoke(main, ["compare", str(first), str(second), "--bootstrap", "20"]).exit_code == 0
    npz = tmp_path / "a.folds" / "pooled.npz"
    if damage == "cut":
        npz.write_bytes(npz.read_bytes()[:100])
    elif damage == "foreign":
        npz.write_text("not an archive\n")
    else:
        with np.load(npz) as data:
            kept = {name: data[name] for name in data.files if name != "labels"}
        np.savez(npz, **kept)
    done = runner.invoke(main, ["compare", str(first), str(second), "--bootstrap", "20"])
    assert done.exit_code == 2, (done.output, done.exception)
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in done.output, done.output
    assert lines[0].startswith(f"error: {npz}: damaged") and "command again" in lines[0], lines[0]
