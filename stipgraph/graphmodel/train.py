"""A feature cache and a `TrainConfig` -> a run directory: model.pt (the kept epoch), last.pt (the
state to resume from), config.json, metrics.csv, calibration.json, train.log, and TensorBoard event
files under tensorboard/ when the `tensorboard` package is installed.

Windows come from the `train` split of the cache index; the epoch kept is the one with the best
validation AUC of future crossing probabilities (paper protocol: pooled over all window-frames
1..K; benchmark: one label per window), ties and undefined AUCs broken by accuracy_mean. Only
the train and val splits are ever read (`TRAINING_SPLITS`); the test split never is.

Training stops early after `patience` epochs without a better val score; the learning rate
follows a cosine schedule (or halves on a val-loss plateau). Every file is written atomically,
and last.pt, rewritten after every epoch, holds everything the next epoch depends on (weights,
optimiser, scheduler, torch and numpy RNG states, history, best-so-far), so a run killed at any
moment and restarted with `resume` ends bit-for-bit where an uninterrupted run would. A
non-finite loss or gradient stops training with one line naming the epoch and batch; the
checkpoints of the last good epoch stay. After training the temperature of the kept model is
fitted on val (calibration.json).
"""

from __future__ import annotations

import csv
import dataclasses
import importlib.util
import io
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
from torch.nn import functional as F
from tqdm import tqdm

from stipgraph.errors import InputError
from stipgraph.graphmodel import model as model_module
from stipgraph.graphmodel.cache_reader import open_cache
from stipgraph.graphmodel.calibrate import CALIBRATION_FILE
from stipgraph.graphmodel.config import ModelConfig, TrainConfig, aux_loss_weights
from stipgraph.graphmodel.evaluate import (
    CHECKPOINT_FILE,
    CONFIG_FILE,
    build_model,
    cache_identity,
    classical_module,
    fit_run_calibration,
    is_classical,
    model_inputs,
    predict_logits,
    predict_probabilities,
    save_torch_atomic,
    split_metrics,
    split_sample_set,
    write_bytes_atomic,
    write_json_atomic,
)
from stipgraph.graphmodel.samples import TARGET_KEYS, SampleSet

METRICS_FILE = "metrics.csv"
LAST_FILE = "last.pt"
LOG_FILE = "train.log"
TENSORBOARD_DIR = "tensorboard"
METRIC_COLUMNS = ("epoch", "train_loss", "val_loss", "val_auc", "val_accuracy_mean", "val_accuracy_last", "val_f1",
                  "val_ece", "lr", "seconds", "best")
TRAINING_SPLITS = ("train", "val")
"""The only splits training reads; model selection never sees test."""
LR_SCHEDULES = ("cosine", "plateau", "none")
PLATEAU_FACTOR = 0.5
PLATEAU_PATIENCE = 2
OPTION_DEFAULTS: dict[str, Any] = {"patience": 5, "lr_schedule": "cosine", "min_lr": 0.0}
"""Training settings read with getattr(cfg, name, default), so TrainConfig may or may not declare them."""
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


