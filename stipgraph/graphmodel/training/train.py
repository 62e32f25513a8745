"""A feature cache and a `TrainConfig` -> a run directory, for every model of the registry: config.json,
the kept model (model.pt, or model.skops for a classical model), last.pt (the state to resume from),
metrics.csv, calibration.json, train.log, and TensorBoard event files when `tensorboard` is installed.

Windows come from the `train_splits` of the cache index (by default train alone); the test split
is never read. With val held out, the epoch kept is the one with the best val score of the task
(crossing: AUC of the future crossing probabilities, ties by accuracy_mean), training stops early
after `patience` epochs without a better one, and the temperature of the kept model is fitted on val
(calibration.json); trained on train and val, every epoch runs and the last is kept. The learning
rate follows a cosine schedule (or halves on a val-loss plateau). Every file is written atomically,
and last.pt, rewritten after every epoch, holds everything the next epoch depends on (weights,
optimiser, scheduler, torch and numpy RNG states, history, best-so-far), so a run killed at any
moment and restarted with `resume` ends bit-for-bit where an uninterrupted run would. A non-finite
loss or gradient stops training with one line naming the epoch and batch; the checkpoints of the
last good epoch stay, or, where the fresh run replaced an earlier one in its folder, that run comes
back (`run_replace`). Classical models are fitted once on the same windows.

Under torchrun (`distributed.py`) each process trains on its share of every batch through DDP; rank 0
alone reads last.pt, validates, calibrates and writes the run folder, and sends what every rank needs
(the resume state, each epoch's val results) to the others, so all ranks select, schedule and stop
alike. A classical model is fitted by rank 0 alone.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import random
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from stipgraph.cache.reader import open_cache
from stipgraph.errors import InputError
from stipgraph.graphmodel.training import distributed, engine, rundir
from stipgraph.graphmodel.settings import registry
from stipgraph.graphmodel.scoring.calibrate import CALIBRATION_FILE, run_calibration
from stipgraph.graphmodel.settings.config import TrainConfig
from stipgraph.graphmodel.models import classical
from stipgraph.graphmodel.settings.model import architecture_config
from stipgraph.graphmodel.models.summary import SUMMARY_DIM, window_summary
from stipgraph.graphmodel.settings.options import read_cv
from stipgraph.graphmodel.training.run_replace import replacing, waiting
from stipgraph.graphmodel.training.rundir import CHECKPOINT_FILE, CONFIG_FILE, ESTIMATOR_FILE, LAST_FILE, RUN_FILES
from stipgraph.graphmodel.training.runlog import (
    LOG_FILE,
    METRICS_FILE,
    TENSORBOARD_DIR,
    RunLog,
    TensorBoard,
    metric_columns,
    write_metrics,
)
from stipgraph.graphmodel.training.runlog import format_value as _fmt
from stipgraph.graphmodel.tasks.statistics import RunningStats
from stipgraph.io import sha256_file, write_json_atomic

PLATEAU_FACTOR = 0.5
PLATEAU_PATIENCE = 2
RUNTIME_FIELDS = frozenset({"resume", "progress", "num_threads", "device", "cache", "out"})
"""TrainConfig fields a resumed run may change; every other one must match the interrupted run."""
LAST_FORMAT = 1
SLOW_EPOCH_ENV = "STIPGRAPH_TEST_SLOW_EPOCH_SECONDS"
"""Test hook: seconds to sleep after each finished epoch (its files written), so a test can kill
training between two epochs."""
SLOW_BATCH_ENV = "STIPGRAPH_TEST_SLOW_BATCH_SECONDS"
"""Test hook: seconds to sleep after each optimiser step, so a test can kill training inside an epoch."""


class TrainingDiverged(InputError):
    """A non-finite loss or gradient; the message names the epoch and batch and the checkpoint kept."""


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def resolve(cfg: TrainConfig) -> tuple[registry.ModelSpec, TrainConfig]:
    """The model's spec and a validated config of its task's class (InputError naming what is wrong)."""
    spec = registry.get(cfg.model)
    if not isinstance(cfg, spec.task.config_class):
        raise InputError(f"model {cfg.model} trains with a {spec.task.config_class.__name__}, "
                         f"not a {type(cfg).__name__}")
    try:
        return spec, cfg.resolved()
    except (TypeError, ValueError) as error:
        raise InputError(str(error)) from None


@dataclasses.dataclass
class Data:
    """What a run reads from the cache: its sample sets and the facts its model config and run config need."""

    train: Any
    val: Any | None  # None when val is fitted on too
    identity: dict[str, Any]
    fps: float
    facts: dict[str, Any]
    run_facts: dict[str, Any]


def load_data(spec: registry.ModelSpec, cfg: TrainConfig) -> Data:
    """The train (and, when held out, val) sample sets of a run; `cfg.videos` restricts both to those videos."""
    task = spec.task
    with open_cache(cfg.cache) as cache:
        dense = dataclasses.replace(cfg, stride_frames=cfg.train_stride_frames) if cfg.train_stride_frames else cfg
        train_set = task.sample_set(cache, cfg.train_splits, dense, cfg.videos)
        val_set = task.sample_set(cache, "val", cfg, cfg.videos) if cfg.selects_on_val else None
        return Data(train_set, val_set, cache.identity(), float(cache.fps), task.facts(cfg, train_set, cache),
                    task.run_facts(cfg, train_set, cache))


def run_config_of(cfg: TrainConfig, model_cfg: Any, data: Data) -> dict[str, Any]:
    """config.json: the training and model configs, the cache identity and what the data held."""
    return {
        "train": {name: value for name, value in cfg.to_dict().items() if name != "resume"},  # an instruction
        "model": model_cfg.to_dict(),
        "cache": data.identity,
        **data.run_facts,
        "fps": data.fps,
        "train_windows": len(data.train),
        "val_windows": 0 if data.val is None else len(data.val),
    }


def run(cfg: TrainConfig) -> dict[str, Any]:
    """Train (or fit) the model of `cfg`; returns the run summary. `cfg.resume` continues from
    RUN/last.pt (without a last.pt it starts afresh); a fresh start replaces the previous run's files
    once it finishes, and puts them back if it fails."""
    spec, cfg = resolve(cfg)
    out = Path(cfg.out)
    if not spec.neural:
        if not distributed.is_main_process():
            return {"run_dir": str(cfg.out), "skipped": f"rank {distributed.environment()[0]}: model {cfg.model} "
                                                         "is classical and is fitted on rank 0 alone"}
        with replacing(out, RUN_FILES, fresh=True):
            return _fit_classical(spec, cfg)
    fresh = not (cfg.resume and (out / LAST_FILE).is_file())
    with distributed.session(cfg.device) as context, replacing(out, RUN_FILES, fresh, active=context.is_main):
        return _train_network(spec, cfg, context)


def model_config(spec: registry.ModelSpec, cfg: TrainConfig, facts: dict[str, Any]) -> Any:
    """The model config a run of `cfg` builds from the data's `facts`; a bad setting is one InputError."""
    try:
        return architecture_config(spec.config, spec.name, cfg.architecture, facts, cfg.horizon_frames)
    except (TypeError, ValueError) as error:
        raise InputError(str(error)) from None


