"""Several trained runs -> one prediction: the mean of their crossing probabilities, scored like `eval`.

Members must share the protocol, subset, observed frames and window stride, and the cache they
were trained on; the ensemble's horizon is at most the shortest member's. Nothing is fitted: each
member weighs the same, so no choice is made on the split being scored.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from stipgraph.errors import InputError
from stipgraph.graphmodel.cache_reader import open_cache
from stipgraph.graphmodel.config import RESIDENT_MB, SPLITS
from stipgraph.graphmodel.evaluate import (
    cache_identity,
    load_predictor,
    read_run_config,
    run_paths,
    split_metrics,
    split_sample_set,
    write_json_atomic,
)

SHARED_SETTINGS = ("protocol", "subset", "obs_frames", "stride_frames")
"""Training settings every member must share, so they score the same windows."""


def _member(checkpoint: Path, device: str, batch_size: int) -> dict[str, Any]:
    run_dir, config_path = run_paths(Path(checkpoint))
    run_config = read_run_config(config_path)
    predict, _, _, _, horizon = load_predictor(run_dir, config_path, run_config, device, batch_size)
    return {"run_dir": run_dir, "config": run_config, "train": run_config["train"], "predict": predict,
            "horizon": horizon}


def run_ensemble(cache: Path, checkpoints: Sequence[Path], split: str = "val", horizon: int | None = None,
                 json_out: Path | None = None, batch_size: int = 256, device: str = "cpu",
                 num_threads: int = 2) -> dict[str, Any]:
    """Mean probabilities of `checkpoints` on one split of `cache`; the metrics of `eval`, members listed."""
    if split not in SPLITS:
        raise InputError(f"unknown split {split!r}; expected one of {', '.join(SPLITS)}")
    if len(checkpoints) < 2:
        raise InputError("an ensemble needs at least two --checkpoint runs")
    torch.set_num_threads(max(1, num_threads))
    members = [_member(Path(c), device, batch_size) for c in checkpoints]
    first = members[0]
    for member in members[1:]:
        for key in SHARED_SETTINGS:
            if member["train"].get(key) != first["train"].get(key):
                raise InputError(f"members differ in {key}: {first['train'].get(key)!r} ({first['run_dir']}) vs "
                                 f"{member['train'].get(key)!r}", path=member["run_dir"])
    longest = min(member["horizon"] for member in members)
    horizon = longest if horizon is None else int(horizon)
    if not 1 <= horizon <= longest:
        raise InputError(f"horizon {horizon} frames is outside 1..{longest}, the shortest member's horizon")
    protocol, subset = first["train"]["protocol"], first["train"]["subset"]
    obs, stride = int(first["train"]["obs_frames"]), int(first["train"]["stride_frames"])
    with open_cache(cache) as opened:
        found = cache_identity(opened)
        for member in members:
            for key, expected in (member["config"].get("cache") or {}).items():
                if found.get(key) != expected:
                    raise InputError(f"cache {key} is {found.get(key)!r} but {member['run_dir']} was trained on "
                                     f"{expected!r}", path=cache)
        samples = split_sample_set(opened, split, protocol, obs, horizon, subset, stride, RESIDENT_MB, cache)
    probabilities = [1.0 / (1.0 + np.exp(-np.asarray(m["predict"](samples, horizon), dtype=np.float64)))
                     for m in members]
    mean = np.mean(probabilities, axis=0)  # (W, K)
    result: dict[str, Any] = {"protocol": protocol, "split": split, "horizon": horizon}
    result.update(split_metrics(protocol, samples, mean))
    result.update({"subset": subset, "obs_frames": obs, "cache": str(cache),
                   "members": [str(m["run_dir"]) for m in members], "temperature": None, "ece_calibrated": None})
    samples.close()
    if json_out is not None:
        write_json_atomic(Path(json_out), result)
    return result
