"""What every command shares: bad input as one line on stderr and exit code 2, and eval results as lines."""

from __future__ import annotations

import functools
import sys
import traceback
from typing import Any, Callable

import click

from stipgraph.errors import InputError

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


def format_metrics(result: dict[str, Any]) -> str:
    """Human-readable lines for an eval result (the JSON file keeps every key)."""

    def line(values: dict[str, Any]) -> str:
        parts = []
        for key in METRIC_ORDER:
            if key not in values:
                continue
            value = values.get(key)
            parts.append(f"{key} {value:.4f}" if isinstance(value, (int, float)) else f"{key} n/a")
        return "  ".join(parts)

    head = (
        f"split {result.get('split')}  protocol {result.get('protocol')}"
        f"  horizon {result.get('horizon')}  samples {result.get('samples')}"
    )
    if isinstance(result.get("temperature"), (int, float)):
        head += f"  temperature {result['temperature']:.3f} (fitted on val)"
    lines = [head, line(result)]
    onset = result.get("onset")
    if isinstance(onset, dict) and onset.get("samples"):
        lines.append(f"onset ({onset['samples']} windows not crossing at the last observed frame)")
        lines.append(line(onset))
    return "\n".join(lines)
