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

With `--appearance` (orientation or all), `boosted` and `boosted_switching` (its experts and
recogniser) also read the appearance columns (`tasks.appearance`: the flags and a known column per
group) of the observed frames `APPEARANCE_LAGS` before the last one; fitting hides them (as
unknown) on a random `appearance_dropout` share of the train windows, so the model also serves
boxes whose appearance is not known. `constant_velocity` reads the box alone.

`fit` returns a plain dict (the config's fields and `estimator`: scikit-learn estimators, lists,
dicts and numbers) that `graphmodel.training.rundir` stores in skops' safe format, never as a pickle.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from sklearn.ensemble import HistGradientBoostingClassifier
from sklearn.linear_model import LogisticRegression
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from threadpoolctl import threadpool_limits

from stipgraph.graphmodel.settings.config import (
    APPEARANCE_CHOICES,
    DERIVED,
    config_from_dict,
    config_to_dict,
    setting,
)

VELOCITY_LAG_FRAMES = 5  # constant velocity: mean velocity over the last 5 frame steps
MOTION_LAGS = (1, 3, 5, 10, 15)  # boosted: backward-difference lags in frames
BENCHMARK_OFFSETS = (30, 45, 60)  # benchmark: frames ahead the event lies (the protocol's range)
APPEARANCE_LAGS = (0, 5, 10, 15, 29)  # --appearance: frames before the last observed one whose columns are read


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


def appearance_features(samples) -> np.ndarray | None:
    """The appearance columns (W, len(APPEARANCE_LAGS) * width) of each window's observed frames APPEARANCE_LAGS
    before its last one (clipped to the window's first), 0 where hidden; None when the set has none."""
    width = getattr(samples, "appearance_width", 0)
    if not width:
        return None
    rows = []
    for index in range(len(samples.windows)):
        columns = samples.window_appearance(index)  # (T, width)
        rows.append(columns[[max(len(columns) - 1 - lag, 0) for lag in APPEARANCE_LAGS]].reshape(-1))
    return np.stack(rows).astype(np.float64) if rows else np.zeros((0, len(APPEARANCE_LAGS) * width))


def boosted_rows(boxes: np.ndarray, offsets: np.ndarray, appearance: np.ndarray | None = None) -> np.ndarray:
    """One row (W * K, F + 1) per window and future offset: the window's motion features (and `appearance`
    features, when given) and the offset."""
    features = motion_features(boxes)  # (W, F)
    if appearance is not None:
        features = np.concatenate([features, appearance], axis=1)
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
    """Window features (W, F) of `boosted_switching`: box motion, scene context and, when the set has them,
    the appearance features."""
    appearance = appearance_features(samples)
    return np.concatenate([motion_features(window_boxes(samples)), context_features(samples)]
                          + ([] if appearance is None else [appearance]), axis=1)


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
    """An unfitted scikit-learn estimator: the logistic regression of `constant_velocity`, or the
    gradient boosting every other classical model fits."""
    if name == "constant_velocity":
        return make_pipeline(StandardScaler(), LogisticRegression(class_weight="balanced", max_iter=1000))
    return HistGradientBoostingClassifier(max_iter=200, learning_rate=0.05, max_leaf_nodes=31,
                                          l2_regularization=1.0, class_weight="balanced", random_state=seed)


