"""Which inputs carry across videos on JAAD_beh? Out-of-fold figures of simple learners, one input group at a time -> JSON.

The windows are the benchmark protocol's (`--subset beh`, 16 observed frames, stride 10), the target each
window's crossing label, the folds those `stipgraph cv` makes (grouped by video, stratified, the same fold
seed). Each input group is read as the classical models read it (`models.classical`): the pedestrian's box
motion over several lags, the pedestrian node's geometry columns at the last observed frame, the scene
context (last frame and its change), and the annotated body orientation (the four pose flags and their known
column) of the last observed frame or of five observed frames. As a control, `--control-draws` random codes
per track (noise that tells tracks apart, as a track's boxes do, and says nothing of crossing) are scored the
same way: the range of their figures is what memorising tracks alone scores out of fold. Each learner is class-balanced, as the
crossing loss is, so a window is called crossing where its probability is above 0.5 and the balanced
accuracy (the benchmark's `auc_benchmark`) reads at that threshold. Every figure has the 95% interval of a
bootstrap over videos; with `--cv`, a cross-validated model's figures on the same windows are scored beside
them and each learner's balanced accuracy is paired against the first `--cv` model's. A diagnostic: it shows
what each input group carries to videos a model has not seen, apart from what a network makes of it.

    .venv/bin/python benchmarks/beh_inputs.py --cache out/results/jaad_geometry.h5 \
        --cv out/results/cv/benchmark_beh_graph_orientation.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from sklearn.ensemble import HistGradientBoostingClassifier
from sklearn.linear_model import LogisticRegression
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from recogniser import cv_probabilities, cv_windows, out_of_fold  # noqa: E402

from stipgraph.graphmodel.models import classical  # noqa: E402
from stipgraph.graphmodel.scoring import bootstrap, metrics  # noqa: E402
from stipgraph.graphmodel.settings import options  # noqa: E402

LEARNERS = {
    "logistic": lambda seed: make_pipeline(StandardScaler(), LogisticRegression(C=0.1, class_weight="balanced",
                                                                                max_iter=3000)),
    "boosted": lambda seed: HistGradientBoostingClassifier(max_iter=100, learning_rate=0.05, max_leaf_nodes=15,
                                                           min_samples_leaf=40, class_weight="balanced",
                                                           random_state=seed),
}
"""Learner name -> an unfitted class-balanced estimator."""
FIGURES = ("auc_benchmark", "f1", "accuracy", "auc")
"""The figures reported: balanced accuracy at 0.5, F1, accuracy and the probabilities' AUC."""
GEOMETRY_COLUMNS = 21
"""The pedestrian node's geometry columns in a geometry-mode cache (docs/cache.md); the appearance columns follow."""
CODE_WIDTH = 40
"""Columns of the control's random code per track (as many as the box-motion group has)."""


def track_code(samples, seed: int) -> np.ndarray:
    """A control group (W, CODE_WIDTH): seeded Gaussian noise, one draw per track, the same in all its windows.
    It says nothing about crossing but tells one track from another, as a track's boxes do, so its figures are
    what memorising tracks alone scores out of fold."""
    tracks = [f"{window.video}/{window.track}" for window in samples.windows]
    index = {name: row for row, name in enumerate(sorted(set(tracks)))}
    codes = np.random.default_rng(seed).normal(size=(len(index), CODE_WIDTH))
    return codes[[index[name] for name in tracks]]


def input_groups(samples) -> dict[str, np.ndarray]:
    """Each input group and a few unions of them: (W, F) each."""
    last_rows = np.stack([samples.track(window).pedestrian[window.stop - 1] for window in samples.windows])
    lagged = classical.appearance_features(samples)  # the flags at APPEARANCE_LAGS, the last frame's first
    groups = {"box motion": classical.motion_features(classical.window_boxes(samples)),
              "pedestrian node": last_rows[:, :GEOMETRY_COLUMNS],
              "scene context": classical.context_features(samples),
              "orientation, last frame": lagged[:, :samples.appearance_width],
              "orientation, 5 frames": lagged}
    groups["orientation, last frame + scene context"] = np.c_[groups["orientation, last frame"],
                                                               groups["scene context"]]
    groups["all of them"] = np.concatenate([groups[name] for name in ("box motion", "pedestrian node",
                                                                      "scene context", "orientation, 5 frames")], 1)
    return {name: np.nan_to_num(values.astype(np.float64)) for name, values in groups.items()}