class _NonFinite(Exception):
    def __init__(self, what: str, value: float, batch: int | None):
        super().__init__(what)
        self.what, self.value, self.batch = what, value, batch


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def positive_weight(targets: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Class-balancing pos_weight = negatives / positives of the known targets (1 if undefined)."""
    values = targets[mask] if mask is not None else targets.ravel()
    positives = float((values == 1).sum())
    negatives = float((values == 0).sum())
    return negatives / positives if positives > 0 and negatives > 0 else 1.0


def _masked_bce(logits: torch.Tensor, targets: torch.Tensor, mask: torch.Tensor, pos_weight: torch.Tensor | None):
    losses = F.binary_cross_entropy_with_logits(logits, targets, pos_weight=pos_weight, reduction="none")
    mask = mask.to(losses.dtype)
    return (losses * mask).sum() / mask.sum().clamp(min=1.0)


class WindowLoss:
    """Future + observed_weight * observed + aux_weight * auxiliary BCE; crossing terms class-balanced.

    With `onset_weight` w != 1 the future term is a weighted mean in which each onset window (one
    not crossing at its last observed frame) counts w times: onset is derived from targets, so
    it only weighs the loss and never reaches the model.

    Without `aux_weights` the auxiliary term is one BCE pooled over every known auxiliary target;
    with them it is the sum of per-name BCEs weighted by `config.aux_loss_weights` (total aux_weight).
    """

    def __init__(self, cfg: TrainConfig, train_set: SampleSet):
        observed, observed_mask = train_set.observed_targets()
        self.future_pos = torch.tensor(positive_weight(train_set.future_targets()), device=cfg.device)
        self.observed_pos = torch.tensor(positive_weight(observed, observed_mask), device=cfg.device)
        self.observed_weight = cfg.observed_weight
        self.onset_weight = float(getattr(cfg, "onset_weight", 1.0))
        self.switching_teacher = getattr(cfg, "switching_loss", "mixed") == "teacher"
        self.aux_weight = cfg.aux_weight
        relative = getattr(cfg, "aux_weights", None)
        self.aux_name_weights = None if relative is None else aux_loss_weights(cfg.aux_weight, relative)

    def _teacher_loss(self, out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Switching head trained branch by branch: the start branch on windows not crossing at the
        last observed frame, the stay branch on those crossing, the now logit on that frame's label
        (windows whose last label is unknown train neither branch)."""
        future = batch["future"]
        started, stayed = model_module.switching_branch_logits(out["hazard_logits"][:, : future.shape[1]])
        last, known = batch["observed"][:, -1], batch["observed_mask"][:, -1]  # (B,)
        onset = (known & (last == 0))[:, None].expand_as(future)
        crossing = (known & (last == 1))[:, None].expand_as(future)
        loss = _masked_bce(started, future, onset, self.future_pos) + _masked_bce(stayed, future, crossing, None)
        return loss + _masked_bce(out["now_logits"].squeeze(-1), last, known, self.observed_pos)

    def __call__(self, out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> torch.Tensor:
        batch = {key: batch[key].to(self.future_pos.device) for key in TARGET_KEYS}
        future = batch["future"]
        logits = out["future_logits"][:, : future.shape[1]]
        if self.switching_teacher and "hazard_logits" in out:
            loss = self._teacher_loss(out, batch)
        elif self.onset_weight == 1.0:
            loss = F.binary_cross_entropy_with_logits(logits, future, pos_weight=self.future_pos)
        else:  # onset windows (not crossing at the last observed frame) weigh more; a target used as a weight only
            per_window = torch.where(batch["onset"], self.onset_weight, 1.0).to(logits.dtype)  # (B,)
            elements = F.binary_cross_entropy_with_logits(logits, future, pos_weight=self.future_pos, reduction="none")
            loss = (elements * per_window[:, None]).sum() / (per_window.sum() * future.shape[1])
        if self.observed_weight:
            loss = loss + self.observed_weight * _masked_bce(out["observed_logits"], batch["observed"],
                                                             batch["observed_mask"], self.observed_pos)
        if self.aux_name_weights is not None:
            for column, weight in enumerate(self.aux_name_weights):
                if weight:
                    loss = loss + weight * _masked_bce(out["aux_logits"][..., column], batch["aux"][..., column],
                                                       batch["aux_mask"][..., column], None)
        elif self.aux_weight:
            loss = loss + self.aux_weight * _masked_bce(out["aux_logits"], batch["aux"], batch["aux_mask"], None)
        return loss


def train_one_epoch(model, train_set: SampleSet, loss_fn: WindowLoss, optimiser, cfg: TrainConfig,
                    rng: np.random.Generator, pause: float = 0.0) -> float:
    """One pass over shuffled training windows; returns the mean batch loss.

    Raises `_NonFinite` (batch numbers from 1) before a step on a non-finite loss or gradient norm.
    `pause` seconds of sleep follow every step (the SLOW_BATCH_ENV test hook).
    """
    model.train()
    total, batches = 0.0, 0
    for number, batch in enumerate(train_set.batches(cfg.batch_size, shuffle=True, rng=rng), 1):
        optimiser.zero_grad()
        loss = loss_fn(model(**model_inputs(batch, cfg.device)), batch)
        value = loss.item()
        if not math.isfinite(value):
            raise _NonFinite("training loss", value, number)
        loss.backward()
        if cfg.grad_clip:
            norm = float(torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip))
            if not math.isfinite(norm):
                raise _NonFinite("gradient norm", norm, number)
        optimiser.step()
        if pause:
            time.sleep(pause)
        total += value
        batches += 1
    return total / max(batches, 1)


@torch.inference_mode()
def evaluate_loss(model, samples, loss_fn, batch_size: int, device: str, inputs=model_inputs) -> float:
    """Mean loss over a split, weighted by batch size; `inputs(batch, device)` picks the model's inputs."""
    model.eval()
    total = 0.0
    for batch in samples.batches(batch_size):
        total += loss_fn(model(**inputs(batch, device)), batch).item() * len(batch["index"])
    return total / max(len(samples), 1)


def _score(metrics: dict[str, Any]) -> tuple[float, float]:
    auc = metrics.get("auc")
    accuracy = metrics.get("accuracy_mean") or 0.0
    return (-1.0 if auc is None else float(auc), float(accuracy))


def _fmt(value: Any) -> Any:
    return "" if value is None else (f"{value:.6f}" if isinstance(value, float) else value)


def training_options(cfg: TrainConfig) -> dict[str, Any]:
    """The optional training settings of `cfg` (OPTION_DEFAULTS for those it does not declare), checked."""
    options = {name: getattr(cfg, name, default) for name, default in OPTION_DEFAULTS.items()}
    patience = options["patience"]
    if patience is None:
        options["patience"] = patience = 0
    if isinstance(patience, bool) or not isinstance(patience, int) or patience < 0:
        raise InputError(f"patience must be a whole number of epochs >= 0 (0: no early stopping), not {patience!r}")
    if options["lr_schedule"] not in LR_SCHEDULES:
        raise InputError(f"lr_schedule must be one of {', '.join(LR_SCHEDULES)}, not {options['lr_schedule']!r}")
    if not 0.0 <= float(options["min_lr"]) <= float(cfg.lr):
        raise InputError(f"min_lr must be in 0..lr ({cfg.lr}), not {options['min_lr']!r}")
    if not float(cfg.lr) > 0 or not math.isfinite(float(cfg.lr)):
        raise InputError(f"lr must be a positive number, not {cfg.lr!r}")
    return options


def model_config_for(cfg: TrainConfig, identity: dict[str, Any], n_object_classes: int = 0) -> ModelConfig:
    """The ModelConfig of a training run: `ModelConfig.from_train` where it exists, else every
    ModelConfig field TrainConfig shares, plus the cache's dims."""
    from_train = getattr(ModelConfig, "from_train", None)
    if from_train is not None:
        try:
            return from_train(cfg, identity, n_object_classes=n_object_classes)
        except ValueError as error:
            raise InputError(str(error)) from None
    shared = {f.name for f in dataclasses.fields(ModelConfig)} & {f.name for f in dataclasses.fields(cfg)}
    kwargs = {name: getattr(cfg, name) for name in shared}
    kwargs.update(pedestrian_dim=identity["pedestrian_dim"], context_dim=identity["context_dim"],
                  object_dim=identity["object_dim"])
    return ModelConfig(**kwargs)


def _make_scheduler(optimiser, options: dict[str, Any], epochs: int):
    if options["lr_schedule"] == "cosine":
        return torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, T_max=epochs, eta_min=float(options["min_lr"]))
    if options["lr_schedule"] == "plateau":
        return torch.optim.lr_scheduler.ReduceLROnPlateau(optimiser, mode="min", factor=PLATEAU_FACTOR,
                                                          patience=PLATEAU_PATIENCE, min_lr=float(options["min_lr"]))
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


