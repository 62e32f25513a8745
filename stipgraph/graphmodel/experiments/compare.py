"""Two cross-validations of the same windows -> the paired difference of every metric, with a video-bootstrap
95% interval.

Both models' out-of-fold predictions are scored on the same bootstrap draws of videos (the same windows,
videos and seeds), so the interval of first - second says whether one model beats the other on these
videos, which two overlapping intervals of their own cannot: videos that are hard for one are mostly
hard for the other, and that shared part cancels in the difference. A difference whose interval holds
zero is no difference shown.
"""

from __future__ import annotations

import json
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from stipgraph.errors import InputError, reason
from stipgraph.graphmodel.scoring.bootstrap import DRAWS, combine, differences, metric_replicates, summarise
from stipgraph.graphmodel.experiments.cv import NPZ_ERRORS, POOLED_FILE


@dataclass
class Pooled:
    """One cross-validation's scored windows: keys (W,), labels, probabilities per repeat (R, W[, K])."""

    name: str
    keys: list[tuple[str, str, int]]
    labels: np.ndarray
    prob: np.ndarray
    videos: np.ndarray
    onset: np.ndarray
    value: dict[str, Any]


POOLED_ARRAYS = ("window_video", "window_track", "window_start", "labels", "prob", "videos", "onset")
"""The arrays of a pooled.npz that a comparison reads."""


def read_pooled(path: Path) -> dict[str, np.ndarray]:
    """The arrays of a cross-validation's pooled.npz, read whole; a damaged or foreign file is one
    InputError naming it (rerunning the cross-validation writes it again)."""
    rerun = "run the cross-validation's command again (finished folds are only rescored) to rewrite it"
    if not zipfile.is_zipfile(path):
        raise InputError(f"damaged: not an .npz archive (cut short, or another kind of file); {rerun}", path=path)
    try:
        with np.load(path) as data:
            return {name: np.asarray(data[name]) for name in POOLED_ARRAYS}
    except NPZ_ERRORS as error:
        raise InputError(f"damaged or not a {POOLED_FILE} of `stipgraph cv` ({reason(error)}); {rerun}",
                         path=path) from None


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def check_cv_result(result: Any, path: Path) -> None:
    """A `stipgraph cv` JSON as compare reads it, else one InputError naming the value: a pooled `value` of
    metrics (finite numbers or null, `onset` and `crossing` blocks of the same), a positive whole number
    of `windows`, the `pooled_file` a path."""
    if not isinstance(result, dict) or "value" not in result:
        raise InputError("not a `stipgraph cv` JSON (no pooled value)", path=path)
    value = result["value"]
    if not isinstance(value, dict):
        raise InputError(f"its value is {type(value).__name__}, not the metrics `stipgraph cv` writes", path=path)
    for block in ("onset", "crossing"):
        if block in value and not isinstance(value[block], (dict, type(None))):
            raise InputError(f"its value.{block} is {type(value[block]).__name__}, not a block of metrics", path=path)
    for key in METRICS:
        metric = lookup(value, key)
        if metric is not None and not _is_number(metric):
            raise InputError(f"its value.{key} is {metric!r:.40}, not a finite number", path=path)
    windows = result.get("windows")
    if not isinstance(windows, int) or isinstance(windows, bool) or windows < 1:
        raise InputError(f"its windows is {windows!r:.40}, not a positive whole number", path=path)
    if not isinstance(result.get("pooled_file", ""), (str, type(None))):
        raise InputError(f"its pooled_file is {result['pooled_file']!r:.40}, not a path", path=path)


def check_pooled(data: dict[str, np.ndarray], path: Path) -> None:
    """The arrays of a pooled.npz as compare reads them, else one InputError: W window keys (whole-number
    starts), labels (W,) or (W, K) of -1, 0 and 1, probabilities (R, W[, K]) finite in [0, 1] of R >= 1
    repeats, videos (W,) and onset flags (W,)."""
    count = len(data["window_video"]) if data["window_video"].ndim == 1 else -1
    labels, prob = data["labels"], data["prob"]
    problems = [
        (count < 1, "window_video is not a list of windows"),
        (any(data[name].shape != (count,) for name in ("window_track", "window_start", "videos", "onset")),
         "the window, video and onset arrays differ in length"),
        (data["window_start"].dtype.kind not in "iu", "window_start is not whole numbers"),
        (labels.ndim not in (1, 2) or len(labels) != count or labels.dtype.kind not in "biuf"
         or not np.isin(labels, (-1, 0, 1)).all(), "labels are not -1, 0 or 1 per window"),
        (prob.ndim != labels.ndim + 1 or prob.shape[1:] != labels.shape or len(prob) < 1
         or prob.dtype.kind != "f" or not (np.isfinite(prob).all() and (prob >= 0).all() and (prob <= 1).all()),
         "prob is not finite probabilities in [0, 1], one array per repeat of the labels' shape"),
    ]
    for failed, problem in problems:
        if failed:
            raise InputError(f"damaged or not a {POOLED_FILE} of `stipgraph cv`: {problem}; run the cross-validation's "
                             "command again to rewrite it", path=path)