def scored(labels: np.ndarray, prob: np.ndarray, videos: np.ndarray, draws: int,
           reference: list[float | None] | None) -> tuple[dict[str, Any], list[float | None]]:
    """FIGURES with their video-bootstrap 95% intervals and, given a reference's balanced-accuracy replicates on
    the same draws, the paired interval of the difference; and this balanced accuracy's replicates."""
    replicates = bootstrap.metric_replicates(labels, prob, videos, draws=draws, subsets=False)
    whole = metrics.binary_metrics(labels, prob)
    result: dict[str, Any] = {}
    for name in FIGURES:
        ci = bootstrap.interval(replicates[name])
        result[name] = {"value": round(float(whole[name]), 4), "ci95": [round(v, 4) for v in ci["ci95"]]}
    if reference is not None:
        difference = bootstrap.interval(bootstrap.differences({"auc_benchmark": replicates["auc_benchmark"]},
                                                              {"auc_benchmark": reference})["auc_benchmark"])
        result["auc_benchmark_minus_first_cv"] = {"mean": round(difference["mean"], 4),
                                                  "ci95": [round(v, 4) for v in difference["ci95"]]}
    return result, replicates["auc_benchmark"]


def control_range(make, codes: list[np.ndarray], labels: np.ndarray, videos: np.ndarray, folds: list[list[str]],
                  seed: int) -> dict[str, Any]:
    """Each FIGURES figure of the learner on each random code, out of fold, and their smallest and largest."""
    values: dict[str, list[float]] = {name: [] for name in FIGURES}
    for code in codes:
        predicted = out_of_fold(make, code, labels, np.ones(len(labels), bool), videos, folds, seed)
        scores = metrics.binary_metrics(labels, predicted)
        for name in FIGURES:
            values[name].append(round(float(scores[name]), 4))
    return {name: {"draws": found, "range": [min(found), max(found)] if found else None}
            for name, found in values.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", type=Path, required=True,
                        help="a geometry-mode feature cache with the orientation group (stipgraph features)")
    parser.add_argument("--folds", type=int, default=5)
    parser.add_argument("--fold-seed", type=int, default=0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--learners", nargs="+", default=list(LEARNERS), choices=list(LEARNERS))
    parser.add_argument("--cv", type=Path, action="append", default=[],
                        help="a cv JSON of the same windows (repeatable; every balanced accuracy is also paired "
                             "against the first)")
    parser.add_argument("--bootstrap", type=int, default=1000, help="draws of the video bootstrap")
    parser.add_argument("--control-draws", type=int, default=10,
                        help="random codes per track scored as the control (their range is reported)")
    args = parser.parse_args()
    started = time.perf_counter()
    config = options.train_config(model="boosted", protocol="benchmark", subset="beh", appearance="orientation",
                                  cache=args.cache, out=Path("unused"))
    with cv_windows(config, args.folds, args.fold_seed) as (samples, videos, labels, folds):
        groups = input_groups(samples)
        codes = [track_code(samples, args.seed + draw) for draw in range(args.control_draws)]
        keys = [window.key for window in samples.windows]
    models, reference = {}, None
    for path in args.cv:
        models[str(path)], replicates = scored(labels, cv_probabilities(path, keys, "JAAD_beh windows")[:, -1], videos,
                                               args.bootstrap, reference)
        reference = replicates if reference is None else reference
    figures: dict[str, dict[str, Any]] = {}
    with threadpool_limits(1):
        for group, features in groups.items():
            figures[group] = {}
            for name in args.learners:
                predicted = out_of_fold(LEARNERS[name], features, labels, np.ones(len(labels), bool), videos,
                                        folds, args.seed)
                figures[group][name], _ = scored(labels, predicted, videos, args.bootstrap, reference)
                print(f"{group} {name}: {figures[group][name]}", file=sys.stderr, flush=True)
        control = {name: control_range(LEARNERS[name], codes, labels, videos, folds, args.seed)
                   for name in args.learners}
    print(json.dumps({
        "windows": len(labels), "crossing": int(labels.sum()), "videos": int(np.unique(videos).size),
        "folds": args.folds, "bootstrap": args.bootstrap, "inputs": figures, "control": control, "cv": models,
        "seconds": round(time.perf_counter() - started, 1)}, indent=1))


if __name__ == "__main__":
    main()
