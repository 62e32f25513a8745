"""A feature cache and a training config -> grouped k-fold cross-validation over every labelled video (the
train and val splits together; the test split is never read): one run per fold, out-of-fold predictions
of every window, metrics of the pooled predictions with video-bootstrap 95% intervals, as JSON.

Folds are disjoint by video and stratified by window label (scikit-learn's StratifiedGroupKFold, shuffled
by the fold seed; every fold must hold both classes). A fold's model trains on the other folds' videos
with nothing selected on the held-out fold: a fixed number of epochs, the last kept (`train_splits`
train and val, no early stopping, no val calibration). Repeats reshuffle the folds with other seeds. A
finished fold leaves its predictions in `<out>/r<repeat>_f<fold>/oof.npz`; a killed cv, run again with the
same options, keeps those, resumes the fold it was in from its last.pt and goes on with the next; one with
other options is refused once a fold is finished, and replaces the folder while none is. The settings are
checked (the model config built as each fold builds it) before anything is written. The pooled scored
arrays go to `<out>/pooled.npz`, for paired comparisons (`graphmodel.experiments.compare`). With
`hide_appearance` each fold's run also scores its held-out windows with their appearance flags hidden
(unknown), and the JSON's `hidden` holds the pooled metrics of those predictions.
"""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
import sys
import time
import zipfile
import zlib
from pathlib import Path
from typing import Any

import numpy as np
from sklearn.model_selection import StratifiedGroupKFold
from tqdm import tqdm

from stipgraph.cache.reader import open_cache
from stipgraph.errors import InputError, reason
from stipgraph.graphmodel.training import distributed, rundir, train
from stipgraph.graphmodel.scoring.bootstrap import combine, metric_replicates, summarise
from stipgraph.graphmodel.scoring.calibrate import RELIABILITY_BINS, apply_temperature, calibration_record, reliability_bins
from stipgraph.graphmodel.settings.config import (
    LABELLED_SPLITS,
    RUNTIME,
    CVConfig,
    TrainConfig,
    fields_with,
    inert_settings,
    with_new_defaults,
)
from stipgraph.io import canonical_json, write_atomic, write_json_atomic

CV_CONFIG_FILE = "cv_config.json"
OOF_FILE = "oof.npz"
POOLED_FILE = "pooled.npz"
"""In the fold folder, what every window was scored on: its key, labels, each repeat's probabilities,
video and onset flag (what `stipgraph compare` pairs two cross-validations on)."""
FORMAT = 1
FOLD_FOLDER = re.compile(r"r\d+_f\d+")
"""The name of a fold's folder under the cv's: `r<repeat>_f<fold>`."""


def assign_folds(videos: np.ndarray, labels: np.ndarray, folds: int, seed: int) -> list[list[str]]:
    """Held-out videos of each of `folds` folds: disjoint, stratified by window label, grouped by video."""
    names = np.unique(videos)
    if folds < 2 or folds > len(names):
        raise InputError(f"folds must be in 2..{len(names)} (the labelled videos with windows), not {folds}")
    splitter = StratifiedGroupKFold(n_splits=folds, shuffle=True, random_state=seed)
    held = []
    for _, test in splitter.split(np.zeros(len(labels)), labels, groups=videos):
        if np.unique(labels[test]).size < 2:
            raise InputError(f"fold {len(held) + 1} of {folds} (seed {seed}) holds windows of one class only; "
                             "use fewer folds")
        held.append(sorted(set(videos[test].tolist())))
    return held


def _identity(cfg: CVConfig, train_cfg: TrainConfig) -> dict[str, Any]:
    """What a resumed cv must share with the interrupted one."""
    runtime = set(fields_with(TrainConfig, RUNTIME))
    settings = {k: v for k, v in train_cfg.to_dict().items() if k not in runtime}
    return {"format": FORMAT, "train": settings, "folds": cfg.folds, "repeats": cfg.repeats,
            "fold_seed": cfg.fold_seed}


