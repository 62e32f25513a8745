"""A run directory and a feature cache -> metrics of one split (dict, JSON), before and after temperature
scaling, and optionally a reliability diagram (PNG), for every model of the registry.

The temperature comes from the run's calibration.json, fitted on the val split when training
ended; a run without one (or whose weights changed since) is calibrated on val here and the record
written into the run. The temperature is never fitted on the split being scored unless that split
is val; a run trained on train and val has none. With `hide_appearance` a run that reads appearance
flags (`--appearance`) is scored with every box's flags unknown (its temperature still comes from
its predictions with them).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stipgraph.cache.reader import open_cache
from stipgraph.errors import InputError
from stipgraph.graphmodel.training import rundir
from stipgraph.graphmodel.scoring.bootstrap import metric_intervals
from stipgraph.graphmodel.scoring.calibrate import (
    CALIBRATION_FILE,
    RELIABILITY_BINS,
    apply_temperature,
    read_calibration,
    reliability_bins,
    run_calibration,
)
from stipgraph.graphmodel.settings.config import SPLITS, EvalConfig
from stipgraph.graphmodel.scoring.metrics import expected_calibration_error
from stipgraph.graphmodel.evaluation.report import reliability_diagram
from stipgraph.io import write_json_atomic


def check_cache_identity(cache, run: rundir.LoadedRun, path: Path) -> None:
    """Refuse a cache other than the one the run was trained on (dataset, mode, encoder, config, dims)."""
    found = cache.identity()
    for key, expected in (run.config.get("cache") or {}).items():
        if found.get(key) != expected:
            raise InputError(f"cache {key} is {found.get(key)!r} but the run {run.run_dir} was trained on "
                             f"{expected!r}", path=path)


def current_calibration(run: rundir.LoadedRun) -> dict[str, Any] | None:
    """The run's calibration record when it was fitted for the weights the run holds now."""
    record = read_calibration(run.run_dir / CALIBRATION_FILE)
    return record if record is not None and record.get("fingerprint") == run.fingerprint() else None


def add_calibration(result: dict[str, Any], task: Any, cfg: Any, samples: Any, outputs: dict[str, np.ndarray],
                    temperature: float | None) -> None:
    """ECE after temperature scaling (all and onset) and the reliability bins before and after, into `result`."""
    scores, labels, flags = task.calibration_data(cfg, samples, outputs)
    before = apply_temperature(scores, 1.0)
    after = None if temperature is None else apply_temperature(scores, temperature)
    result["temperature"] = temperature
    result["ece_calibrated"] = None if after is None else expected_calibration_error(labels, after)
    onset = result.get("onset")
    if isinstance(onset, dict):
        onset["ece_calibrated"] = (None if after is None or flags is None or not flags.any()
                                   else expected_calibration_error(labels[flags], after[flags]))
    result["reliability"] = {
        "n_bins": RELIABILITY_BINS,
        "before": reliability_bins(labels, before),
        "after": None if after is None else reliability_bins(labels, after),
    }


def _calibration_for(run: rundir.LoadedRun, cache, cfg: Any, split: str, samples: Any,
                     outputs: dict[str, np.ndarray], reuse: bool = True) -> dict[str, Any] | None:
    """The run's current calibration record, or one fitted now on val with the run's own settings
    (and written into the run); None for a run without val. `reuse`: `outputs` may serve when they are
    of val with the run's settings (not when the appearance was hidden)."""
    calibration = current_calibration(run)
    if calibration is not None or not run.train.selects_on_val:
        return calibration
    task, run_cfg = run.spec.task, run.train
    if reuse and split == "val" and dataclasses.replace(cfg, resident_mb=run_cfg.resident_mb) == run_cfg:
        val_set, val_outputs = samples, outputs
    else:
        try:
            val_set = task.sample_set(cache, "val", run_cfg)
        except InputError:  # no val windows: nothing to calibrate on
            return None
        val_outputs = run.predict(val_set, run.horizon)
    calibration = run_calibration(task, run_cfg, val_set, val_outputs, run.fingerprint(), run.weights_file.name)
    write_json_atomic(run.run_dir / CALIBRATION_FILE, calibration)
    return calibration


def run(cfg: EvalConfig) -> dict[str, Any]:
    """Evaluate a run on one split; writes `cfg.json_out` (and `reliability_out`) if given."""
    if cfg.split not in SPLITS:
        raise InputError(f"unknown split {cfg.split!r}; expected one of {', '.join(SPLITS)}")
    torch.set_num_threads(max(1, cfg.num_threads))
    loaded = rundir.load_run(Path(cfg.checkpoint), cfg.device, cfg.batch_size)
    task = loaded.spec.task
    horizon = loaded.horizon if cfg.horizon_frames is None else int(cfg.horizon_frames)
    if not 1 <= horizon <= loaded.horizon:
        raise InputError(f"horizon {horizon} frames is outside 1..{loaded.horizon}, the horizon this model was "
                         "trained for", path=loaded.weights_file)
    settings = task.eval_config(dataclasses.replace(loaded.train, resident_mb=cfg.resident_mb), cfg, horizon)
    with open_cache(cfg.cache) as cache:
        check_cache_identity(cache, loaded, Path(cfg.cache))
        fps = float(cache.fps)
        samples = task.sample_set(cache, cfg.split, settings)
        if cfg.hide_appearance:
            if not getattr(samples, "appearance_width", 0):
                raise InputError("--hide-appearance: this run reads no appearance flags (trained with --appearance "
                                 "none, or a model without them)", path=loaded.run_dir)
            samples = samples.hidden_appearance()
        outputs = loaded.predict(samples, horizon)
        calibration = _calibration_for(loaded, cache, settings, cfg.split, samples, outputs,
                                       reuse=not cfg.hide_appearance)
    result: dict[str, Any] = {**task.result_head(settings), "split": cfg.split, "horizon": horizon}
    result.update(task.metrics(settings, samples, outputs))
    add_calibration(result, task, settings, samples, outputs,
                    None if calibration is None else calibration["temperature"])
    if cfg.bootstrap:
        labels, prob, videos, onset = task.interval_arrays(settings, samples, outputs)
        result["ci95"] = metric_intervals(labels, prob, videos, onset, draws=cfg.bootstrap)
    result.update(task.result_tail(settings, samples, outputs))
    result.update({
        "fps": fps,
        "epoch": loaded.epoch,
        "checkpoint": str(loaded.weights_file),
        "cache": str(cfg.cache),
        "calibration": None if calibration is None else {
            "file": str(loaded.run_dir / CALIBRATION_FILE),
            **{k: calibration.get(k) for k in ("fitted_on", "protocol", "subset", "horizon", "samples")},
        },
    })
    if cfg.json_out is not None:
        write_json_atomic(Path(cfg.json_out), result)
    if cfg.reliability_out is not None:
        title = f"{cfg.split} split, {result['protocol']} protocol, horizon {horizon}"
        reliability_diagram(result, Path(cfg.reliability_out), title=title)
    return result