class _RunLog:
    """train.log: one timestamped line per event, appended and flushed at once."""

    def __init__(self, path: Path, fresh: bool):
        self.path = path
        if fresh:
            path.write_text("")

    def __call__(self, message: str) -> None:
        with open(self.path, "a") as handle:
            handle.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {message}\n")


class _TensorBoard:
    """Per-epoch scalars to RUN/tensorboard when `tensorboard` is importable; otherwise nothing."""

    def __init__(self, folder: Path, log: _RunLog):
        self.writer = None
        if importlib.util.find_spec("tensorboard") is None:
            log("tensorboard is not installed; no TensorBoard event files (metrics.csv has every epoch)")
            return
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(log_dir=str(folder))

    def epoch(self, row: dict[str, Any]) -> None:
        if self.writer is None:
            return
        for key in METRIC_COLUMNS:
            if key not in ("epoch", "best") and isinstance(row.get(key), (int, float)):
                group = "val" if key.startswith("val_") else "train"
                self.writer.add_scalar(f"{group}/{key.removeprefix('val_')}", row[key], row["epoch"])
        self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def _write_metrics(path: Path, history: list[dict[str, Any]]) -> None:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(METRIC_COLUMNS)
    for row in history:
        writer.writerow([_fmt(row.get(column)) for column in METRIC_COLUMNS])
    write_bytes_atomic(path, buffer.getvalue().encode())


