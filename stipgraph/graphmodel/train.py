"""A feature cache and a `TrainConfig` -> a run directory: model.pt, config.json, metrics.csv.

Windows come from the `train` split of the cache index; the epoch kept is the one with the best
validation AUC of future crossing probabilities (paper protocol: pooled over all window-frames
1..K; benchmark: one label per window), ties and undefined AUCs broken by accuracy_mean. The
test split is never read.
"""

from __future__ import annotations

import csv
import json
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
from stipgraph.graphmodel.cache_reader import open_cache
from stipgraph.graphmodel.config import ModelConfig, TrainConfig
from stipgraph.graphmodel.evaluate import (
    CHECKPOINT_FILE,
    CONFIG_FILE,
    cache_identity,
    cache_max_objects,
    model_inputs,
    predict_probabilities,
    split_metrics,
    split_windows,
)
from stipgraph.graphmodel.model import GraphIntentModel
from stipgraph.graphmodel.samples import TARGET_KEYS, SampleSet

METRICS_FILE = "metrics.csv"
METRIC_COLUMNS = ("epoch", "train_loss", "val_loss", "val_auc", "val_accuracy_mean", "val_accuracy_last", "val_f1",
                  "val_ece", "seconds", "best")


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
    """Future + observed_weight * observed + aux_weight * auxiliary BCE; crossing terms class-balanced."""

    def __init__(self, cfg: TrainConfig, train_set: SampleSet):
        observed, observed_mask = train_set.observed_targets()
        self.future_pos = torch.tensor(positive_weight(train_set.future_targets()), device=cfg.device)
        self.observed_pos = torch.tensor(positive_weight(observed, observed_mask), device=cfg.device)
        self.observed_weight = cfg.observed_weight
        self.aux_weight = cfg.aux_weight

    def __call__(self, out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> torch.Tensor:
        batch = {key: batch[key].to(self.future_pos.device) for key in TARGET_KEYS}
        future = batch["future"]
        loss = F.binary_cross_entropy_with_logits(out["future_logits"][:, : future.shape[1]], future,
                                                  pos_weight=self.future_pos)
        if self.observed_weight:
            loss = loss + self.observed_weight * _masked_bce(out["observed_logits"], batch["observed"],
                                                             batch["observed_mask"], self.observed_pos)
        if self.aux_weight:
            loss = loss + self.aux_weight * _masked_bce(out["aux_logits"], batch["aux"], batch["aux_mask"], None)
        return loss


def train_one_epoch(model, train_set: SampleSet, loss_fn: WindowLoss, optimiser, cfg: TrainConfig,
                    rng: np.random.Generator) -> float:
    """One pass over shuffled training windows; returns the mean batch loss."""
    model.train()
    total, batches = 0.0, 0
    for batch in train_set.batches(cfg.batch_size, shuffle=True, rng=rng):
        optimiser.zero_grad()
        loss = loss_fn(model(**model_inputs(batch, cfg.device)), batch)
        loss.backward()
        if cfg.grad_clip:
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        optimiser.step()
        total += loss.item()
        batches += 1
    return total / max(batches, 1)


@torch.inference_mode()
def evaluate_loss(model, samples: SampleSet, loss_fn: WindowLoss, batch_size: int, device: str) -> float:
    """Mean loss over a split, weighted by batch size."""
    model.eval()
    total = 0.0
    for batch in samples.batches(batch_size):
        total += loss_fn(model(**model_inputs(batch, device)), batch).item() * len(batch["index"])
    return total / max(len(samples), 1)


def _score(metrics: dict[str, Any]) -> tuple[float, float]:
    auc = metrics.get("auc")
    accuracy = metrics.get("accuracy_mean") or 0.0
    return (-1.0 if auc is None else float(auc), float(accuracy))


def _save_atomic(obj: Any, path: Path) -> None:
    temporary = path.with_name(f".{path.name}.tmp")
    torch.save(obj, temporary)
    os.replace(temporary, path)


def _write_text_atomic(text: str, path: Path) -> None:
    temporary = path.with_name(f".{path.name}.tmp")
    temporary.write_text(text)
    os.replace(temporary, path)


def _fmt(value: Any) -> Any:
    return "" if value is None else (f"{value:.6f}" if isinstance(value, float) else value)


def run(cfg: TrainConfig) -> dict[str, Any]:
    """Train on the train split, keep the best epoch on val; returns the run summary."""
    try:
        cfg = cfg.resolved()
    except ValueError as error:
        raise InputError(str(error)) from None
    torch.set_num_threads(max(1, cfg.num_threads))
    seed_everything(cfg.seed)
    started = time.perf_counter()
    with open_cache(cfg.cache) as cache:
        identity = cache_identity(cache)
        fps = float(cache.fps)
        sets = {}
        for split in ("train", "val"):
            windows = split_windows(cache, split, cfg.protocol, cfg.obs_frames, cfg.horizon_frames, cfg.subset,
                                    cfg.stride_frames)
            if not windows:
                raise InputError(f"no {cfg.protocol} windows (obs {cfg.obs_frames}, horizon {cfg.horizon_frames}, "
                                 f"subset {cfg.subset}) in split {split!r}", path=cfg.cache)
            sets[split] = SampleSet(cache, windows, cfg.protocol, max_objects=cache_max_objects(cache))
    train_set, val_set = sets["train"], sets["val"]
    load_seconds = time.perf_counter() - started

    model_cfg = ModelConfig(
        pedestrian_dim=identity["pedestrian_dim"],
        context_dim=identity["context_dim"],
        object_dim=identity["object_dim"],
        hidden_size=cfg.hidden_size,
        edge_dim=cfg.edge_dim,
        graph_layers=cfg.graph_layers,
        shared_graph_weights=cfg.shared_graph_weights,
        adjacency_norm=cfg.adjacency_norm,
        horizon_frames=cfg.horizon_frames,
        dropout=cfg.dropout,
    )
    model = GraphIntentModel(model_cfg).to(cfg.device)
    model.set_feature_stats(train_set.feature_stats())
    loss_fn = WindowLoss(cfg, train_set)
    optimiser = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    rng = np.random.default_rng(cfg.seed)

    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    run_config = {
        "train": cfg.to_dict(),
        "model": model_cfg.to_dict(),
        "cache": identity,
        "max_objects": int(train_set.max_objects),
        "fps": fps,
        "train_windows": len(train_set),
        "val_windows": len(val_set),
    }
    _write_text_atomic(json.dumps(run_config, indent=2) + "\n", out / CONFIG_FILE)

    history, best, best_score = [], None, None
    metrics_path = out / METRICS_FILE
    with open(metrics_path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(METRIC_COLUMNS)
        bar = tqdm(range(1, cfg.epochs + 1), desc="train", unit="epoch", file=sys.stderr, disable=not cfg.progress)
        for epoch in bar:
            epoch_start = time.perf_counter()
            train_loss = train_one_epoch(model, train_set, loss_fn, optimiser, cfg, rng)
            val_loss = evaluate_loss(model, val_set, loss_fn, cfg.batch_size, cfg.device)
            val = split_metrics(cfg.protocol, val_set, predict_probabilities(model, val_set, cfg.batch_size))
            score = _score(val)
            improved = best_score is None or score > best_score
            if improved:
                best_score, best = score, {"epoch": epoch, "val": val}
                _save_atomic({"state_dict": model.state_dict(), "config": run_config, "epoch": epoch},
                             out / CHECKPOINT_FILE)
            seconds = time.perf_counter() - epoch_start
            row = {"epoch": epoch, "train_loss": train_loss, "val_loss": val_loss, "val_auc": val["auc"],
                   "val_accuracy_mean": val["accuracy_mean"], "val_accuracy_last": val["accuracy_last"],
                   "val_f1": val["f1"], "val_ece": val["ece"], "seconds": seconds, "best": int(improved)}
            writer.writerow([_fmt(row[c]) for c in METRIC_COLUMNS])
            handle.flush()
            history.append(row)
            bar.set_postfix(loss=f"{train_loss:.3f}", val_auc="-" if val["auc"] is None else f"{val['auc']:.3f}")
    return {
        "run_dir": str(out),
        "best_epoch": best["epoch"],
        "val": best["val"],
        "history": history,
        "train_windows": len(train_set),
        "val_windows": len(val_set),
        "load_seconds": load_seconds,
        "seconds": time.perf_counter() - started,
    }
