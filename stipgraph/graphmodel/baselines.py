"""Classical baselines: windows of a feature cache -> fitted scikit-learn models, run directories, (W, K) probabilities.

The first two read only the pedestrian's box over the observed frames, recovered from the
`context_spatial` input (the pedestrian against the whole image), so they work on any feature
mode; no label, track kind or track attribute is an input.

- `constant_velocity`: the box's mean velocity over its last `VELOCITY_LAG_FRAMES` observed
  frames is extrapolated over the future frames (paper protocol: frames 1..K; benchmark:
  BENCHMARK_OFFSETS frames ahead, the protocol's 30..60 frames to the event, averaged); a
  logistic regression fitted on train classifies each extrapolated box (its position, size,
  distance from the image's vertical centre line, approach to it, the offset).
- `boosted`: a HistGradientBoostingClassifier on hand-made box-motion features of the observed
  window (last box, velocities over several lags, acceleration, jitter, range of motion), one
  row per (window, future frame) with the future frame offset as a feature.
- `boosted_switching`: a two-state model of the same family that also reads the scene context
  (the context node's features at the last observed frame and their change over the window:
  traffic and ego-vehicle state in geometry mode). A recogniser gives the probability g that
  the pedestrian is crossing at the last observed frame; a "start" expert, fitted only on
  windows not crossing then, gives the probability of crossing by each future frame; a "stay"
  expert, fitted on windows crossing then, the probability of still crossing. The prediction is
  g * stay + (1 - g) * start. The crossing state at the last observed frame is a target: it
  chooses which windows fit which expert and trains the recogniser, never an input. Under the
  paper protocol the recogniser is fitted on train windows at `gate_stride_frames` (default 3,
  denser than the experts' `stride_frames`). The recogniser also reads the pedestrian's lateral
  motion with the ego vehicle's forward motion taken out (`ego_lateral_features`), and is the
  mean of `gate_bags` (default 5) estimators, each fitted on a bootstrap sample of the train
  videos.

Fitted estimators are stored with joblib in `model.joblib`; `model.pt` beside it holds only the
run config (an empty state_dict) so run directories look the same to every reader.
"""

from __future__ import annotations

import csv
import json
import os
import time
from pathlib import Path
from typing import Any

import joblib
import numpy as np
import torch
from sklearn.ensemble import HistGradientBoostingClassifier
from sklearn.linear_model import LogisticRegression
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from threadpoolctl import threadpool_limits

from stipgraph.errors import InputError
from stipgraph.graphmodel.config import CLASSICAL_MODELS, TrainConfig

ESTIMATOR_FILE = "model.joblib"
VELOCITY_LAG_FRAMES = 5  # constant velocity: mean velocity over the last 5 frame steps
MOTION_LAGS = (1, 3, 5, 10, 15)  # boosted: backward-difference lags in frames
BENCHMARK_OFFSETS = (30, 45, 60)  # benchmark: frames ahead the event lies (the protocol's range)


def window_boxes(samples) -> np.ndarray:
    """Image-normalised pedestrian boxes (W, T, 4) x1, y1, x2, y2 of every window's observed frames."""
    rows = []
    for window in samples.windows:
        spatial = samples.track(window).context_spatial[window.start : window.stop]  # (T, 8)
        rows.append(np.array([0.0, 0.0, 1.0, 1.0]) - spatial[:, :4].astype(np.float64))
    return np.stack(rows) if rows else np.zeros((0, 1, 4))


def _centre_size(boxes: np.ndarray) -> np.ndarray:
    """(..., 4) boxes -> (..., 4) cx, cy, w, h."""
    return np.concatenate([(boxes[..., :2] + boxes[..., 2:]) / 2, boxes[..., 2:] - boxes[..., :2]], axis=-1)


def _velocity(boxes: np.ndarray, lag: int) -> np.ndarray:
    """Mean per-frame change (W, 4) of cx, cy, w, h over the last `lag` frame steps (shorter windows: all)."""
    lag = max(1, min(lag, boxes.shape[1] - 1))
    if boxes.shape[1] < 2:
        return np.zeros((len(boxes), 4))
    described = _centre_size(boxes)
    return (described[:, -1] - described[:, -1 - lag]) / lag


def future_offsets(protocol: str, horizon: int) -> np.ndarray:
    """Frames ahead of the last observed frame that each prediction looks at: (K,) or BENCHMARK_OFFSETS."""
    return np.asarray(BENCHMARK_OFFSETS if protocol == "benchmark" else range(1, horizon + 1), dtype=np.float64)