def _load_last(path: Path) -> dict[str, Any]:
    try:
        last = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many types for a corrupt or foreign file
        raise InputError(f"not a readable resume state ({type(error).__name__}: {error})", path=path) from None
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


def split_samples(cache, cfg: TrainConfig, split: str, stride_frames: int | None = None) -> SampleSet:
    """The protocol windows of one split of an open cache as a SampleSet (`stride_frames`: the
    paper windows' stride, default the run's); no window at all is an InputError."""
    return split_sample_set(cache, split, cfg.protocol, cfg.obs_frames, cfg.horizon_frames, cfg.subset,
                            cfg.stride_frames if stride_frames is None else stride_frames, cfg.resident_mb, cfg.cache)


def _load_sets(cfg: TrainConfig) -> tuple[SampleSet, SampleSet, dict[str, Any], float]:
    with open_cache(cfg.cache) as cache:
        sets = {split: split_samples(cache, cfg, split) for split in TRAINING_SPLITS}
        return sets["train"], sets["val"], cache_identity(cache), float(cache.fps)


def _initialise(model: torch.nn.Module, source: Path, log: _RunLog) -> None:
    initialise_from = getattr(model_module, "initialise_from", None)
    if initialise_from is None:
        raise InputError("init needs stipgraph.graphmodel.model.initialise_from, which this version lacks")
    try:
        names = initialise_from(model, Path(source))
    except (OSError, ValueError, RuntimeError) as error:
        raise InputError(f"cannot initialise from this run ({error})", path=source) from None
    log(f"initialised {len(names)} tensors from {source}")


def _calibrate(model: torch.nn.Module, cfg: TrainConfig, val_set: SampleSet, out: Path) -> dict[str, Any]:
    state = torch.load(out / CHECKPOINT_FILE, map_location="cpu", weights_only=True)
    model.load_state_dict(state["state_dict"])
    record = fit_run_calibration(lambda samples, horizon: predict_logits(model, samples, cfg.batch_size, horizon),
                                 val_set, cfg.protocol, cfg.subset, cfg.horizon_frames, out / CHECKPOINT_FILE)
    record["epoch"] = int(state["epoch"])
    write_json_atomic(out / CALIBRATION_FILE, record)
    return record


def _run_classical(cfg: TrainConfig) -> dict[str, Any]:
    Path(cfg.out, CALIBRATION_FILE).unlink(missing_ok=True)
    return classical_module().run_classical(cfg)


