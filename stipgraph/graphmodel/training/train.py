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
from stipgraph.graphmodel.training.resume import ResumeState, restore_rng, rng_state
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


def run(cfg: TrainConfig, pauses: Pauses | None = None) -> dict[str, Any]:
    """Train (or fit) the model of `cfg`; returns the run summary. `cfg.resume` continues from
    RUN/last.pt (without a last.pt it starts afresh); a fresh start replaces the previous run's files
    once it finishes, and puts them back if it fails. `pauses`: test hooks (None: from the environment)."""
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
        return _train_network(spec, cfg, context, pauses)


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


@dataclasses.dataclass(frozen=True)
class Pauses:
    """Test hooks: seconds to sleep after each finished epoch (its files written) and after each optimiser step,
    so a test can kill training between two epochs or inside one. Read once, where a run starts."""

    epoch: float = 0.0
    batch: float = 0.0

    @classmethod
    def from_environment(cls) -> Pauses:
        """`SLOW_EPOCH_ENV` and `SLOW_BATCH_ENV` (unset: no pause), which a test sets for a training subprocess."""
        return cls(*(float(os.environ.get(name) or 0) for name in (SLOW_EPOCH_ENV, SLOW_BATCH_ENV)))


@dataclasses.dataclass
class _Trainer:
    """What one network run trains with: the settings, the data, the network and its optimiser, the run's files."""

    spec: registry.ModelSpec
    cfg: TrainConfig
    context: distributed.Context
    data: Data
    model_cfg: Any
    model: torch.nn.Module
    loss_fn: Any
    optimiser: torch.optim.Optimizer
    scheduler: Any
    rng: np.random.Generator
    started: float
    load_seconds: float

    @property
    def out(self) -> Path:
        return Path(self.cfg.out)

    @property
    def main(self) -> bool:
        return self.context.is_main

    @property
    def patience(self) -> int:
        """Epochs without a better val score before an early stop; 0 (never) when val is fitted on too."""
        return self.cfg.patience if self.cfg.selects_on_val else 0


@dataclasses.dataclass
class _Progress:
    """Where a run stands between epochs: the bookkeeping last.pt carries beside the weights."""

    run_config: dict[str, Any]
    history: list[dict[str, Any]]
    best: dict[str, Any] | None
    epochs_since_best: int
    finished: bool
    stopped_early: bool
    first_epoch: int
    resumed_from: int | None


def _set_up(spec: registry.ModelSpec, cfg: TrainConfig, context: distributed.Context, last: ResumeState | None,
            asked: TrainConfig) -> _Trainer:
    """Seed, read the data, refuse a resume of other settings (or a `--from-cv` of another cache), build the
    network with the train split's statistics, its loss and optimiser."""
    torch.set_num_threads(max(1, cfg.num_threads))
    seed_everything(cfg.seed)
    started = time.perf_counter()
    data = load_data(spec, cfg)
    load_seconds = time.perf_counter() - started
    if last is not None:
        last.check_resumable(asked.to_dict(), data.identity, Path(cfg.out) / LAST_FILE, type(asked))
    if cfg.from_cv is not None and data.val is None:
        context.from_main(lambda: _check_cv_cache(cfg, data))
    model_cfg = model_config(spec, cfg, data.facts)
    model = rundir.build_network(spec, model_cfg).to(cfg.device)
    model.set_feature_stats(data.train.feature_stats())
    if getattr(model, "wide", None) is not None:
        model.set_summary_stats(*_summary_stats(data.train, cfg.batch_size))
    loss_fn = spec.task.loss(cfg, data.train)
    optimiser = torch.optim.Adam(_parameter_groups(model, cfg.lr), lr=cfg.lr, weight_decay=cfg.weight_decay)
    scheduler = _make_scheduler(optimiser, cfg)
    return _Trainer(spec, cfg, context, data, model_cfg, model, loss_fn, optimiser, scheduler,
                    np.random.default_rng(cfg.seed), started, load_seconds)


def _start_fresh(run: _Trainer, asked: TrainConfig, log: Any) -> _Progress:
    """A new run: config.json written, the files of an earlier run in the folder cleared, `--init` applied."""
    cfg, out, train_set, val_set = run.cfg, run.out, run.data.train, run.data.val
    run_config = run_config_of(asked, run.model_cfg, run.data)
    if run.main:
        for stale in (LAST_FILE, CHECKPOINT_FILE, CALIBRATION_FILE, ESTIMATOR_FILE):
            (out / stale).unlink(missing_ok=True)
        write_json_atomic(out / CONFIG_FILE, run_config)
    held_out = f"{len(val_set)} val" if val_set is not None else "no val (fitted on train and val)"
    log(f"start: seed {cfg.seed}, {len(train_set)} train / {held_out} windows, {cfg.epochs} epochs, "
        f"lr {cfg.lr} ({cfg.lr_schedule}), patience {run.patience or 'off'}{run.context.describe()}"
        + (" (resume asked, but no last.pt: started afresh)" if cfg.resume else ""))
    if cfg.init is not None:
        _initialise(run.model, cfg.init, log)
    return _Progress(run_config, [], None, 0, False, False, 1, None)