def extrapolated_rows(boxes: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Constant-velocity features (W * len(offsets), 6), window-major.

    Per future offset k: the extrapolated cx, cy, log h, |cx - 1/2|, the approach to the
    vertical centre line |cx_T - 1/2| - |cx_k - 1/2|, and k / 30.
    """
    last = _centre_size(boxes[:, -1])  # (W, 4)
    velocity = _velocity(boxes, VELOCITY_LAG_FRAMES)  # (W, 4)
    ahead = last[:, None, :] + offsets[None, :, None] * velocity[:, None, :]  # (W, K, 4)
    height = np.clip(ahead[..., 3], 1e-3, None)
    distance = np.abs(ahead[..., 0] - 0.5)
    approach = np.abs(last[:, None, 0] - 0.5) - distance
    step = np.broadcast_to(offsets[None, :] / 30.0, distance.shape)
    rows = np.stack([ahead[..., 0], ahead[..., 1], np.log(height), distance, approach, step], axis=-1)  # (W, K, 6)
    return rows.reshape(-1, rows.shape[-1])


def motion_features(boxes: np.ndarray) -> np.ndarray:
    """Hand-made box-motion features (W, F) of the observed windows (W, T, 4).

    Last box (x1, y1, x2, y2, cx, cy, w, h, log h, log aspect, |cx - 1/2|, bottom margin),
    velocities of cx, cy, w, h over MOTION_LAGS, acceleration (lag-1 velocity now minus half a
    window ago), the standard deviation of lag-1 cx/cy velocity, and the range of cx and cy.
    """
    described = _centre_size(boxes)  # (W, T, 4)
    last = described[:, -1]
    height = np.clip(last[:, 3], 1e-3, None)
    width = np.clip(last[:, 2], 1e-3, None)
    columns = [boxes[:, -1], last, np.log(height)[:, None], np.log(width / height)[:, None],
               np.abs(last[:, :1] - 0.5), 1.0 - boxes[:, -1, 3:4]]
    columns += [_velocity(boxes, lag) for lag in MOTION_LAGS]
    steps = np.diff(described, axis=1) if boxes.shape[1] > 1 else np.zeros((len(boxes), 1, 4))  # (W, T-1, 4)
    half = max(steps.shape[1] // 2, 1)
    columns += [steps[:, -1] - steps[:, -half], steps[:, :, :2].std(axis=1),
                described[:, :, :2].max(axis=1) - described[:, :, :2].min(axis=1)]
    return np.concatenate(columns, axis=1)


def boosted_rows(boxes: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """One row (W * K, F + 1) per window and future offset: the window's motion features and the offset."""
    features = motion_features(boxes)  # (W, F)
    repeated = np.repeat(features, len(offsets), axis=0)  # (W*K, F)
    step = np.tile(offsets, len(features))[:, None]  # (W*K, 1)
    return np.concatenate([repeated, step], axis=1)


def context_features(samples) -> np.ndarray:
    """Scene context (W, 2 * Dc) of every window: the context node's features at the last observed
    frame and their mean over the last 5 frames minus the first 5 (a change of traffic or ego state)."""
    rows = []
    for window in samples.windows:
        context = samples.track(window).context[window.start : window.stop].astype(np.float64)  # (T, Dc)
        span = min(5, len(context))
        rows.append(np.concatenate([context[-1], context[-span:].mean(axis=0) - context[:span].mean(axis=0)]))
    return np.stack(rows) if rows else np.zeros((0, 2 * samples.dims.get("context", 0)))


def switching_features(samples) -> np.ndarray:
    """Window features (W, F) of `boosted_switching`: box motion and scene context."""
    return np.concatenate([motion_features(window_boxes(samples)), context_features(samples)], axis=1)


EGO_LATERAL_LAGS = (1, 5, 10, 20, 29)  # boosted_switching recogniser: lags of the ego-compensated lateral motion


def ego_lateral_features(boxes: np.ndarray) -> np.ndarray:
    """The pedestrian's own sideways motion (W, 3 * len(EGO_LATERAL_LAGS) + 3), per person height.

    Driving forward, a standing pedestrian's box drifts away from the image centre in
    proportion to its offset from it and the box's growth: d cx = (cx - 1/2) d log h. What is
    left after removing that drift, divided by the box height (a metric scale), is the walking
    speed across the view. Per lag: that speed, its component toward the image's vertical centre
    line, and its size; then the same summed frame by frame over the whole window.
    """
    described = _centre_size(boxes)  # (W, T, 4)
    height = np.clip(described[..., 3], 1e-3, None)
    log_height, offset = np.log(height), described[..., 0] - 0.5
    toward_centre = -np.sign(offset[:, -1])
    columns = []
    for lag in EGO_LATERAL_LAGS:
        lag = max(1, min(lag, boxes.shape[1] - 1))
        if boxes.shape[1] < 2:
            speed = np.zeros(len(boxes))
        else:
            drift = (offset[:, -1] + offset[:, -1 - lag]) / 2 * (log_height[:, -1] - log_height[:, -1 - lag])
            speed = (described[:, -1, 0] - described[:, -1 - lag, 0] - drift) / lag / height[:, -1]
        columns += [speed, toward_centre * speed, np.abs(speed)]
    steps = (np.diff(described[..., 0], axis=1)
             - (offset[:, 1:] + offset[:, :-1]) / 2 * np.diff(log_height, axis=1)) / height[:, 1:]  # (W, T-1)
    columns += [steps.sum(axis=1), toward_centre * steps.sum(axis=1), np.abs(steps).sum(axis=1)]
    return np.stack(columns, axis=1)


def recogniser_features(samples, features: np.ndarray | None = None) -> np.ndarray:
    """Window features (W, F) of the `boosted_switching` recogniser: the experts' features (pass
    them as `features` when already computed) and the ego-compensated lateral motion."""
    features = switching_features(samples) if features is None else features
    return np.concatenate([features, ego_lateral_features(window_boxes(samples))], axis=1)


def per_offset_rows(features: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """(W, F) window features -> (W * n_offsets, F + 1) rows, the offset appended, window-major."""
    repeated = np.repeat(features, len(offsets), axis=0)
    return np.concatenate([repeated, np.tile(offsets, len(features))[:, None]], axis=1)


def crossing_now(samples) -> tuple[np.ndarray, np.ndarray]:
    """Targets of the recogniser: crossing (W,) at each window's last observed frame and whether it is known."""
    observed, known = samples.observed_targets()  # (W, T) each
    return observed[:, -1].astype(np.int64), known[:, -1].astype(bool)


def fit_recogniser(features: np.ndarray, labels: np.ndarray, videos: np.ndarray, seed: int, bags: int) -> list:
    """`bags` estimators of crossing now, each on a bootstrap sample of the videos (a video drawn
    k times weighs k); windows of one video are alike, so resampling videos is what varies the fit."""
    if bags == 1:
        return [make_estimator("boosted", seed).fit(features, labels)]
    rng = np.random.default_rng(seed)
    names, index = np.unique(videos, return_inverse=True)
    estimators = []
    for bag in range(bags):
        weight = np.bincount(rng.integers(0, len(names), len(names)), minlength=len(names))[index].astype(np.float64)
        chosen = weight > 0
        if np.unique(labels[chosen]).size < 2:  # a bootstrap with one class: use every video once
            chosen, weight = np.ones(len(labels), bool), np.ones(len(labels))
        estimators.append(make_estimator("boosted", seed + bag).fit(features[chosen], labels[chosen],
                                                                    sample_weight=weight[chosen]))
    return estimators


def fit_switching(samples, protocol: str, horizon: int, seed: int, gate_samples=None,
                  gate_bags: int = 1) -> dict[str, Any]:
    """The estimators of `boosted_switching` fitted on a training sample set; the recogniser
    on `gate_samples` when given (denser windows of the same split: it needs only each window's
    features and last observed label, so more windows are cheap and help it), as a list of
    `gate_bags` bootstrap fits."""
    offsets = future_offsets(protocol, horizon)
    features = switching_features(samples)  # (W, F)
    rows = per_offset_rows(features, offsets)
    targets = row_targets(samples, protocol, len(offsets))
    now, known = crossing_now(samples)
    crossing = known & (now == 1)  # unknown states (bystanders) are not crossing: their label is 0
    fitted: dict[str, Any] = {}
    gate_source = samples if gate_samples is None else gate_samples
    gate_now, gate_known = crossing_now(gate_source)
    if np.unique(gate_now[gate_known]).size == 2:
        videos = np.array([window.video for window in gate_source.windows])[gate_known]
        gate_features = recogniser_features(gate_source, features if gate_samples is None else None)
        fitted["gate"] = fit_recogniser(gate_features[gate_known], gate_now[gate_known], videos, seed, gate_bags)
    for name, windows in (("start", ~crossing), ("stay", crossing)):
        chosen = np.repeat(windows, len(offsets))
        values = targets[chosen]
        if values.size == 0:
            fitted[name] = None
        elif np.unique(values).size < 2:
            fitted[name] = float(values[0])
        else:
            fitted[name] = make_estimator("boosted", seed).fit(rows[chosen], values)
    return fitted


def recognised(fitted: dict[str, Any], samples, features: np.ndarray | None = None) -> np.ndarray:
    """(W,) probability of crossing at the last observed frame: the mean of the recogniser's bags
    (`features`: the window's `switching_features`, when already computed)."""
    gates = fitted.get("gate")
    if gates is None:
        return np.zeros(len(samples.windows))
    features = recogniser_features(samples, features)
    return np.mean([gate.predict_proba(features)[:, 1] for gate in gates], axis=0)


def switching_probabilities(fitted: dict[str, Any], samples, protocol: str, horizon: int) -> np.ndarray:
    """(W, n_offsets) probabilities g * stay + (1 - g) * start of a fitted `boosted_switching`."""
    offsets = future_offsets(protocol, horizon)
    features = switching_features(samples)
    rows = per_offset_rows(features, offsets)
    g = recognised(fitted, samples, features)

    def expert(name: str) -> np.ndarray:
        model = fitted[name]
        if model is None or isinstance(model, float):
            return np.full(len(rows), 0.0 if model is None else model)
        return model.predict_proba(rows)[:, 1]

    start = expert("start").reshape(len(features), len(offsets))
    stay = expert("stay").reshape(len(features), len(offsets))
    return g[:, None] * stay + (1.0 - g[:, None]) * start


def make_estimator(name: str, seed: int):
    """An unfitted scikit-learn estimator for a classical model name."""
    if name == "constant_velocity":
        return make_pipeline(StandardScaler(), LogisticRegression(class_weight="balanced", max_iter=1000))
    if name == "boosted":
        return HistGradientBoostingClassifier(max_iter=200, learning_rate=0.05, max_leaf_nodes=31,
                                              l2_regularization=1.0, class_weight="balanced", random_state=seed)
    raise ValueError(f"no classical model {name!r}; expected one of {CLASSICAL_MODELS}")


def design_matrix(name: str, samples, protocol: str, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows (W * n_offsets, F) of a sample set for model `name`, and the offsets (n_offsets,)."""
    offsets = future_offsets(protocol, horizon)
    boxes = window_boxes(samples)
    rows = extrapolated_rows(boxes, offsets) if name == "constant_velocity" else boosted_rows(boxes, offsets)
    return rows, offsets


def row_targets(samples, protocol: str, n_offsets: int) -> np.ndarray:
    """Row labels (W * n_offsets,): per-frame future labels (paper) or the window label repeated (benchmark)."""
    future = samples.future_targets()  # (W, K)
    if protocol == "benchmark":
        return np.repeat(future[:, -1], n_offsets)
    return future.reshape(-1)


def probabilities(fitted: dict[str, Any], samples, horizon_frames: int | None = None) -> np.ndarray:
    """(W, K) crossing probabilities of a fitted classical model (a dict as `run_classical` stores it)."""
    protocol, horizon = fitted["protocol"], int(fitted["horizon_frames"])
    horizon = horizon if horizon_frames is None else int(horizon_frames)
    if len(samples) == 0:
        return np.zeros((0, horizon))
    if fitted["model"] == "boosted_switching":
        prob = switching_probabilities(fitted["estimator"], samples, protocol, horizon)
    else:
        rows, offsets = design_matrix(fitted["model"], samples, protocol, horizon)
        prob = fitted["estimator"].predict_proba(rows)[:, 1].reshape(len(samples), len(offsets))  # (W, n_offsets)
    return prob.mean(axis=1, keepdims=True) if protocol == "benchmark" else prob


def _atomic(path: Path, write) -> None:
    temporary = path.with_name(f".{path.name}.tmp")
    write(temporary)
    os.replace(temporary, path)


def run_classical(cfg: TrainConfig) -> dict[str, Any]:
    """Fit a classical baseline on the train split, score val; writes the run directory like `train.run`.

    Files: config.json (the same nested format: train, model, cache, max_objects, fps, window
    counts), model.joblib (the estimator), model.pt (config only), metrics.csv (one row).
    """
    from stipgraph.graphmodel.cache_reader import open_cache  # evaluate/train import this module
    from stipgraph.graphmodel.evaluate import CHECKPOINT_FILE, CONFIG_FILE, cache_identity, split_metrics
    from stipgraph.graphmodel.train import METRIC_COLUMNS, METRICS_FILE, TRAINING_SPLITS, split_samples

    try:
        cfg = cfg.resolved()
    except ValueError as error:
        raise InputError(str(error)) from None
    if cfg.model not in CLASSICAL_MODELS:
        raise InputError(f"{cfg.model!r} is not a classical model ({', '.join(CLASSICAL_MODELS)})")
    started = time.perf_counter()
    gate_set = None  # boosted_switching, paper protocol: denser train windows for its recogniser
    with open_cache(cfg.cache) as cache:
        identity = cache_identity(cache)
        fps = float(cache.fps)
        train_set, val_set = (split_samples(cache, cfg, split) for split in TRAINING_SPLITS)
        if cfg.model == "boosted_switching" and cfg.protocol == "paper":
            gate_set = split_samples(cache, cfg, "train", cfg.gate_stride_frames)
    if np.unique(train_set.future_targets()).size < 2:
        raise InputError(f"the train split has a single class; cannot fit {cfg.model}", path=cfg.cache)
    with threadpool_limits(max(1, cfg.num_threads)):
        if cfg.model == "boosted_switching":
            estimator: Any = fit_switching(train_set, cfg.protocol, cfg.horizon_frames, cfg.seed, gate_set,
                                           cfg.gate_bags)
        else:
            rows, offsets = design_matrix(cfg.model, train_set, cfg.protocol, cfg.horizon_frames)
            estimator = make_estimator(cfg.model, cfg.seed).fit(rows, row_targets(train_set, cfg.protocol,
                                                                                  len(offsets)))
    features = ("pedestrian box (from context_spatial) and scene context" if cfg.model == "boosted_switching"
                else "pedestrian box (from context_spatial)")
    model_config = {"model": cfg.model, "protocol": cfg.protocol, "horizon_frames": cfg.horizon_frames,
                    "obs_frames": cfg.obs_frames, "features": features}
    fitted = dict(model_config, estimator=estimator)
    val = split_metrics(cfg.protocol, val_set, probabilities(fitted, val_set))

    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    run_config = {
        "train": cfg.to_dict(),
        "model": model_config,
        "cache": identity,
        "max_objects": int(train_set.max_objects),
        "fps": fps,
        "train_windows": len(train_set),
        "val_windows": len(val_set),
    }
    _atomic(out / CONFIG_FILE, lambda path: path.write_text(json.dumps(run_config, indent=2) + "\n"))
    _atomic(out / ESTIMATOR_FILE, lambda path: joblib.dump(fitted, path))
    _atomic(out / CHECKPOINT_FILE, lambda path: torch.save({"state_dict": {}, "config": run_config, "epoch": 1}, path))
    seconds = time.perf_counter() - started
    row = {"epoch": 1, "train_loss": None, "val_loss": None, "val_auc": val["auc"],
           "val_accuracy_mean": val["accuracy_mean"], "val_accuracy_last": val["accuracy_last"], "val_f1": val["f1"],
           "val_ece": val["ece"], "seconds": seconds, "best": 1}

    def write_metrics(path: Path) -> None:
        with open(path, "w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(METRIC_COLUMNS)
            writer.writerow(["" if row.get(c) is None else row.get(c) for c in METRIC_COLUMNS])

    _atomic(out / METRICS_FILE, write_metrics)
    return {"run_dir": str(out), "best_epoch": 1, "val": val, "history": [row], "train_windows": len(train_set),
            "val_windows": len(val_set), "seconds": seconds}


def predict_classical(run_dir: str | Path, samples, horizon_frames: int | None = None) -> np.ndarray:
    """(W, K) probabilities of a classical run directory (or a file inside it) on a `SampleSet`."""
    run_dir = Path(run_dir)
    run_dir = run_dir.parent if run_dir.is_file() else run_dir
    path = run_dir / ESTIMATOR_FILE
    if not path.is_file():
        raise InputError("missing; is this a classical run directory written by `stipgraph train`?", path=path)
    fitted = joblib.load(path)
    if fitted.get("model") == "boosted_switching" and not isinstance(fitted["estimator"].get("gate", []), list):
        raise InputError("a boosted_switching run fitted by an older stipgraph (one recogniser); train it again",
                         path=path)
    if samples.protocol != fitted["protocol"]:
        fitted = dict(fitted, protocol=samples.protocol)
    return probabilities(fitted, samples, horizon_frames)