def load_pooled(json_path: Path) -> Pooled:
    """A `stipgraph cv` JSON and the pooled.npz its folds folder holds (for a cross-validation run before cv
    wrote one, rerunning its command only rescores the finished folds and writes it)."""
    json_path = Path(json_path)
    try:
        result = json.loads(json_path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise InputError(f"cannot read the cross-validation: {error}", path=json_path) from None
    check_cv_result(result, json_path)
    candidates = [json_path.with_suffix(".folds") / POOLED_FILE]  # beside the JSON first: it moves with it
    if result.get("pooled_file"):
        candidates.append(Path(result["pooled_file"]))  # where `--out` put the folds
    path = next((candidate for candidate in candidates if candidate.is_file()), None)
    if path is None:
        raise InputError(f"no {POOLED_FILE} beside this cross-validation; run its `stipgraph cv` command again "
                         "(finished folds are only rescored) to write it", path=json_path)
    data = read_pooled(path)
    check_pooled(data, path)
    keys = list(zip(data["window_video"].tolist(), data["window_track"].tolist(),
                    data["window_start"].astype(int).tolist()))
    if len(keys) != result.get("windows"):
        raise InputError(f"{path} holds {len(keys)} windows where the cross-validation scored "
                         f"{result.get('windows')}: it belongs to another one", path=json_path)
    return Pooled(name=json_path.stem, keys=keys, labels=data["labels"], prob=data["prob"],
                  videos=data["videos"], onset=data["onset"], value=result["value"])


def _point_differences(first: dict[str, Any], second: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in first.items():
        other = second.get(key)
        if isinstance(value, dict) and isinstance(other, dict):
            out[key] = _point_differences(value, other)
        elif isinstance(value, (int, float)) and isinstance(other, (int, float)) and not isinstance(value, bool):
            out[key] = float(value) - float(other)
    return out


def paired(first: Pooled, second: Pooled, draws: int = DRAWS) -> dict[str, Any]:
    """first - second: `value`, the difference of the pooled metrics; `difference`, each metric's paired
    bootstrap {"mean", "ci95"} (repeats paired one to one, up to the fewer of the two)."""
    if first.keys != second.keys:
        raise InputError(f"{first.name} and {second.name} scored other windows (a different protocol, horizon, "
                         "stride or cache); only cross-validations of the same windows pair")
    if not np.array_equal(first.labels, second.labels):
        raise InputError(f"{first.name} and {second.name} have other labels for the same windows")
    repeats = min(len(first.prob), len(second.prob))
    replicates = [differences(metric_replicates(first.labels, first.prob[r], first.videos, first.onset, draws, r),
                              metric_replicates(second.labels, second.prob[r], second.videos, second.onset, draws, r))
                  for r in range(repeats)]
    return {"first": first.name, "second": second.name, "windows": len(first.keys), "repeats": repeats,
            "draws": draws, "value": _point_differences(first.value, second.value),
            "difference": summarise(combine(replicates))}


def verdict(band: dict[str, Any] | None, higher_is_better: bool = True) -> str:
    """'first', 'second' or 'none': which model the interval of first - second shows ahead, if any."""
    if not band:
        return "none"
    low, high = band["ci95"]
    if low > 0:
        return "first" if higher_is_better else "second"
    if high < 0:
        return "second" if higher_is_better else "first"
    return "none"


def ahead(band: dict[str, Any] | None, first: str, second: str, higher_is_better: bool = True) -> str:
    """The name of the model the interval of first - second shows ahead, or '-'."""
    return {"first": first, "second": second, "none": "-"}[verdict(band, higher_is_better)]


METRICS = ("accuracy_mean", "accuracy_last", "auc", "auc_benchmark", "f1", "precision", "recall", "ece",
           "onset.auc", "onset.accuracy_mean", "crossing.accuracy_mean")
"""The rows `stipgraph compare` prints; ece is the one where lower is better."""


def lookup(block: dict[str, Any], key: str) -> Any:
    """`onset.auc` style access into nested metric dicts (None where absent)."""
    for part in key.split("."):
        block = block.get(part) if isinstance(block, dict) else None
    return block


def table(result: dict[str, Any], first_value: dict[str, Any], second_value: dict[str, Any]) -> str:
    """The printed comparison: per metric both pooled values, the difference with its interval, who is ahead."""
    names = (result["first"], result["second"])
    if names[0] == names[1]:  # two folders' runs of one name
        names = ("first", "second")
    lines = [f"{'metric':24s} {names[0][:22]:>22s} {names[1][:22]:>22s}   first - second [95% paired]   ahead"]
    for key in METRICS:
        band = lookup(result["difference"], key)
        a, b = lookup(first_value, key), lookup(second_value, key)
        if band is None or a is None or b is None:
            continue
        leader = ahead(band, *names, higher_is_better=key != "ece")
        low, high = band["ci95"]
        lines.append(f"{key:24s} {a:22.4f} {b:22.4f}   {a - b:+.4f} [{low:+.4f}, {high:+.4f}]   {leader}")
    return "\n".join(lines)
