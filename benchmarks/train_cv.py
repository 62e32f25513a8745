"""Grouped cross-validation of `boosted_switching` on the train split alone, as one JSON object.

    python benchmarks/train_cv.py --cache out/jaad_val/jaad_geometry.h5 --horizon 30

Val has 29 JAAD videos; this splits the train videos (162 with behaviour windows) into
`--folds` groups, fits the model on all but one group and predicts the held-out one, so every
train window is scored by a model that never saw its video. The pooled paper-protocol metrics
are a second estimate, from several times the videos, of what the held-out test split may
show; val and test are never read.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
from sklearn.model_selection import GroupKFold
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stipgraph.cache.reader import open_cache  # noqa: E402
from stipgraph.graphmodel.config import CrossingTrainConfig  # noqa: E402
from stipgraph.graphmodel.metrics import paper_metrics  # noqa: E402
from stipgraph.graphmodel.models import classical  # noqa: E402
from stipgraph.graphmodel.models.classical import SwitchingConfig  # noqa: E402
from stipgraph.graphmodel.tasks.crossing import split_windows  # noqa: E402
from stipgraph.graphmodel.tasks.crossing_samples import SampleSet  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", required=True, type=Path)
    parser.add_argument("--horizon", type=int, default=30)
    parser.add_argument("--folds", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--gate-bags", type=int, default=SwitchingConfig.gate_bags)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    cfg = CrossingTrainConfig(cache=args.cache, out=Path("unused"), model="boosted_switching", protocol="paper",
                              horizon_frames=args.horizon, seed=args.seed).resolved()
    gate_stride = SwitchingConfig.gate_stride_frames
    started = time.perf_counter()
    futures, probabilities, onsets = [], [], []
    with open_cache(cfg.cache) as cache:
        max_objects = cache.max_objects
        experts = split_windows(cache, "train", cfg)
        recogniser = split_windows(cache, "train", dataclasses.replace(cfg, stride_frames=gate_stride))
        videos = np.unique([window.video for window in experts])

        def samples(windows, held_out: set, keep_held_out: bool) -> SampleSet:
            chosen = [window for window in windows if (window.video in held_out) == keep_held_out]
            return SampleSet(cache, chosen, "paper", max_objects=max_objects)

        for _, held in GroupKFold(args.folds).split(videos, groups=videos):
            held_out = set(videos[held])
            fit_set, gate_set = samples(experts, held_out, False), samples(recogniser, held_out, False)
            scored = samples(experts, held_out, True)
            with threadpool_limits(args.threads):
                fitted = classical.fit_switching(fit_set, "paper", cfg.horizon_frames, cfg.seed, gate_set,
                                                 args.gate_bags)
                probabilities.append(classical.switching_probabilities(fitted, scored, "paper", cfg.horizon_frames))
            futures.append(scored.future_targets())
            onsets.append(np.array([window.onset for window in scored.windows], dtype=bool))
    metrics = paper_metrics(np.concatenate(futures), np.concatenate(probabilities), np.concatenate(onsets))
    onset = metrics["onset"]
    print(json.dumps({
        "model": "boosted_switching", "split": "train", "folds": args.folds, "videos": int(len(videos)),
        "horizon": cfg.horizon_frames, "seed": cfg.seed, "gate_bags": args.gate_bags,
        "samples": metrics["samples"], "accuracy_mean": metrics["accuracy_mean"], "auc": metrics["auc"],
        "onset_auc": onset["auc"], "onset_accuracy_mean": onset["accuracy_mean"],
        "seconds": round(time.perf_counter() - started, 1),
    }, indent=2))


if __name__ == "__main__":
    main()
