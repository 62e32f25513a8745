"""Arrays of rows -> per-column mean and standard deviation: all at once (`mean_std`) or over chunks
that arrive one at a time (`RunningStats`), for the train-split feature statistics of every model."""

from __future__ import annotations

from typing import Sequence

import numpy as np


def mean_std(rows: Sequence[np.ndarray], dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Column mean and population std (dim,) float32 over the rows of every array (0 and 1 without rows)."""
    data = np.concatenate([r.reshape(-1, dim) for r in rows], axis=0).astype(np.float64) if rows else np.zeros((0, dim))
    if len(data) == 0:
        return np.zeros(dim, np.float32), np.ones(dim, np.float32)
    return data.mean(axis=0).astype(np.float32), data.std(axis=0).astype(np.float32)


class RunningStats:
    """Per-column mean and population std over rows seen in chunks (Chan et al.'s pairwise update),
    so statistics over a whole split need only one track in memory at a time."""

    def __init__(self, dim: int):
        self.count = 0
        self.mean = np.zeros(dim, np.float64)
        self.m2 = np.zeros(dim, np.float64)

    def add(self, rows: np.ndarray) -> None:
        rows = np.asarray(rows, dtype=np.float64).reshape(-1, len(self.mean))
        if not len(rows):
            return
        n, mean = len(rows), rows.mean(axis=0)
        m2 = ((rows - mean) ** 2).sum(axis=0)
        total = self.count + n
        delta = mean - self.mean
        self.mean = self.mean + delta * (n / total)
        self.m2 = self.m2 + m2 + delta**2 * (self.count * n / total)
        self.count = total

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        if self.count == 0:
            return np.zeros(len(self.mean), np.float32), np.ones(len(self.mean), np.float32)
        return self.mean.astype(np.float32), np.sqrt(self.m2 / self.count).astype(np.float32)