def _resume(run: _Trainer, last: ResumeState, columns: list[str], log: Any) -> _Progress:
    """An interrupted run: weights, optimiser, scheduler and random states as last.pt left them."""
    out = run.out
    if run.main and (not (out / CONFIG_FILE).is_file() or json.loads((out / CONFIG_FILE).read_text()) != last.config):
        write_json_atomic(out / CONFIG_FILE, last.config)
    run.model.load_state_dict(last.model)
    run.optimiser.load_state_dict(last.optimiser)
    if run.scheduler is not None:
        run.scheduler.load_state_dict(last.scheduler)
    run.rng = restore_rng(last.rng)
    if run.main:
        write_metrics(out / METRICS_FILE, last.history, columns)
    log(f"resume after epoch {last.epoch}{run.context.describe()}" + (" (already finished)" if last.finished else ""))
    return _Progress(last.config, list(last.history), last.best, last.epochs_since_best, last.finished,
                     last.stopped_early, int(last.epoch) + 1, int(last.epoch))


def _run_epoch(run: _Trainer, progress: _Progress, epoch: int, network: torch.nn.Module, shard: Any,
               pauses: Pauses) -> tuple[dict[str, Any], dict[str, Any]]:
    """Train one epoch, validate, keep the model if it is the best so far, step the schedule; the metrics row
    and the val metrics."""
    cfg, task, val_set = run.cfg, run.spec.task, run.data.val
    epoch_start = time.perf_counter()
    lr = float(run.optimiser.param_groups[0]["lr"])
    run.context.seed_epoch(cfg.seed, epoch)
    train_loss = engine.train_one_epoch(network, run.data.train, run.loss_fn, run.optimiser, task.inputs,
                                        cfg.batch_size, cfg.device, cfg.grad_clip, run.rng, pauses.batch, shard)
    if val_set is not None:
        val_loss, val = run.context.from_main(lambda: _validate(task, run.model, val_set, run.loss_fn, cfg))
        score = task.score(val)
        improved = progress.best is None or score > tuple(progress.best["score"])
    else:  # fitted on val too: nothing to select on, the last epoch is kept
        val_loss, val, score, improved = None, {}, (float(epoch), 0.0), True
    if improved:
        progress.best, progress.epochs_since_best = {"epoch": epoch, "score": list(score), "val": val}, 0
        if run.main:
            rundir.save_torch({"state_dict": run.model.state_dict(), "config": progress.run_config, "epoch": epoch},
                              run.out / CHECKPOINT_FILE)
    else:
        progress.epochs_since_best += 1
    if isinstance(run.scheduler, torch.optim.lr_scheduler.ReduceLROnPlateau):
        run.scheduler.step(val_loss if val_loss is not None else train_loss)
    elif run.scheduler is not None:
        run.scheduler.step()
    progress.stopped_early = bool(run.patience) and progress.epochs_since_best >= run.patience
    progress.finished = progress.stopped_early or epoch == cfg.epochs
    row = {"epoch": epoch, "train_loss": train_loss, "val_loss": val_loss,
           **{f"val_{name}": val.get(name) for name in task.val_columns}, "lr": lr,
           "seconds": time.perf_counter() - epoch_start, "best": int(improved)}
    return row, val


def _save_epoch(run: _Trainer, progress: _Progress, row: dict[str, Any], columns: list[str],
                tensorboard: TensorBoard | None) -> None:
    """After an epoch, rank 0 writes last.pt (what the next epoch depends on), metrics.csv and TensorBoard."""
    progress.history.append(row)
    if not run.main:
        return
    ResumeState(epoch=row["epoch"], config=progress.run_config, model=run.model.state_dict(),
                optimiser=run.optimiser.state_dict(),
                scheduler=None if run.scheduler is None else run.scheduler.state_dict(), rng=rng_state(run.rng),
                history=progress.history, best=progress.best, epochs_since_best=progress.epochs_since_best,
                finished=progress.finished, stopped_early=progress.stopped_early).save(run.out / LAST_FILE)
    write_metrics(run.out / METRICS_FILE, progress.history, columns)
    tensorboard.epoch(row)