def design_matrix(name: str, samples, protocol: str, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows (W * n_offsets, F) of a sample set for model `name`, and the offsets (n_offsets,)."""
    offsets = future_offsets(protocol, horizon)
    boxes = window_boxes(samples)
    rows = (extrapolated_rows(boxes, offsets) if name == "constant_velocity"
            else boosted_rows(boxes, offsets, appearance_features(samples)))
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
    groups = APPEARANCE_CHOICES[fitted.get("appearance", "none")]
    if tuple(getattr(samples, "appearance_groups", ())) != groups:
        raise ValueError(f"the model reads the appearance groups {list(groups)}, the windows hold "
                         f"{list(getattr(samples, 'appearance_groups', ()))}")
    if len(samples) == 0:
        return np.zeros((0, horizon))
    if fitted["model"] == "boosted_switching":
        prob = switching_probabilities(fitted["estimator"], samples, protocol, horizon)
    else:
        rows, offsets = design_matrix(fitted["model"], samples, protocol, horizon)
        prob = fitted["estimator"].predict_proba(rows)[:, 1].reshape(len(samples), len(offsets))  # (W, n_offsets)
    return prob.mean(axis=1, keepdims=True) if protocol == "benchmark" else prob


FEATURE_DESCRIPTIONS = {
    "constant_velocity": "pedestrian box (from context_spatial)",
    "boosted": "pedestrian box (from context_spatial)",
    "boosted_switching": "pedestrian box (from context_spatial) and scene context",
}


@dataclass
class ClassicalConfig:
    """A classical model of the crossing task: its registry name and the windows it was fitted on."""

    model: str = setting(roles=(DERIVED,))  # every field comes from the run: constant_velocity and boosted
    protocol: str = setting(roles=(DERIVED,))  # have no settings of their own
    horizon_frames: int = setting(roles=(DERIVED,))
    obs_frames: int = setting(roles=(DERIVED,))
    features: str = setting("", roles=(DERIVED,))  # what the model reads, in words
    appearance: str = setting("none", roles=(DERIVED,))  # the run's --appearance (none: boxes and scene alone)
    appearance_dropout: float = setting(0.0, roles=(DERIVED,))  # share of train windows fitted with it hidden

    def __post_init__(self) -> None:
        if self.appearance != "none" and self.model == "constant_velocity":
            raise ValueError("model constant_velocity extrapolates the box alone; --appearance does not apply to it")
        described = FEATURE_DESCRIPTIONS.get(self.model, "")
        if self.appearance != "none":
            described += f", {self.appearance} appearance flags of {len(APPEARANCE_LAGS)} observed frames"
        self.features = self.features or described

    @classmethod
    def for_run(cls, name: str, architecture: dict[str, Any], facts: dict[str, Any], horizon_frames: int):
        return cls(model=name, protocol=str(facts["protocol"]), horizon_frames=int(horizon_frames),
                   obs_frames=int(facts["obs_frames"]), appearance=str(facts.get("appearance", "none")),
                   appearance_dropout=float(facts.get("appearance_dropout", 0.0)), **architecture)

    @property
    def gate_stride(self) -> int | None:
        """Stride of the denser train windows the recogniser is fitted on (None: the model has none)."""
        return None

    def to_dict(self) -> dict[str, Any]:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]):
        return config_from_dict(cls, data)


@dataclass
class SwitchingConfig(ClassicalConfig):
    """`boosted_switching`: a classical config plus its recogniser's windows and bootstrap fits."""

    gate_stride_frames: int = 3  # paper protocol: stride of the train windows fitting the recogniser
    gate_bags: int = 5  # recogniser estimators, each on a bootstrap sample of the train videos

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("gate_stride_frames", "gate_bags"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive whole number, not {value!r}")

    @property
    def gate_stride(self) -> int | None:
        return self.gate_stride_frames if self.protocol == "paper" else None


def fit(config: ClassicalConfig, train_set, gate_set=None, seed: int = 0, num_threads: int = 1) -> dict[str, Any]:
    """The fitted model as a plain dict: the config's fields and `estimator` (see `probabilities`).

    `gate_set`: the denser train windows of `config.gate_stride` for the switching recogniser. With
    appearance columns, a random `config.appearance_dropout` share of each set's windows is fitted with
    them hidden (drawn from `seed`).
    """
    if getattr(train_set, "appearance_width", 0) and config.appearance_dropout > 0:
        rng = np.random.default_rng(seed)
        train_set = train_set.hidden_appearance(rng.random(len(train_set)) < config.appearance_dropout)
        if gate_set is not None:
            gate_set = gate_set.hidden_appearance(rng.random(len(gate_set)) < config.appearance_dropout)
    with threadpool_limits(max(1, num_threads)):
        if config.model == "boosted_switching":
            estimator: Any = fit_switching(train_set, config.protocol, config.horizon_frames, seed, gate_set,
                                           config.gate_bags)
        else:
            rows, offsets = design_matrix(config.model, train_set, config.protocol, config.horizon_frames)
            estimator = make_estimator(config.model, seed).fit(rows, row_targets(train_set, config.protocol,
                                                                                 len(offsets)))
    return dict(config.to_dict(), estimator=estimator)