def _fit_classical(spec: registry.ModelSpec, cfg: TrainConfig) -> dict[str, Any]:
    """Fit a classical model on the train windows, score val; the run directory as a network's, with
    model.skops for the kept model."""
    started = time.perf_counter()
    data = load_data(spec, cfg)
    if cfg.from_cv is not None and data.val is None:
        _check_cv_cache(cfg, data)
    model_cfg = model_config(spec, cfg, data.facts)
    gate_set = None
    if model_cfg.gate_stride is not None:  # denser train windows for the switching recogniser
        with open_cache(cfg.cache) as cache:
            gate_set = spec.task.sample_set(cache, cfg.train_splits,
                                            dataclasses.replace(cfg, stride_frames=model_cfg.gate_stride), cfg.videos)
    if np.unique(data.train.future_targets()).size < 2:
        raise InputError(f"the train split has a single class; cannot fit {cfg.model}", path=cfg.cache)
    fitted = classical.fit(model_cfg, data.train, gate_set, cfg.seed, cfg.num_threads)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    for stale in (LAST_FILE, CHECKPOINT_FILE, CALIBRATION_FILE):
        (out / stale).unlink(missing_ok=True)
    run_config = run_config_of(cfg, model_cfg, data)
    write_json_atomic(out / CONFIG_FILE, run_config)
    estimator_path = rundir.save_estimator(out / ESTIMATOR_FILE, run_config, fitted)
    val: dict[str, Any] = {}
    if data.val is None and cfg.from_cv is not None:
        _calibration_from_cv(cfg, data, estimator_path, 1)
    if data.val is not None:
        predict = rundir.estimator_predictor(fitted)
        outputs = predict(data.val, cfg.horizon_frames)
        val = spec.task.metrics(cfg, data.val, outputs)
        calibration = run_calibration(spec.task, cfg, data.val, outputs, sha256_file(estimator_path),
                                      estimator_path.name)
        calibration["epoch"] = 1
        write_json_atomic(out / CALIBRATION_FILE, calibration)
    seconds = time.perf_counter() - started
    row = {"epoch": 1, "train_loss": None, "val_loss": None, "seconds": seconds, "best": 1,
           **{f"val_{name}": val.get(name) for name in spec.task.val_columns}}
    write_metrics(out / METRICS_FILE, [row], metric_columns(spec.task.val_columns))
    return {"run_dir": str(out), "best_epoch": 1, "val": val, "history": [row], "train_windows": len(data.train),
            "val_windows": 0 if data.val is None else len(data.val), "seconds": seconds}