def _open_folder(cfg: CVConfig, identity: dict[str, Any]) -> Path:
    """The fold folder of `identity`: resumed when its record matches; a cv with other options is refused
    once it finished a fold, and replaced (its unfinished fold runs removed) while it has none."""
    folder = cfg.folder
    record = folder / CV_CONFIG_FILE
    if record.is_file():
        try:
            stored = json.loads(record.read_text())
        except (OSError, ValueError) as error:
            raise InputError(f"unreadable cv record ({error}); remove the folder to start over", record) from None
        compared = identity
        if isinstance(stored, dict) and isinstance(stored.get("train"), dict):  # settings added since count as default
            recorded = stored["train"]
            filled = with_new_defaults(type(cfg.train), recorded)
            inert = inert_settings(filled, identity["train"])  # in neither run's way: left out of both sides
            stored = {**stored, "train": {k: v for k, v in filled.items()
                                          if (k in recorded or k in identity["train"]) and k not in inert}}
            compared = {**identity, "train": {k: v for k, v in identity["train"].items() if k not in inert}}
        if canonical_json(stored) == canonical_json(compared):
            return folder
        if _fold_folders(folder, finished=True):
            raise InputError("holds folds of a cross-validation with other options; rerun with the same ones to "
                             "resume it, or give another --out (or --json)", folder)
        for unfinished in _fold_folders(folder, finished=False):
            shutil.rmtree(unfinished)
        (folder / POOLED_FILE).unlink(missing_ok=True)
    write_json_atomic(record, identity)
    return folder


def _fold_folders(folder: Path, finished: bool) -> list[Path]:
    """The fold folders (r<repeat>_f<fold>) under `folder` that hold predictions (`finished`), or all of them."""
    folds = [path for path in folder.glob("r*_f*") if path.is_dir() and FOLD_FOLDER.fullmatch(path.name)]
    return [path for path in folds if (path / OOF_FILE).is_file()] if finished else folds


def _save_oof(path: Path, held_out: list[str], keys: list[tuple[str, str, int]], outputs: dict[str, np.ndarray],
              epochs_run: int) -> None:
    arrays = {f"output_{name}": values for name, values in outputs.items()}
    arrays.update(videos=np.array(held_out), window_video=np.array([k[0] for k in keys]),
                  window_track=np.array([k[1] for k in keys]), window_start=np.array([k[2] for k in keys]),
                  epochs_run=np.array(epochs_run))
    write_atomic(path, lambda handle: np.savez(handle, **arrays))


NPZ_ERRORS = (OSError, EOFError, KeyError, ValueError, TypeError, zipfile.BadZipFile, zlib.error)
"""What numpy raises on a damaged .npz: a cut or foreign archive, a member cut short, an array missing."""


def _load_oof(path: Path, held_out: list[str]) -> dict[str, Any] | None:
    """A finished fold's predictions, or None when it is not finished, belongs to other folds or is damaged
    (cut short, foreign, arrays missing or of other lengths: the fold is then redone, its file rewritten)."""
    if not path.is_file():
        return None
    try:
        if not zipfile.is_zipfile(path):
            raise ValueError("not an .npz archive")
        with np.load(path) as data:
            if data["videos"].tolist() != held_out:
                return None
            keys = list(zip(data["window_video"].tolist(), data["window_track"].tolist(),
                            data["window_start"].astype(int).tolist()))
            outputs = {name.removeprefix("output_"): np.asarray(data[name]) for name in data.files
                       if name.startswith("output_")}
            epochs_run = int(data["epochs_run"])
        lengths = {len(keys)} | {len(values) for values in outputs.values()}
        if not outputs or len(lengths) != 1 or any(not np.isfinite(values).all() for values in outputs.values()
                                                  if values.dtype.kind == "f"):
            raise ValueError("its arrays disagree in length or hold non-finite values")
    except NPZ_ERRORS as error:
        tqdm.write(f"{path}: damaged ({reason(error)}); redoing its fold", file=sys.stderr)
        return None
    return {"keys": keys, "outputs": outputs, "epochs_run": epochs_run}


