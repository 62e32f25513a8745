"""A model, a sample set and a task's hooks -> one training epoch, a mean loss, or every window's outputs:
the loops the one trainer, `evaluate` and `cv` run for any task."""

from __future__ import annotations

import math
import time
from typing import Any, Callable

import numpy as np
import torch

from stipgraph.graphmodel.training.distributed import Shard

Inputs = Callable[[dict[str, torch.Tensor], Any], dict[str, torch.Tensor]]
"""(batch, device) -> the model's input tensors: a task's `inputs`."""


class NonFinite(Exception):
    """A non-finite loss or gradient norm: what it was, its value and the batch (from 1; None: not a batch)."""

    def __init__(self, what: str, value: float, batch: int | None):
        super().__init__(what)
        self.what, self.value, self.batch = what, value, batch


def train_one_epoch(model: torch.nn.Module, train_set, loss_fn, optimiser, inputs: Inputs, batch_size: int,
                    device: Any, grad_clip: float, rng: np.random.Generator, pause: float = 0.0,
                    shard: Shard | None = None) -> float:
    """One pass over shuffled training windows; returns the mean batch loss.

    Raises `NonFinite` before a step on a non-finite loss or gradient norm. `pause` seconds of
    sleep follow every step (a test hook). With a `shard` (distributed training, `model` a DDP
    module) this process runs its share of every batch and the loss is the whole batch's.
    """
    model.train()
    total, batches = 0.0, 0
    source = (train_set.batches(batch_size, shuffle=True, rng=rng) if shard is None
              else shard.batches(train_set, batch_size, rng))
    for number, batch in enumerate(source, 1):
        optimiser.zero_grad()
        loss = loss_fn(model(**inputs(batch, device)), batch)
        if shard is None:
            value = loss.item()
        else:
            loss, value = shard.combine(loss)
        if not math.isfinite(value):
            raise NonFinite("training loss", value, number)
        loss.backward()
        if grad_clip:
            norm = float(torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip))
            if not math.isfinite(norm):
                raise NonFinite("gradient norm", norm, number)
        optimiser.step()
        if pause:
            time.sleep(pause)
        total += value
        batches += 1
    return total / max(batches, 1)


@torch.inference_mode()
def evaluate_loss(model: torch.nn.Module, samples, loss_fn, inputs: Inputs, batch_size: int, device: Any) -> float:
    """Mean loss over a sample set, weighted by batch size."""
    model.eval()
    total = 0.0
    for batch in samples.batches(batch_size):
        total += loss_fn(model(**inputs(batch, device)), batch).item() * len(batch["index"])
    return total / max(len(samples), 1)


@torch.inference_mode()
def predict(model: torch.nn.Module, samples, inputs: Inputs, keys: tuple[str, ...], batch_size: int,
            horizon_frames: int | None = None) -> dict[str, np.ndarray]:
    """The model's outputs `keys` for every window, in window order, as float64 arrays (W, ...)."""
    model.eval()
    device = next(model.parameters()).device
    chunks: dict[str, list[np.ndarray]] = {key: [] for key in keys}
    for batch in samples.batches(batch_size):
        out = model(**inputs(batch, device), horizon_frames=horizon_frames)
        for key in keys:
            chunks[key].append(out[key].double().cpu().numpy())
    return {key: np.concatenate(parts, axis=0) for key, parts in chunks.items()}