def _epochs(run: _Trainer, progress: _Progress, columns: list[str], log: Any, pauses: Pauses) -> None:
    """The epoch loop from where `progress` stands to the last epoch or an early stop, with its progress bar."""
    cfg, model, train_set, loss_fn, task = run.cfg, run.model, run.data.train, run.loss_fn, run.spec.task

    def probe() -> torch.Tensor:  # the loss of the first batch (DDP: which parameters the loss leaves unused)
        batch = train_set.batch(range(min(cfg.batch_size, len(train_set))))
        return loss_fn(model(**task.inputs(batch, cfg.device)), batch)

    network = run.context.wrap(model, probe)  # what trains; `model` (the same parameters) validates and is saved
    shard = run.context.shard()
    first = progress.first_epoch
    tensorboard = TensorBoard(run.out / TENSORBOARD_DIR, log, columns) if run.main and not progress.finished else None
    epoch = first - 1
    try:
        bar = tqdm(range(first, (first - 1 if progress.finished else cfg.epochs) + 1), desc="train", unit="epoch",
                   file=sys.stderr, initial=first - 1, total=cfg.epochs, disable=not cfg.progress or progress.finished)
        for epoch in bar:
            row, val = _run_epoch(run, progress, epoch, network, shard, pauses)
            _save_epoch(run, progress, row, columns, tensorboard)
            val_text = "-" if row["val_loss"] is None else f"{row['val_loss']:.4f}"
            val_auc = val.get("auc")
            log(f"epoch {epoch}: train loss {row['train_loss']:.4f}, val loss {val_text}, val auc {_fmt(val_auc)}"
                + (" (kept)" if row["best"] else ""))
            bar.set_postfix(loss=f"{row['train_loss']:.3f}", val_auc="-" if val_auc is None else f"{val_auc:.3f}")
            if pauses.epoch:
                time.sleep(pauses.epoch)
            if progress.stopped_early:
                log(f"early stop: no better val score for {progress.epochs_since_best} epochs")
                break
    except engine.NonFinite as problem:
        message = _diverged(run, progress, problem, epoch)
        log(f"stopped: {message}")
        raise TrainingDiverged(message, path=run.out) from None
    finally:
        if tensorboard is not None:
            tensorboard.close()


def _diverged(run: _Trainer, progress: _Progress, problem: engine.NonFinite, epoch: int) -> str:
    """The one line of a non-finite loss or gradient: where, what is kept (or put back), what to do."""
    where = f"epoch {epoch}, batch {problem.batch}" if problem.batch is not None else f"epoch {epoch}"
    best = progress.best
    kept = (f"kept {LAST_FILE} of epoch {epoch - 1} and {CHECKPOINT_FILE} of epoch {best['epoch']}"
            if best is not None else "no epoch finished, nothing kept")
    if progress.resumed_from is None and run.main and waiting(run.out):
        kept = "the run the folder held before is put back"
    return (f"{problem.what} is {problem.value} at {where} (lr {run.cfg.lr}); training stopped, {kept}; "
            "train again with a lower --lr")


def _finish(run: _Trainer, progress: _Progress, log: Any) -> dict[str, Any]:
    """Calibrate the kept model (on val, or by the cross-validation's temperature) and summarise the run."""
    cfg, out, val_set, best = run.cfg, run.out, run.data.val, progress.best
    temperature = None
    if val_set is not None:
        calibration = run.context.from_main(lambda: _calibrate(run.spec, run.model, cfg, val_set, out))
        temperature = calibration["temperature"]
        log(f"done: kept epoch {best['epoch']}; temperature {calibration['temperature']:.4f} fitted on val "
            f"(ECE {_fmt(calibration['ece_before'])} -> {_fmt(calibration['ece_after'])})")
    elif cfg.from_cv is not None:
        calibration = run.context.from_main(
            lambda: _calibration_from_cv(cfg, run.data, out / CHECKPOINT_FILE, best["epoch"]))
        temperature = calibration["temperature"]
        log(f"done: kept the last epoch, {best['epoch']}; temperature {temperature:.4f} from the cross-validation "
            f"{cfg.from_cv}")
    else:
        log(f"done: kept the last epoch, {best['epoch']}; no val held out, so no temperature fitted")
    return {
        "run_dir": str(out),
        "best_epoch": best["epoch"],
        "val": best["val"],
        "history": progress.history,
        "epochs_run": len(progress.history),
        "stopped_early": progress.stopped_early,
        "temperature": temperature,
        "resumed_from": progress.resumed_from,
        "train_windows": len(run.data.train),
        "val_windows": 0 if val_set is None else len(val_set),
        "load_seconds": run.load_seconds,
        "seconds": time.perf_counter() - run.started,
    }


def _train_network(spec: registry.ModelSpec, cfg: TrainConfig, context: distributed.Context = distributed.SINGLE,
                   pauses: Pauses | None = None) -> dict[str, Any]:
    """Train a network: set up, start afresh or resume from last.pt, run the epochs, calibrate, summarise."""
    pauses = Pauses.from_environment() if pauses is None else pauses
    last_path = Path(cfg.out) / LAST_FILE
    last = context.from_main(lambda: ResumeState.load(last_path) if cfg.resume and last_path.is_file() else None)
    asked = cfg
    if context.active:
        cfg = dataclasses.replace(cfg, device=context.device(cfg.device), progress=cfg.progress and context.is_main)
    run = _set_up(spec, cfg, context, last, asked)
    columns = metric_columns(spec.task.val_columns)
    if run.main:
        run.out.mkdir(parents=True, exist_ok=True)
    log = RunLog(run.out / LOG_FILE, fresh=last is None) if run.main else _quiet
    progress = _start_fresh(run, asked, log) if last is None else _resume(run, last, columns, log)
    _epochs(run, progress, columns, log, pauses)
    return _finish(run, progress, log)
