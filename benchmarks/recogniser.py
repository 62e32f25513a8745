"""How well can crossing now be recognised from a window's box motion? Out-of-fold AUC of several learners -> JSON.

The target is the crossing state at each window's last observed frame (paper protocol), the
recogniser of `boosted_switching`; the features are that model's window summaries (box motion over
several lags, the ego-compensated lateral motion, the scene context). Each learner is fitted on
four of the five folds `stipgraph cv` uses (grouped by video, the same fold seed) and scored on the
fifth. `--cv CV.json` adds, for comparison, a cross-validated model's probability of crossing at the
first future frame on the same windows (its own out-of-fold predictions, a proxy for its
recogniser). Every AUC has a 95% interval of a bootstrap over videos and, with `--cv`, the paired
interval of its difference from the first `--cv` model's, on the same draws. A diagnostic: it separates
what the features carry from what a learner makes of them.

    .venv/bin/python benchmarks/recogniser.py --cache out/results/jaad_geometry.h5 \
        --cv out/results/cv/paper_h30_graph.json --cv out/results/cv/paper_h30_boosted_switching.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
from sklearn.linear_model import LogisticRegression
from sklearn.metrics import roc_auc_score
from sklearn.neural_network import MLPClassifier
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stipgraph.cache.reader import open_cache  # noqa: E402
from stipgraph.graphmodel.scoring import bootstrap  # noqa: E402
from stipgraph.graphmodel.experiments import compare, cv  # noqa: E402
from stipgraph.graphmodel.settings import options  # noqa: E402
from stipgraph.graphmodel.training import train  # noqa: E402
from stipgraph.graphmodel.models import classical  # noqa: E402


def _mlp(hidden: tuple[int, ...], alpha: float):
    return lambda seed: make_pipeline(StandardScaler(), MLPClassifier(hidden, alpha=alpha, max_iter=400,
                                                                      random_state=seed))


LEARNERS = {
    "boosted": lambda seed: classical.make_estimator("boosted", seed),
    "logistic": lambda seed: make_pipeline(StandardScaler(), LogisticRegression(C=0.3, max_iter=3000)),
    "mlp_alpha_0.01": _mlp((64, 32), 0.01),
    "mlp_alpha_1": _mlp((32,), 1.0),
    "mlp_alpha_3": _mlp((32,), 3.0),
}
"""Learner name -> an unfitted estimator (`boosted`: the gradient boosting of the classical models)."""


def feature_sets(samples) -> dict[str, np.ndarray]:
    """The window summaries, alone and together: (W, F) each."""
    boxes = classical.window_boxes(samples)
    motion, ego = classical.motion_features(boxes), classical.ego_lateral_features(boxes)
    context = classical.context_features(samples)
    sets = {"motion": motion, "motion+ego": np.c_[motion, ego], "motion+ego+context": np.c_[motion, ego, context]}
    return {name: np.nan_to_num(values) for name, values in sets.items()}


@contextmanager
def cv_windows(config, folds: int, fold_seed: int) -> Iterator[tuple[Any, np.ndarray, np.ndarray, list[list[str]]]]:
    """The labelled windows of a training config as `stipgraph cv` sees them, the cache open meanwhile: the sample
    set, each window's video and label, and the held-out videos of each of cv's `folds` folds."""
    spec, config = train.resolve(dataclasses.replace(config, train_splits=cv.LABELLED_SPLITS, videos=None))
    with open_cache(config.cache) as cache:
        samples = spec.task.sample_set(cache, cv.LABELLED_SPLITS, config)
        videos = np.array([window.video for window in samples.windows])
        labels = np.array([int(window.label) for window in samples.windows])
        yield samples, videos, labels, cv.assign_folds(videos, labels, folds, fold_seed)


def out_of_fold(make, features: np.ndarray, target: np.ndarray, known: np.ndarray, videos: np.ndarray,
                folds: list[list[str]], seed: int) -> np.ndarray:
    """(W,) probabilities, each window's from the learner fitted on the other folds' known windows."""
    predicted = np.full(len(features), np.nan)
    for held in folds:
        test = np.isin(videos, held)
        fit = ~test & known
        predicted[test] = make(seed).fit(features[fit], target[fit]).predict_proba(features[test])[:, 1]
    return predicted


def cv_probabilities(path: Path, keys: list[tuple[str, str, int]], windows: str) -> np.ndarray:
    """A cross-validation's out-of-fold probabilities (W, K), in the order of `keys` (K = 1 under the benchmark
    protocol); its windows not all of them exits naming `windows`, what they should be."""
    pooled = compare.load_pooled(path)
    row = {key: index for index, key in enumerate(pooled.keys)}
    if any(key not in row for key in keys):
        raise SystemExit(f"{path}: its windows are not this cache's {windows}")
    return pooled.prob[0][[row[key] for key in keys]].reshape(len(keys), -1)


def scored(target: np.ndarray, predicted: np.ndarray, videos: np.ndarray, draws: int,
           reference: list[float | None] | None) -> tuple[dict[str, Any], list[float | None]]:
    """AUC with its video-bootstrap 95% interval and, given a reference's replicates on the same draws, the
    paired interval of the difference; and this AUC's replicates."""
    replicates = bootstrap.metric_replicates(target, predicted, videos, draws=draws, subsets=False)["auc"]
    result = {"auc": round(float(roc_auc_score(target, predicted)), 4),
              "ci95": [round(v, 4) for v in bootstrap.interval(replicates)["ci95"]]}
    if reference is not None:
        difference = bootstrap.interval(bootstrap.differences({"auc": replicates}, {"auc": reference})["auc"])
        result["minus_first_cv"] = {"mean": round(difference["mean"], 4),
                                    "ci95": [round(v, 4) for v in difference["ci95"]]}
    return result, replicates


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", type=Path, required=True, help="a feature cache (stipgraph features)")
    parser.add_argument("--obs", type=int, default=30)
    parser.add_argument("--horizon", type=int, default=30)
    parser.add_argument("--folds", type=int, default=5)
    parser.add_argument("--fold-seed", type=int, default=0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--learners", nargs="+", default=list(LEARNERS), choices=list(LEARNERS))
    parser.add_argument("--cv", type=Path, action="append", default=[],
                        help="a cv JSON of the same windows (repeatable; every AUC is also paired against the first)")
    parser.add_argument("--bootstrap", type=int, default=1000, help="draws of the video bootstrap")
    args = parser.parse_args()
    started = time.perf_counter()
    config = options.train_config(model="boosted_switching", protocol="paper", obs_frames=args.obs,
                                  horizon_frames=args.horizon, cache=args.cache, out=Path("unused"))
    with cv_windows(config, args.folds, args.fold_seed) as (samples, videos, _, folds):
        target, known = classical.crossing_now(samples)
        sets = feature_sets(samples)
        keys = [window.key for window in samples.windows]
    proxies, reference = {}, None
    for path in args.cv:
        proxies[str(path)], replicates = scored(target[known], cv_probabilities(path, keys, "paper-protocol windows")[known, 0], videos[known],
                                                args.bootstrap, reference)
        reference = replicates if reference is None else reference
    auc: dict[str, dict[str, Any]] = {}
    with threadpool_limits(1):
        for set_name, features in sets.items():
            auc[set_name] = {}
            for name in args.learners:
                predicted = out_of_fold(LEARNERS[name], features, target, known, videos, folds, args.seed)
                auc[set_name][name], _ = scored(target[known], predicted[known], videos[known], args.bootstrap,
                                                reference)
                print(f"{set_name} {name}: {auc[set_name][name]}", file=sys.stderr, flush=True)
    print(json.dumps({
        "windows": len(samples.windows), "known": int(known.sum()), "crossing_now": int(target[known].sum()),
        "folds": args.folds, "bootstrap": args.bootstrap, "auc": auc, "cv_first_future_frame": proxies,
        "seconds": round(time.perf_counter() - started, 1)}, indent=1))


if __name__ == "__main__":
    main()
