"""Several trained runs -> one prediction: the mean of their crossing probabilities, scored like `eval`.

Members must be crossing-task runs sharing the protocol, subset, observed frames and window stride,
and the cache they were trained on (each reads its own appearance groups of the same windows); the
ensemble's horizon is at most the shortest member's. Nothing
is fitted: each member weighs the same, so no choice is made on the split being scored.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from stipgraph.cache.reader import open_cache
from stipgraph.errors import InputError
from stipgraph.graphmodel.training import rundir
from stipgraph.graphmodel.settings.config import RESIDENT_MB, SPLITS
from stipgraph.graphmodel.evaluation.evaluate import check_cache_identity
from stipgraph.graphmodel.tasks.crossing import CROSSING, split_metrics
from stipgraph.io import write_json_atomic

SHARED_SETTINGS = ("protocol", "subset", "obs_frames", "stride_frames")
"""Training settings every member must share, so they score the same windows."""


def run_ensemble(cache: Path, checkpoints: Sequence[Path], split: str = "val", horizon: int | None = None,
                 json_out: Path | None = None, batch_size: int = 256, device: str = "cpu",
                 num_threads: int = 2) -> dict[str, Any]:
    """Mean probabilities of `checkpoints` on one split of `cache`; the metrics of `eval`, members listed."""
    if split not in SPLITS:
        raise InputError(f"unknown split {split!r}; expected one of {', '.join(SPLITS)}")
    if len(checkpoints) < 2:
        raise InputError("an ensemble needs at least two --checkpoint runs")
    folders = [rundir.run_paths(Path(c))[0].resolve() for c in checkpoints]
    repeated = sorted({str(c) for c, f in zip(checkpoints, folders) if folders.count(f) > 1})
    if repeated:
        raise InputError(f"the same run is given twice ({', '.join(repeated)}); each member must be another run")
    torch.set_num_threads(max(1, num_threads))
    members = [rundir.load_run(Path(c), device, batch_size) for c in checkpoints]
    first = members[0]
    for member in members:
        if member.spec.task is not CROSSING:
            raise InputError(f"{member.spec.name} runs are not crossing-task runs; an ensemble averages crossing "
                             "probabilities", path=member.run_dir)
    for member in members[1:]:
        for key in SHARED_SETTINGS:
            if getattr(member.train, key) != getattr(first.train, key):
                raise InputError(f"members differ in {key}: {getattr(first.train, key)!r} ({first.run_dir}) vs "
                                 f"{getattr(member.train, key)!r}", path=member.run_dir)
    longest = min(member.horizon for member in members)
    horizon = longest if horizon is None else int(horizon)
    if not 1 <= horizon <= longest:
        raise InputError(f"horizon {horizon} frames is outside 1..{longest}, the shortest member's horizon")
    settings = dataclasses.replace(first.train, horizon_frames=horizon, resident_mb=RESIDENT_MB)
    with open_cache(cache) as opened:
        for member in members:
            check_cache_identity(opened, member, Path(cache))
        by_appearance = {}  # the same windows, with each member's appearance columns
        for member in members:
            choice = member.train.appearance
            if choice not in by_appearance:
                by_appearance[choice] = CROSSING.sample_set(opened, split, dataclasses.replace(settings,
                                                                                               appearance=choice))
    samples = by_appearance[first.train.appearance]
    probabilities = [1.0 / (1.0 + np.exp(-np.asarray(member.predict(by_appearance[member.train.appearance],
                                                                     horizon)["future_logits"])))
                     for member in members]
    result: dict[str, Any] = {"protocol": settings.protocol, "split": split, "horizon": horizon}
    result.update(split_metrics(settings.protocol, samples, np.mean(probabilities, axis=0)))
    result.update({"subset": settings.subset, "obs_frames": settings.obs_frames, "cache": str(cache),
                   "members": [str(m.run_dir) for m in members], "temperature": None, "ece_calibrated": None})
    for each in by_appearance.values():
        each.close()
    if json_out is not None:
        write_json_atomic(Path(json_out), result)
    return result
