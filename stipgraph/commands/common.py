"""What every command shares: bad input as one line on stderr and exit code 2, output paths checked before
any work, and eval results as lines."""

from __future__ import annotations

import functools
import sys
import traceback
from pathlib import Path
from typing import Any, Callable, Iterable

import click

from stipgraph.errors import InputError
from stipgraph.io import check_not_overwriting, check_output_file, check_output_folder, same_file

METRIC_ORDER = (
    "accuracy_mean", "accuracy_last", "auc", "auc_benchmark", "f1", "precision", "recall", "ece", "ece_calibrated",
)


def _fail(message: str, debug: bool) -> None:
    if debug:
        traceback.print_exc()
    click.echo(f"error: {message}", err=True)
    sys.exit(2)


def guarded(command: Callable[..., Any]) -> Callable[..., Any]:
    """Turn bad input into one line on stderr and exit code 2 (a traceback only with --debug)."""

    @functools.wraps(command)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        debug = bool(click.get_current_context().find_root().params.get("debug"))
        try:
            return command(*args, **kwargs)
        except InputError as error:
            _fail(str(error), debug)
        except OSError as error:
            where = f"{error.filename}: " if getattr(error, "filename", None) else ""
            _fail(f"{where}{error.strerror or error}", debug)
        except KeyboardInterrupt:
            _fail("interrupted; rerun the same command (train: with --resume) to continue", debug)

    return wrapper


def check_outputs(files: Iterable[str | Path | None] = (), folders: Iterable[str | Path | None] = (),
                  inputs: Iterable[str | Path | None] = (), runs: Iterable[str | Path | None] = ()) -> None:
    """Refuse, before a command works, output files and folders (None: not given) it could not write, so
    a long run never ends on an error about its output, output files that would overwrite one of its
    `inputs` or a file of one of the run folders it reads (`runs`), and an output folder that is one of
    those runs or would hold one of its inputs as a run file; one InputError naming the path given."""
    inputs, runs = [path for path in inputs if path is not None], [run for run in runs if run is not None]
    kept = [file for run in runs for file in run_files(run)]
    for path in files:
        if path is not None:
            check_output_file(path)
            check_not_overwriting(path, inputs, kept)
    for path in folders:
        if path is not None:
            check_output_folder(path)
            for run in runs:
                if same_file(path, run_folder(run)):
                    raise InputError(f"is the run this command reads ({run}); give another output folder", path)
            for file in run_files(path):
                check_not_overwriting(file, inputs)


RUN_FILE_NAMES = ("config.json", "model.pt", "model.skops", "last.pt", "calibration.json", "metrics.csv",
                  "train.log", "tensorboard", ".replaced")
"""The files of a run folder (`graphmodel.training.rundir.RUN_FILES`, which a test keeps equal, and the run a fresh
run sets aside), named here so that a command checks its outputs without importing torch."""


def run_folder(run: str | Path) -> Path:
    """The folder of a run given as the folder or a file in it."""
    run = Path(run)
    return run.parent if run.is_file() else run


def run_files(run: str | Path) -> list[Path]:
    """The files of a run folder (given as the folder or a file in it)."""
    return [run_folder(run) / name for name in RUN_FILE_NAMES]


def format_metrics(result: dict[str, Any]) -> str:
    """Human-readable lines for an eval (or cross-validation) result, each figure with its video-bootstrap
    95% interval in brackets where the result has one (the JSON file keeps every key)."""

    def line(values: dict[str, Any], intervals: dict[str, Any] | None) -> str:
        parts = []
        for key in METRIC_ORDER:
            if key not in values:
                continue
            value = values.get(key)
            text = f"{key} {value:.4f}" if isinstance(value, (int, float)) else f"{key} n/a"
            bounds = (intervals or {}).get(key)
            if isinstance(bounds, dict) and bounds.get("ci95"):
                text += " [{:.4f}, {:.4f}]".format(*bounds["ci95"])
            parts.append(text)
        return "  ".join(parts)

    head = (
        f"split {result.get('split')}  protocol {result.get('protocol')}"
        f"  horizon {result.get('horizon')}  samples {result.get('samples')}"
    )
    if isinstance(result.get("temperature"), (int, float)):
        fitted = (result.get("calibration") or {}).get("fitted_on") or result.get("fitted_on", "val")
        head += f"  temperature {result['temperature']:.3f} (fitted on {fitted})"
    intervals = result.get("ci95") or {}
    lines = [head, line(result, intervals)]
    for name, what in (("onset", "not crossing"), ("crossing", "crossing")):
        block = result.get(name)
        if isinstance(block, dict) and block.get("samples"):
            lines.append(f"{name} ({block['samples']} windows {what} at the last observed frame)")
            lines.append(line(block, intervals.get(name)))
    if intervals:
        lines.append("[brackets: 95% interval of a bootstrap over videos]")
    return "\n".join(lines)
