"""A training run's logs: train.log (timestamped lines), metrics.csv (one row per epoch) and TensorBoard
event files under tensorboard/ when the `tensorboard` package is installed."""

from __future__ import annotations

import csv
import importlib.util
import io
import time
from pathlib import Path
from typing import Any

from stipgraph.io import write_bytes_atomic

METRICS_FILE = "metrics.csv"
LOG_FILE = "train.log"
TENSORBOARD_DIR = "tensorboard"


class RunLog:
    """train.log: one timestamped line per event, appended and flushed at once."""

    def __init__(self, path: Path, fresh: bool):
        self.path = path
        if fresh:
            path.write_text("")

    def __call__(self, message: str) -> None:
        with open(self.path, "a") as handle:
            handle.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {message}\n")


class TensorBoard:
    """Per-epoch scalars to RUN/tensorboard when `tensorboard` is importable; otherwise nothing."""

    def __init__(self, folder: Path, log: RunLog, columns: tuple[str, ...]):
        self.writer = None
        self.columns = columns
        if importlib.util.find_spec("tensorboard") is None:
            log("tensorboard is not installed; no TensorBoard event files (metrics.csv has every epoch)")
            return
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(log_dir=str(folder))

    def epoch(self, row: dict[str, Any]) -> None:
        if self.writer is None:
            return
        for key in self.columns:
            if key not in ("epoch", "best") and isinstance(row.get(key), (int, float)):
                group = "val" if key.startswith("val_") else "train"
                self.writer.add_scalar(f"{group}/{key.removeprefix('val_')}", row[key], row["epoch"])
        self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def metric_columns(val_columns: tuple[str, ...]) -> tuple[str, ...]:
    """The columns of a task's metrics.csv: epoch, losses, its val metrics, learning rate, time, best."""
    return ("epoch", "train_loss", "val_loss", *(f"val_{name}" for name in val_columns), "lr", "seconds", "best")


def format_value(value: Any) -> Any:
    """A metrics.csv cell: empty for None, six decimals for floats."""
    return "" if value is None else (f"{value:.6f}" if isinstance(value, float) else value)


def write_metrics(path: Path, history: list[dict[str, Any]], columns: tuple[str, ...]) -> None:
    """metrics.csv: one row per epoch of `history`, written atomically."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    for row in history:
        writer.writerow([format_value(row.get(column)) for column in columns])
    write_bytes_atomic(path, buffer.getvalue().encode())