def _summary_stats(train_set: Any, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std of the train windows' box-motion summaries (the graph model's wide path), read from each
    window's `context_spatial` rows alone (a whole batch would also gather every object row)."""
    stats = RunningStats(SUMMARY_DIM)
    for start in range(0, len(train_set), batch_size):
        rows = [train_set.track(window).context_spatial[window.start : window.stop]
                for window in train_set.windows[start : start + batch_size]]
        stats.add(window_summary(torch.from_numpy(np.stack(rows)).float()).numpy())
    return stats.result()


def _parameter_groups(model: torch.nn.Module, lr: float) -> list[dict[str, Any]]:
    """The optimiser's parameter groups: the rest, then the wide path (if any) with its own weight decay and
    learning rate."""
    wide = getattr(model, "wide", None)
    if wide is None:
        return [{"params": list(model.parameters())}]
    start = getattr(model, "wide_start", None)
    wide_params = list(wide.parameters()) + ([] if start is None else list(start.parameters()))
    own = {id(parameter) for parameter in wide_params}
    return [{"params": [parameter for parameter in model.parameters() if id(parameter) not in own]},
            {"params": wide_params, "weight_decay": model.config.wide_weight_decay,
             "lr": lr * model.config.wide_lr_scale}]


def _make_scheduler(optimiser, cfg: TrainConfig):
    if cfg.lr_schedule == "cosine":
        return torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, T_max=cfg.epochs, eta_min=float(cfg.min_lr))
    if cfg.lr_schedule == "plateau":
        return torch.optim.lr_scheduler.ReduceLROnPlateau(optimiser, mode="min", factor=PLATEAU_FACTOR,
                                                          patience=PLATEAU_PATIENCE, min_lr=float(cfg.min_lr))
    return None