def _json_ready(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    return value


def run_cv(cfg: CVConfig) -> dict[str, Any]:
    """Cross-validate `cfg.train` over the labelled videos; writes `cfg.json_out` and returns its content."""
    started = time.perf_counter()
    if distributed.environment()[1] > 1:
        raise InputError("stipgraph cv runs in one process (each fold is a run of its own); start it without "
                         "torchrun")
    spec, train_cfg = train.resolve(dataclasses.replace(cfg.train, train_splits=LABELLED_SPLITS, videos=None,
                                                        resume=False))
    task = spec.task
    if cfg.repeats < 1:
        raise InputError(f"repeats must be a positive whole number, not {cfg.repeats}")
    with open_cache(train_cfg.cache) as cache:
        identity_of_cache = cache.identity()
        everything = task.sample_set(cache, LABELLED_SPLITS, train_cfg)
        train.model_config(spec, train_cfg, task.facts(train_cfg, everything, cache))  # bad settings before writing
        if cfg.hide_appearance and not getattr(everything, "appearance_width", 0):
            raise InputError("--hide-appearance: the model reads no appearance flags (give --appearance "
                             "orientation or all)")
        labelled_videos = sorted({row["video"] for row in cache.rows(LABELLED_SPLITS)})
    videos = np.array([w.video for w in everything.windows])
    labels = np.array([int(w.label) for w in everything.windows])
    identity = {**_identity(cfg, train_cfg), "cache": identity_of_cache}
    folder = _open_folder(cfg, identity)
    plan = [(repeat, fold, held) for repeat in range(cfg.repeats)
            for fold, held in enumerate(assign_folds(videos, labels, cfg.folds, cfg.fold_seed + repeat))]
    row_of = {w.key: i for i, w in enumerate(everything.windows)}
    pooled: list[dict[str, np.ndarray]] = []
    hidden_pooled: list[dict[str, np.ndarray]] = []
    fold_results = []
    bar = tqdm(plan, desc=f"cv {spec.name}", unit="fold", file=sys.stderr, disable=not cfg.progress)
    for repeat, fold, held in bar:
        fold_dir = folder / f"r{repeat}_f{fold}"
        with open_cache(train_cfg.cache) as cache:
            held_set = task.sample_set(cache, LABELLED_SPLITS, train_cfg, held)
        done = _load_oof(fold_dir / OOF_FILE, held)
        if done is None:
            training = tuple(video for video in labelled_videos if video not in set(held))
            summary = train.run(dataclasses.replace(train_cfg, out=fold_dir / "run", videos=training, resume=True,
                                                    progress=False))
            loaded = rundir.load_run(fold_dir / "run", train_cfg.device)
            done = {"keys": [w.key for w in held_set.windows], "outputs": loaded.predict(held_set, loaded.horizon),
                    "epochs_run": int(summary.get("epochs_run", 1))}
            _save_oof(fold_dir / OOF_FILE, held, done["keys"], done["outputs"], done["epochs_run"])
        if done["keys"] != [w.key for w in held_set.windows]:
            raise InputError("its predictions are of other windows than the fold's; remove it to redo the fold",
                             fold_dir / OOF_FILE)
        rows = np.array([row_of[key] for key in done["keys"]], dtype=np.int64)
        fold_results.append({"repeat": repeat, "fold": fold, "videos": held, "windows": len(rows),
                             "epochs_run": done["epochs_run"],
                             "metrics": _json_ready(task.metrics(train_cfg, held_set, done["outputs"]))})
        if repeat == len(pooled):
            pooled.append({name: np.full((len(everything),) + values.shape[1:], np.nan)
                           for name, values in done["outputs"].items()})
        for name, values in done["outputs"].items():
            pooled[repeat][name][rows] = values
        if cfg.hide_appearance:
            loaded = rundir.load_run(fold_dir / "run", train_cfg.device)
            hidden = loaded.predict(held_set.hidden_appearance(), loaded.horizon)
            if repeat == len(hidden_pooled):
                hidden_pooled.append({name: np.full((len(everything),) + values.shape[1:], np.nan)
                                      for name, values in hidden.items()})
            for name, values in hidden.items():
                hidden_pooled[repeat][name][rows] = values
        bar.set_postfix(repeat=repeat, fold=fold)
    bar.close()
    if any(np.isnan(values).any() for outputs in pooled for values in outputs.values()):
        raise InputError("the folds did not predict every window", folder)
    scored = [task.interval_arrays(train_cfg, everything, outputs) for outputs in pooled]
    _save_pooled(folder / POOLED_FILE, [w.key for w in everything.windows], scored)
    result = _summarise(cfg, spec, train_cfg, task, everything, pooled, scored, fold_results)
    if hidden_pooled:
        result["hidden"] = _hidden_summary(cfg, train_cfg, task, everything, hidden_pooled)
    result["cache"] = identity_of_cache
    result["pooled_file"] = str(folder / POOLED_FILE)
    result["seconds"] = round(time.perf_counter() - started, 1)
    write_json_atomic(cfg.json_out, result)
    return result


def _save_pooled(path: Path, keys: list[tuple[str, str, int]],
                 scored: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]) -> None:
    labels, _, videos, onset = scored[0]
    arrays = {"window_video": np.array([k[0] for k in keys]), "window_track": np.array([k[1] for k in keys]),
              "window_start": np.array([k[2] for k in keys], dtype=np.int64), "labels": labels,
              "prob": np.stack([prob for _, prob, _, _ in scored]), "videos": videos, "onset": onset}
    write_atomic(path, lambda handle: np.savez(handle, **arrays))