def run(cfg: TrainConfig, resume: bool | None = None) -> dict[str, Any]:
    """Train on the train split, keep the best epoch on val; returns the run summary.

    `resume` (default: `cfg.resume` if declared, else False) continues from RUN/last.pt; without a
    last.pt it starts afresh. A fresh start removes the previous run's checkpoints.
    """
    if is_classical(cfg.model):
        return _run_classical(cfg)
    resume = bool(getattr(cfg, "resume", False)) if resume is None else bool(resume)
    options = training_options(cfg)
    try:
        cfg = cfg.resolved()
    except ValueError as error:
        raise InputError(str(error)) from None
    out = Path(cfg.out)
    last_path = out / LAST_FILE
    train_dict = {**cfg.to_dict(), **options}
    last = _load_last(last_path) if resume and last_path.is_file() else None
    torch.set_num_threads(max(1, cfg.num_threads))
    seed_everything(cfg.seed)
    started = time.perf_counter()
    train_set, val_set, identity, fps = _load_sets(cfg)
    load_seconds = time.perf_counter() - started
    if last is not None:
        _check_resumable(last, train_dict, identity, last_path)

    model_cfg = model_config_for(cfg, identity, int(getattr(train_set, "n_object_classes", 0)))
    model = build_model(model_cfg).to(cfg.device)
    model.set_feature_stats(train_set.feature_stats())
    loss_fn = WindowLoss(cfg, train_set)
    optimiser = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    scheduler = _make_scheduler(optimiser, options, cfg.epochs)
    rng = np.random.default_rng(cfg.seed)

    out.mkdir(parents=True, exist_ok=True)
    log = _RunLog(out / LOG_FILE, fresh=last is None)
    if last is None:
        for stale in (LAST_FILE, CHECKPOINT_FILE, CALIBRATION_FILE):
            (out / stale).unlink(missing_ok=True)
        run_config = {
            "train": train_dict,
            "model": model_cfg.to_dict(),
            "cache": identity,
            "max_objects": int(train_set.max_objects),
            "fps": fps,
            "train_windows": len(train_set),
            "val_windows": len(val_set),
        }
        write_json_atomic(out / CONFIG_FILE, run_config)
        history, best, epochs_since_best, finished, stopped_early, first_epoch = [], None, 0, False, False, 1
        log(f"start: seed {cfg.seed}, {len(train_set)} train / {len(val_set)} val windows, {cfg.epochs} epochs, "
            f"lr {cfg.lr} ({options['lr_schedule']}), patience {options['patience'] or 'off'}"
            + (" (resume asked, but no last.pt: started afresh)" if resume else ""))
        if getattr(cfg, "init", None) is not None:
            _initialise(model, cfg.init, log)
    else:
        run_config = last["config"]
        if not (out / CONFIG_FILE).is_file() or json.loads((out / CONFIG_FILE).read_text()) != run_config:
            write_json_atomic(out / CONFIG_FILE, run_config)
        model.load_state_dict(last["model"])
        optimiser.load_state_dict(last["optimiser"])
        if scheduler is not None:
            scheduler.load_state_dict(last["scheduler"])
        rng = _restore_rng(last["rng"])
        history, best = list(last["history"]), last["best"]
        epochs_since_best, finished, stopped_early = last["epochs_since_best"], last["finished"], last["stopped_early"]
        first_epoch = int(last["epoch"]) + 1
        _write_metrics(out / METRICS_FILE, history)
        log(f"resume after epoch {last['epoch']}" + (" (already finished)" if finished else ""))

    tensorboard = _TensorBoard(out / TENSORBOARD_DIR, log) if not finished else None
    slow, pause = (float(os.environ.get(name) or 0) for name in (SLOW_EPOCH_ENV, SLOW_BATCH_ENV))
    epoch = first_epoch - 1
    try:
        final_epoch = first_epoch - 1 if finished else cfg.epochs
        bar = tqdm(range(first_epoch, final_epoch + 1), desc="train", unit="epoch", file=sys.stderr,
                   initial=first_epoch - 1, total=cfg.epochs, disable=not cfg.progress or finished)
        for epoch in bar:
            epoch_start = time.perf_counter()
            lr = float(optimiser.param_groups[0]["lr"])
            train_loss = train_one_epoch(model, train_set, loss_fn, optimiser, cfg, rng, pause)
            val_loss = evaluate_loss(model, val_set, loss_fn, cfg.batch_size, cfg.device)
            if not math.isfinite(val_loss):
                raise _NonFinite("validation loss", val_loss, None)
            val = split_metrics(cfg.protocol, val_set, predict_probabilities(model, val_set, cfg.batch_size))
            score = _score(val)
            improved = best is None or score > tuple(best["score"])
            if improved:
                best, epochs_since_best = {"epoch": epoch, "score": list(score), "val": val}, 0
                save_torch_atomic({"state_dict": model.state_dict(), "config": run_config, "epoch": epoch},
                                  out / CHECKPOINT_FILE)
            else:
                epochs_since_best += 1
            if isinstance(scheduler, torch.optim.lr_scheduler.ReduceLROnPlateau):
                scheduler.step(val_loss)
            elif scheduler is not None:
                scheduler.step()
            stopped_early = bool(options["patience"]) and epochs_since_best >= options["patience"]
            finished = stopped_early or epoch == cfg.epochs
            row = {"epoch": epoch, "train_loss": train_loss, "val_loss": val_loss, "val_auc": val["auc"],
                   "val_accuracy_mean": val["accuracy_mean"], "val_accuracy_last": val["accuracy_last"],
                   "val_f1": val["f1"], "val_ece": val["ece"], "lr": lr,
                   "seconds": time.perf_counter() - epoch_start, "best": int(improved)}
            history.append(row)
            save_torch_atomic({
                "format": LAST_FORMAT, "epoch": epoch, "config": run_config, "model": model.state_dict(),
                "optimiser": optimiser.state_dict(),
                "scheduler": None if scheduler is None else scheduler.state_dict(),
                "rng": _rng_state(rng), "history": history, "best": best, "epochs_since_best": epochs_since_best,
                "finished": finished, "stopped_early": stopped_early,
            }, last_path)
            _write_metrics(out / METRICS_FILE, history)
            tensorboard.epoch(row)
            log(f"epoch {epoch}: train loss {train_loss:.4f}, val loss {val_loss:.4f}, val auc {_fmt(val['auc'])}"
                + (" (kept)" if improved else ""))
            bar.set_postfix(loss=f"{train_loss:.3f}", val_auc="-" if val["auc"] is None else f"{val['auc']:.3f}")
            if slow:
                time.sleep(slow)
            if stopped_early:
                log(f"early stop: no better val score for {epochs_since_best} epochs")
                break
    except _NonFinite as problem:
        where = f"epoch {epoch}, batch {problem.batch}" if problem.batch is not None else f"epoch {epoch}"
        kept = (f"kept {LAST_FILE} of epoch {epoch - 1} and {CHECKPOINT_FILE} of epoch {best['epoch']}"
                if best is not None else "no epoch finished, nothing kept")
        message = (f"{problem.what} is {problem.value} at {where} (lr {cfg.lr}); training stopped, {kept}; "
                   "train again with a lower --lr")
        log(f"stopped: {message}")
        raise TrainingDiverged(message, path=out) from None
    finally:
        if tensorboard is not None:
            tensorboard.close()

    calibration = _calibrate(model, cfg, val_set, out)
    log(f"done: kept epoch {best['epoch']}; temperature {calibration['temperature']:.4f} fitted on val "
        f"(ECE {_fmt(calibration['ece_before'])} -> {_fmt(calibration['ece_after'])})")
    return {
        "run_dir": str(out),
        "best_epoch": best["epoch"],
        "val": best["val"],
        "history": history,
        "epochs_run": len(history),
        "stopped_early": stopped_early,
        "temperature": calibration["temperature"],
        "resumed_from": None if last is None else int(last["epoch"]),
        "train_windows": len(train_set),
        "val_windows": len(val_set),
        "load_seconds": load_seconds,
        "seconds": time.perf_counter() - started,
    }