def _rng_state(rng: np.random.Generator) -> dict[str, Any]:
    state = {"numpy": rng.bit_generator.state, "torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _restore_rng(state: dict[str, Any]) -> np.random.Generator:
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    rng = np.random.default_rng()
    rng.bit_generator.state = state["numpy"]
    return rng


def _load_last(path: Path) -> dict[str, Any]:
    last = rundir.load_weights(path)
    needed = {"format", "epoch", "config", "model", "optimiser", "scheduler", "rng", "history", "best",
              "epochs_since_best", "finished", "stopped_early"}
    if not isinstance(last, dict) or not needed <= set(last) or last["format"] != LAST_FORMAT:
        raise InputError(f"not a resume state of this version (format {LAST_FORMAT})", path=path)
    return last


def _check_resumable(last: dict[str, Any], train_dict: dict[str, Any], identity: dict[str, Any], path: Path) -> None:
    stored = last["config"]["train"]
    changed = sorted(key for key in set(stored) | set(train_dict)
                     if key not in RUNTIME_FIELDS and stored.get(key) != train_dict.get(key))
    if changed:
        details = ", ".join(f"{key} {stored.get(key)!r} -> {train_dict.get(key)!r}" for key in changed)
        raise InputError(f"cannot resume with other settings ({details}); use the same options or a new --out",
                         path=path)
    if last["config"]["cache"] != identity:
        raise InputError("cannot resume on another cache (dataset, mode, encoder or config hash differ)", path=path)


def _initialise(model: torch.nn.Module, source: Path, log: RunLog) -> None:
    try:
        names = rundir.initialise_from(model, Path(source))
    except (OSError, ValueError, RuntimeError) as error:
        raise InputError(f"cannot initialise from this run ({error})", path=source) from None
    log(f"initialised {len(names)} tensors from {source}")


def _check_cv_cache(cfg: TrainConfig, data: Data) -> dict[str, Any]:
    """The `--from-cv` result, refused before any training when it ran on another cache than `cfg.cache`."""
    result = read_cv(cfg.from_cv)
    if result["cache"] != data.identity:
        raise InputError("this cross-validation ran on another cache (dataset, mode, encoder or config hash differ)",
                         path=cfg.from_cv)
    return result


def _calibration_from_cv(cfg: TrainConfig, data: Data, weights: Path, epoch: int | None) -> dict[str, Any]:
    """calibration.json of a run trained on train and val: the temperature its cross-validation fitted
    on out-of-fold predictions, tied to this run's weights."""
    result = _check_cv_cache(cfg, data)
    record = dict(result["calibration"], fingerprint=sha256_file(weights), fingerprint_file=weights.name,
                  cv=str(cfg.from_cv), epoch=epoch)
    write_json_atomic(weights.parent / CALIBRATION_FILE, record)
    return record


def _calibrate(spec: registry.ModelSpec, model: torch.nn.Module, cfg: TrainConfig, val_set: Any,
               out: Path) -> dict[str, Any]:
    state = torch.load(out / CHECKPOINT_FILE, map_location="cpu", weights_only=True)
    model.load_state_dict(state["state_dict"])
    outputs = rundir.network_predictor(spec, model, cfg.batch_size)(val_set, cfg.horizon_frames)
    record = run_calibration(spec.task, cfg, val_set, outputs, sha256_file(out / CHECKPOINT_FILE),
                             CHECKPOINT_FILE)
    record["epoch"] = int(state["epoch"])
    write_json_atomic(out / CALIBRATION_FILE, record)
    return record


def _validate(task: Any, model: torch.nn.Module, val_set: Any, loss_fn: Any,
              cfg: TrainConfig) -> tuple[float, dict[str, Any]]:
    """(val loss, the task's val metrics) of `model`; NonFinite on a non-finite val loss."""
    val_loss = engine.evaluate_loss(model, val_set, loss_fn, task.inputs, cfg.batch_size, cfg.device)
    if not math.isfinite(val_loss):
        raise engine.NonFinite("validation loss", val_loss, None)
    outputs = engine.predict(model, val_set, task.inputs, task.output_keys, cfg.batch_size)
    return val_loss, task.metrics(cfg, val_set, outputs)


def _quiet(message: str) -> None:
    """The log of a rank other than 0, which writes nothing."""


def _train_network(spec: registry.ModelSpec, cfg: TrainConfig,
                   context: distributed.Context = distributed.SINGLE) -> dict[str, Any]:
    task = spec.task
    out = Path(cfg.out)
    last_path = out / LAST_FILE
    train_dict = cfg.to_dict()
    last = context.from_main(lambda: _load_last(last_path) if cfg.resume and last_path.is_file() else None)
    asked = cfg
    if context.active:
        cfg = dataclasses.replace(cfg, device=context.device(cfg.device), progress=cfg.progress and context.is_main)
    torch.set_num_threads(max(1, cfg.num_threads))
    seed_everything(cfg.seed)
    started = time.perf_counter()
    data = load_data(spec, cfg)
    train_set, val_set = data.train, data.val
    load_seconds = time.perf_counter() - started
    if last is not None:
        _check_resumable(last, train_dict, data.identity, last_path)
    if cfg.from_cv is not None and val_set is None:
        context.from_main(lambda: _check_cv_cache(cfg, data))

    model_cfg = model_config(spec, cfg, data.facts)
    model = rundir.build_network(spec, model_cfg).to(cfg.device)
    model.set_feature_stats(train_set.feature_stats())
    if getattr(model, "wide", None) is not None:
        model.set_summary_stats(*_summary_stats(train_set, cfg.batch_size))
    loss_fn = task.loss(cfg, train_set)
    optimiser = torch.optim.Adam(_parameter_groups(model, cfg.lr), lr=cfg.lr, weight_decay=cfg.weight_decay)
    scheduler = _make_scheduler(optimiser, cfg)
    rng = np.random.default_rng(cfg.seed)
    columns = metric_columns(task.val_columns)
    patience = cfg.patience if cfg.selects_on_val else 0

    main = context.is_main
    if main:
        out.mkdir(parents=True, exist_ok=True)
    log = RunLog(out / LOG_FILE, fresh=last is None) if main else _quiet
    if last is None:
        run_config = run_config_of(asked, model_cfg, data)
        if main:
            for stale in (LAST_FILE, CHECKPOINT_FILE, CALIBRATION_FILE, ESTIMATOR_FILE):
                (out / stale).unlink(missing_ok=True)
            write_json_atomic(out / CONFIG_FILE, run_config)
        history, best, epochs_since_best, finished, stopped_early, first_epoch = [], None, 0, False, False, 1
        held_out = f"{len(val_set)} val" if val_set is not None else "no val (fitted on train and val)"
        log(f"start: seed {cfg.seed}, {len(train_set)} train / {held_out} windows, {cfg.epochs} epochs, "
            f"lr {cfg.lr} ({cfg.lr_schedule}), patience {patience or 'off'}{context.describe()}"
            + (" (resume asked, but no last.pt: started afresh)" if cfg.resume else ""))
        if cfg.init is not None:
            _initialise(model, cfg.init, log)
    else:
        run_config = last["config"]
        if main and (not (out / CONFIG_FILE).is_file() or json.loads((out / CONFIG_FILE).read_text()) != run_config):
            write_json_atomic(out / CONFIG_FILE, run_config)
        model.load_state_dict(last["model"])
        optimiser.load_state_dict(last["optimiser"])
        if scheduler is not None:
            scheduler.load_state_dict(last["scheduler"])
        rng = _restore_rng(last["rng"])
        history, best = list(last["history"]), last["best"]
        epochs_since_best, finished, stopped_early = last["epochs_since_best"], last["finished"], last["stopped_early"]
        first_epoch = int(last["epoch"]) + 1
        if main:
            write_metrics(out / METRICS_FILE, history, columns)
        log(f"resume after epoch {last['epoch']}{context.describe()}" + (" (already finished)" if finished else ""))

    def probe() -> torch.Tensor:  # the loss of the first batch (DDP: which parameters the loss leaves unused)
        batch = train_set.batch(range(min(cfg.batch_size, len(train_set))))
        return loss_fn(model(**task.inputs(batch, cfg.device)), batch)

    network = context.wrap(model, probe)  # what trains; `model` (the same parameters) validates and is saved
    shard = context.shard()
    tensorboard = TensorBoard(out / TENSORBOARD_DIR, log, columns) if main and not finished else None
    slow, pause = (float(os.environ.get(name) or 0) for name in (SLOW_EPOCH_ENV, SLOW_BATCH_ENV))
    epoch = first_epoch - 1
    try:
        final_epoch = first_epoch - 1 if finished else cfg.epochs
        bar = tqdm(range(first_epoch, final_epoch + 1), desc="train", unit="epoch", file=sys.stderr,
                   initial=first_epoch - 1, total=cfg.epochs, disable=not cfg.progress or finished)
        for epoch in bar:
            epoch_start = time.perf_counter()
            lr = float(optimiser.param_groups[0]["lr"])
            context.seed_epoch(cfg.seed, epoch)
            train_loss = engine.train_one_epoch(network, train_set, loss_fn, optimiser, task.inputs, cfg.batch_size,
                                                cfg.device, cfg.grad_clip, rng, pause, shard)
            if val_set is not None:
                val_loss, val = context.from_main(lambda: _validate(task, model, val_set, loss_fn, cfg))
                score = task.score(val)
                improved = best is None or score > tuple(best["score"])
            else:  # fitted on val too: nothing to select on, the last epoch is kept
                val_loss, val, score, improved = None, {}, (float(epoch), 0.0), True
            if improved:
                best, epochs_since_best = {"epoch": epoch, "score": list(score), "val": val}, 0
                if main:
                    rundir.save_torch({"state_dict": model.state_dict(), "config": run_config, "epoch": epoch},
                                      out / CHECKPOINT_FILE)
            else:
                epochs_since_best += 1
            if isinstance(scheduler, torch.optim.lr_scheduler.ReduceLROnPlateau):
                scheduler.step(val_loss if val_loss is not None else train_loss)
            elif scheduler is not None:
                scheduler.step()
            stopped_early = bool(patience) and epochs_since_best >= patience
            finished = stopped_early or epoch == cfg.epochs
            row = {"epoch": epoch, "train_loss": train_loss, "val_loss": val_loss,
                   **{f"val_{name}": val.get(name) for name in task.val_columns}, "lr": lr,
                   "seconds": time.perf_counter() - epoch_start, "best": int(improved)}
            history.append(row)
            if main:
                rundir.save_torch({
                    "format": LAST_FORMAT, "epoch": epoch, "config": run_config, "model": model.state_dict(),
                    "optimiser": optimiser.state_dict(),
                    "scheduler": None if scheduler is None else scheduler.state_dict(),
                    "rng": _rng_state(rng), "history": history, "best": best, "epochs_since_best": epochs_since_best,
                    "finished": finished, "stopped_early": stopped_early,
                }, last_path)
                write_metrics(out / METRICS_FILE, history, columns)
                tensorboard.epoch(row)
            val_text = "-" if val_loss is None else f"{val_loss:.4f}"
            log(f"epoch {epoch}: train loss {train_loss:.4f}, val loss {val_text}, val auc {_fmt(val.get('auc'))}"
                + (" (kept)" if improved else ""))
            bar.set_postfix(loss=f"{train_loss:.3f}", val_auc="-" if val.get("auc") is None else f"{val['auc']:.3f}")
            if slow:
                time.sleep(slow)
            if stopped_early:
                log(f"early stop: no better val score for {epochs_since_best} epochs")
                break
    except engine.NonFinite as problem:
        where = f"epoch {epoch}, batch {problem.batch}" if problem.batch is not None else f"epoch {epoch}"
        kept = (f"kept {LAST_FILE} of epoch {epoch - 1} and {CHECKPOINT_FILE} of epoch {best['epoch']}"
                if best is not None else "no epoch finished, nothing kept")
        if last is None and main and waiting(out):
            kept = "the run the folder held before is put back"
        message = (f"{problem.what} is {problem.value} at {where} (lr {cfg.lr}); training stopped, {kept}; "
                   "train again with a lower --lr")
        log(f"stopped: {message}")
        raise TrainingDiverged(message, path=out) from None
    finally:
        if tensorboard is not None:
            tensorboard.close()

    temperature = None
    if val_set is not None:
        calibration = context.from_main(lambda: _calibrate(spec, model, cfg, val_set, out))
        temperature = calibration["temperature"]
        log(f"done: kept epoch {best['epoch']}; temperature {calibration['temperature']:.4f} fitted on val "
            f"(ECE {_fmt(calibration['ece_before'])} -> {_fmt(calibration['ece_after'])})")
    elif cfg.from_cv is not None:
        calibration = context.from_main(lambda: _calibration_from_cv(cfg, data, out / CHECKPOINT_FILE, best["epoch"]))
        temperature = calibration["temperature"]
        log(f"done: kept the last epoch, {best['epoch']}; temperature {temperature:.4f} from the cross-validation "
            f"{cfg.from_cv}")
    else:
        log(f"done: kept the last epoch, {best['epoch']}; no val held out, so no temperature fitted")
    return {
        "run_dir": str(out),
        "best_epoch": best["epoch"],
        "val": best["val"],
        "history": history,
        "epochs_run": len(history),
        "stopped_early": stopped_early,
        "temperature": temperature,
        "resumed_from": None if last is None else int(last["epoch"]),
        "train_windows": len(train_set),
        "val_windows": 0 if val_set is None else len(val_set),
        "load_seconds": load_seconds,
        "seconds": time.perf_counter() - started,
    }