def _summarise(cfg: CVConfig, spec: Any, train_cfg: TrainConfig, task: Any, everything: Any,
               pooled: list[dict[str, np.ndarray]], scored: list[tuple[np.ndarray, ...]],
               fold_results: list[dict[str, Any]]) -> dict[str, Any]:
    """The JSON of a cv: `value`, the metrics of the pooled out-of-fold predictions (the mean over
    repeats); `metrics`, each with the mean and 95% interval of a video bootstrap (the repeats'
    draws together); a temperature fitted on the out-of-fold logits; and each fold's own metrics."""
    metrics, replicates, logits_all, labels_all = [], [], [], []
    for repeat, outputs in enumerate(pooled):
        metrics.append(task.metrics(train_cfg, everything, outputs))
        labels, prob, videos, onset = scored[repeat]
        replicates.append(metric_replicates(labels, prob, videos, onset, draws=cfg.bootstrap, seed=repeat))
        logits, calibration_labels, _ = task.calibration_data(train_cfg, everything, outputs)
        logits_all.append(np.asarray(logits).reshape(-1))
        labels_all.append(np.asarray(calibration_labels).reshape(-1))
    calibration = calibration_record(np.concatenate(logits_all), np.concatenate(labels_all), fitted_on="cv",
                                     **task.describe(train_cfg), horizon=int(train_cfg.horizon_frames),
                                     windows=len(everything) * len(pooled))
    scores, labels = logits_all[0], labels_all[0]
    after = apply_temperature(scores, calibration["temperature"])
    reliability = {"n_bins": RELIABILITY_BINS, "before": reliability_bins(labels, apply_temperature(scores, 1.0)),
                   "after": reliability_bins(labels, after)}
    return {
        "model": spec.name,
        "task": spec.task_name,
        "train": {k: v for k, v in train_cfg.to_dict().items() if k not in ("resume", "out", "videos")},
        "folds": cfg.folds,
        "repeats": cfg.repeats,
        "fold_seed": cfg.fold_seed,
        "videos": len({w.video for w in everything.windows}),
        "windows": len(everything),
        "value": _json_ready(metrics[0] if len(metrics) == 1 else _mean_of(metrics)),
        "metrics": _json_ready(summarise(combine(replicates))),
        "calibration": _json_ready(calibration),
        "temperature": calibration["temperature"],
        "ece": calibration["ece_before"],
        "ece_calibrated": calibration["ece_after"],
        "reliability": _json_ready(reliability),
        "per_fold": fold_results,
    }


def _hidden_summary(cfg: CVConfig, train_cfg: TrainConfig, task: Any, everything: Any,
                    pooled: list[dict[str, np.ndarray]]) -> dict[str, Any]:
    """`value` and bootstrap `metrics` of the out-of-fold predictions made with the appearance flags hidden."""
    metrics = [task.metrics(train_cfg, everything, outputs) for outputs in pooled]
    replicates = [metric_replicates(*task.interval_arrays(train_cfg, everything, outputs), draws=cfg.bootstrap,
                                    seed=repeat) for repeat, outputs in enumerate(pooled)]
    return {"value": _json_ready(metrics[0] if len(metrics) == 1 else _mean_of(metrics)),
            "metrics": _json_ready(summarise(combine(replicates)))}


def _mean_of(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Key by key mean of several metric dicts (repeats), nested blocks and lists included."""
    out: dict[str, Any] = {}
    for key, first in results[0].items():
        values = [r.get(key) for r in results]
        if isinstance(first, dict):
            out[key] = _mean_of([v for v in values if isinstance(v, dict)])
        elif isinstance(first, list):
            out[key] = [float(np.mean([v[i] for v in values if v[i] is not None])) if any(
                v[i] is not None for v in values) else None for i in range(len(first))]
        elif isinstance(first, (int, float)) and not isinstance(first, bool):
            defined = [v for v in values if isinstance(v, (int, float))]
            out[key] = float(np.mean(defined)) if defined else None
        else:
            out[key] = first
    return out
