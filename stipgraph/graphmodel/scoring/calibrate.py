"""Validation crossing logits and labels (numpy) -> a temperature T, calibrated probabilities, ECE and
reliability bins; the record a run keeps in `calibration.json`.

Temperature scaling (Guo et al. 2017): p = sigmoid(z / T) with one scalar T > 0 fitted by
minimising the mean binary NLL on the validation split. The NLL is convex in a = 1/T, so a
golden-section search over a bounded interval finds the minimum deterministically. T > 1
softens an over-confident model, T < 1 sharpens an under-confident one. The temperature is
only ever fitted on val; other splits reuse it.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from stipgraph.errors import InputError
from stipgraph.graphmodel.scoring.metrics import expected_calibration_error

CALIBRATION_FILE = "calibration.json"
TEMPERATURE_BOUNDS = (0.05, 20.0)
"""The search interval of T; a fit at either end means the logits carry (almost) no signal."""
RELIABILITY_BINS = 10
_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0
_ITERATIONS = 100


def _flat(logits, labels) -> tuple[np.ndarray, np.ndarray]:
    z = np.asarray(logits, dtype=np.float64).ravel()
    y = np.asarray(labels, dtype=np.float64).ravel()
    if z.shape != y.shape:
        raise ValueError(f"logits and labels differ in size: {z.shape} vs {y.shape}")
    if not np.all(np.isfinite(z)):
        raise ValueError("logits must be finite")
    if np.any((y != 0) & (y != 1)):
        raise ValueError("labels must hold only 0 and 1")
    return z, y


def _mean_nll(z: np.ndarray, y: np.ndarray, scale: float) -> float:
    scaled = z * scale
    return float(np.mean(np.logaddexp(0.0, scaled) - y * scaled))


def nll(logits, labels, temperature: float = 1.0) -> float | None:
    """Mean binary cross-entropy of sigmoid(logits / temperature) (None without samples)."""
    z, y = _flat(logits, labels)
    return None if z.size == 0 else _mean_nll(z, y, 1.0 / float(temperature))


def fit_temperature(logits, labels, bounds: tuple[float, float] = TEMPERATURE_BOUNDS) -> float:
    """The T in `bounds` minimising the NLL of sigmoid(logits / T); 1.0 without both classes."""
    z, y = _flat(logits, labels)
    low_t, high_t = float(bounds[0]), float(bounds[1])
    if not 0 < low_t < high_t:
        raise ValueError(f"temperature bounds must satisfy 0 < low < high, not {bounds}")
    if z.size == 0 or y.min() == y.max():
        return 1.0
    lo, hi = 1.0 / high_t, 1.0 / low_t  # over a = 1 / T, where the NLL is convex
    left, right = hi - _GOLDEN * (hi - lo), lo + _GOLDEN * (hi - lo)
    f_left, f_right = _mean_nll(z, y, left), _mean_nll(z, y, right)
    for _ in range(_ITERATIONS):
        if f_left <= f_right:
            hi, right, f_right = right, left, f_left
            left = hi - _GOLDEN * (hi - lo)
            f_left = _mean_nll(z, y, left)
        else:
            lo, left, f_left = left, right, f_right
            right = lo + _GOLDEN * (hi - lo)
            f_right = _mean_nll(z, y, right)
    return float(1.0 / ((lo + hi) / 2.0))


def apply_temperature(logits, temperature: float) -> np.ndarray:
    """Calibrated probabilities sigmoid(logits / T), same shape as `logits`."""
    z = np.asarray(logits, dtype=np.float64) / float(temperature)
    return 0.5 * (1.0 + np.tanh(0.5 * z))  # a sigmoid that never overflows


def logits_from_probabilities(prob, eps: float = 1e-7) -> np.ndarray:
    """log(p / (1 - p)) with p clipped to [eps, 1 - eps]: logits of a model that only gives probabilities."""
    p = np.clip(np.asarray(prob, dtype=np.float64), eps, 1.0 - eps)
    return np.log(p) - np.log1p(-p)


def reliability_bins(labels, prob, n_bins: int = RELIABILITY_BINS) -> dict[str, list]:
    """Non-empty uniform bins of predicted P(cross): mean prediction, observed positive fraction, count.

    The bins are sklearn.calibration.calibration_curve's (strategy 'uniform'); counts use its binning.
    """
    from sklearn.calibration import calibration_curve

    y = np.asarray(labels, dtype=np.int64).ravel()
    p = np.asarray(prob, dtype=np.float64).ravel()
    if y.size == 0:
        return {"mean_predicted": [], "fraction_positive": [], "count": []}
    fraction, predicted = calibration_curve(y, p, n_bins=n_bins, strategy="uniform")
    edges = np.linspace(0.0, 1.0, n_bins + 1)
    counts = np.bincount(np.searchsorted(edges[1:-1], p), minlength=n_bins)
    return {
        "mean_predicted": [float(v) for v in predicted],
        "fraction_positive": [float(v) for v in fraction],
        "count": [int(c) for c in counts[counts > 0]],
    }


def calibration_record(logits, labels, **context: Any) -> dict[str, Any]:
    """Fit T on (val) logits and labels; the record with NLL and ECE before and after, plus `context`."""
    z, y = _flat(logits, labels)
    temperature = fit_temperature(z, y)
    before, after = apply_temperature(z, 1.0), apply_temperature(z, temperature)
    record = {
        "method": "temperature",
        "temperature": temperature,
        "at_bound": bool(np.isclose(temperature, TEMPERATURE_BOUNDS, rtol=1e-6).any()),
        "fitted_on": "val",
        "samples": int(z.size),
        "nll_before": nll(z, y, 1.0),
        "nll_after": nll(z, y, temperature),
        "ece_before": expected_calibration_error(y, before),
        "ece_after": expected_calibration_error(y, after),
    }
    record.update(context)
    return record


def read_calibration(path: Path) -> dict[str, Any] | None:
    """A calibration.json record (None if the file does not exist)."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise InputError(f"not a readable calibration record ({error})", path=path) from None
    return check_calibration(record, path)


def check_calibration(record: Any, path: Path | str, what: str = "calibration record") -> dict[str, Any]:
    """A calibration record (calibration.json, or a cross-validation's `calibration`) holding a positive finite
    temperature, else one InputError naming `path`: what `eval` and the online predictor will read."""
    if not isinstance(record, dict):
        raise InputError(f"{what} is {type(record).__name__} {record!r:.60}, not a record with a temperature",
                         path=path)
    temperature = record.get("temperature")
    if (not isinstance(temperature, (int, float)) or isinstance(temperature, bool) or not math.isfinite(temperature)
            or not temperature > 0):
        raise InputError(f"{what} lacks a positive finite temperature (it is {temperature!r})", path=path)
    return record


def run_calibration(task: Any, cfg: Any, samples: Any, outputs: dict[str, np.ndarray], fingerprint: str,
                    fingerprint_file: str) -> dict[str, Any]:
    """The calibration record of a run: temperature fitted on the task's scored logits of its val
    `samples` (`outputs` predicted on them), keyed to the weights file by `fingerprint`."""
    logits, labels, _ = task.calibration_data(cfg, samples, outputs)
    return calibration_record(logits, labels, **task.describe(cfg), horizon=int(cfg.horizon_frames),
                              windows=len(samples), fingerprint=fingerprint, fingerprint_file=fingerprint_file)
