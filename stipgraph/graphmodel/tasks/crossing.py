"""The crossing task: a feature cache and a crossing config -> protocol windows as sample sets, the
window loss, and the protocol's metrics and calibration data of (W, K) future crossing logits.

Windows come from the cache index by split (or by video, for cross-validation); inputs only from
feature arrays, boxes and the appearance flags a run chose (`crossing_samples`, `appearance`), never from
labels, track kinds or attributes.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Collection, Sequence
from typing import Any

import numpy as np
import torch
from torch.nn import functional as F

from stipgraph.errors import InputError
from stipgraph.graphmodel.models.layers import switching_branch_logits
from stipgraph.graphmodel.scoring.calibrate import apply_temperature
from stipgraph.graphmodel.scoring.metrics import benchmark_metrics, paper_metrics
from stipgraph.graphmodel.settings.config import CrossingTrainConfig, EvalConfig, aux_loss_weights
from stipgraph.graphmodel.tasks.appearance import appearance_width, check_cache_groups
from stipgraph.graphmodel.tasks.crossing_samples import INPUT_KEYS, TARGET_KEYS, SampleSet
from stipgraph.graphmodel.tasks.losses import masked_bce, positive_weight
from stipgraph.protocols import PROTOCOLS, SUBSETS, Window, make_windows

OUTPUT_KEYS = ("future_logits",)
"""What a crossing predictor returns: future crossing logits (W, K)."""
VAL_COLUMNS = ("auc", "accuracy_mean", "accuracy_last", "f1", "ece")
"""The val metrics a crossing run logs per epoch."""


def split_windows(cache, splits: str | Sequence[str], cfg: CrossingTrainConfig,
                  videos: Collection[str] | None = None) -> list[Window]:
    """Protocol windows (cfg's protocol, obs, horizon, subset, stride) over the tracks of `splits` of
    the cache index, in index order; `videos`, if given, keeps only their tracks."""
    tracks = cache.track_targets(split=splits, videos=videos)
    return make_windows(tracks, cfg.protocol, cfg.obs_frames, cfg.horizon_frames, subset=cfg.subset,
                        stride_frames=cfg.stride_frames)


def sample_set(cache, splits: str | Sequence[str], cfg: CrossingTrainConfig, videos: Collection[str] | None = None,
               path=None) -> SampleSet:
    """The protocol windows of `splits` as a SampleSet, with the appearance groups of `cfg.appearance` (a cache
    without them is an InputError); no window at all is an InputError naming the cache."""
    groups = check_cache_groups(cache, cfg.appearance)
    windows = split_windows(cache, splits, cfg, videos)
    if not windows:
        names = splits if isinstance(splits, str) else ",".join(splits)
        if videos is None and not cache.track_targets(split=splits):
            present = [name for name in ("train", "val", "test") if cache.track_targets(split=name)]
            raise InputError(f"has no videos in split {names!r} (it has {', '.join(present) or 'none'}; the bundled "
                             "JAAD annotations hold train and val alone); give --split "
                             f"{present[-1] if present else 'val'}", path=path or cache.path)
        subset = f", subset {cfg.subset}" if cfg.protocol == "benchmark" else ""
        raise InputError(f"no {cfg.protocol} windows (obs {cfg.obs_frames}, horizon {cfg.horizon_frames}{subset}) in "
                         f"split {names!r}; shorter --obs or --horizon give more", path=path or cache.path)
    return SampleSet(cache, windows, cfg.protocol, max_objects=cache.max_objects, resident_mb=cfg.resident_mb,
                     appearance=groups, appearance_dropout=cfg.appearance_dropout)


def model_inputs(batch: dict[str, torch.Tensor], device: torch.device | str) -> dict[str, torch.Tensor]:
    """The input tensors of a batch (INPUT_KEYS only), on `device`."""
    return {key: batch[key].to(device) for key in INPUT_KEYS}


def scored_columns(protocol: str, values: np.ndarray) -> np.ndarray:
    """The (W, K) columns a protocol scores: all K (paper) or frame K alone, (W,) (benchmark)."""
    return values[:, -1] if protocol == "benchmark" else values


def split_targets(protocol: str, samples: SampleSet, horizon: int) -> np.ndarray:
    """Ground truth matching `scored_columns`: (W, horizon) future labels, or (W,) window labels."""
    if protocol == "benchmark":
        return np.array([w.label for w in samples.windows], dtype=np.int64)
    return samples.future_targets()[:, :horizon]


def split_metrics(protocol: str, samples: SampleSet, future_prob: np.ndarray) -> dict[str, Any]:
    """Protocol metrics of (W, K) probabilities; the benchmark scores frame K of each window."""
    onset = np.array([w.onset for w in samples.windows], dtype=bool)
    if protocol == "benchmark":
        labels = np.array([w.label for w in samples.windows], dtype=np.int64)
        return benchmark_metrics(labels, future_prob[:, -1], onset=onset)
    horizon = future_prob.shape[1]
    return paper_metrics(samples.future_targets()[:, :horizon], future_prob, onset)


class WindowLoss:
    """Future + observed_weight * observed + aux_weight * auxiliary BCE; crossing terms class-balanced.

    With `onset_weight` w != 1 the future term is a weighted mean in which each onset window (one
    not crossing at its last observed frame) counts w times (with the switching head's teacher
    loss: the start branch's term counts w times): onset is derived from targets, so it only
    weighs the loss and never reaches the model.

    Without `aux_weights` the auxiliary term is one BCE pooled over every known auxiliary target;
    with them it is the sum of per-name BCEs weighted by `config.aux_loss_weights` (total aux_weight).
    """

    def __init__(self, cfg: CrossingTrainConfig, train_set: SampleSet):
        observed, observed_mask = train_set.observed_targets()
        self.future_pos = torch.tensor(positive_weight(train_set.future_targets()), device=cfg.device)
        self.observed_pos = torch.tensor(positive_weight(observed, observed_mask), device=cfg.device)
        self.observed_weight = cfg.observed_weight
        self.onset_weight = float(cfg.onset_weight)
        self.switching_teacher = cfg.switching_loss == "teacher"
        self.aux_weight = cfg.aux_weight
        relative = cfg.aux_weights
        self.aux_name_weights = None if relative is None else aux_loss_weights(cfg.aux_weight, relative)

    def _teacher_loss(self, out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Switching head trained branch by branch: the start branch on windows not crossing at the
        last observed frame, the stay branch on those crossing, the now logit on that frame's label.
        A window whose last label is unknown (a bystander of the benchmark's `all` set) counts as
        not crossing, as in `boosted_switching`: it trains the start branch, not the now logit."""
        future = batch["future"]
        started, stayed = switching_branch_logits(out["hazard_logits"][:, : future.shape[1]])
        last, known = batch["observed"][:, -1], batch["observed_mask"][:, -1]  # (B,)
        crossing = (known & (last == 1))[:, None].expand_as(future)
        onset = ~crossing
        loss = (self.onset_weight * masked_bce(started, future, onset, self.future_pos)
                + masked_bce(stayed, future, crossing, None))
        return loss + masked_bce(out["now_logits"].squeeze(-1), last, known, self.observed_pos)

    def __call__(self, out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> torch.Tensor:
        batch = {key: batch[key].to(self.future_pos.device) for key in TARGET_KEYS}
        future = batch["future"]
        logits = out["future_logits"][:, : future.shape[1]]
        if self.switching_teacher and "hazard_logits" in out:
            loss = self._teacher_loss(out, batch)
        elif self.onset_weight == 1.0:
            loss = F.binary_cross_entropy_with_logits(logits, future, pos_weight=self.future_pos)
        else:  # onset windows (not crossing at the last observed frame) weigh more; a target used as a weight only
            per_window = torch.where(batch["onset"], self.onset_weight, 1.0).to(logits.dtype)  # (B,)
            elements = F.binary_cross_entropy_with_logits(logits, future, pos_weight=self.future_pos, reduction="none")
            loss = (elements * per_window[:, None]).sum() / (per_window.sum() * future.shape[1])
        if self.observed_weight:
            loss = loss + self.observed_weight * masked_bce(out["observed_logits"], batch["observed"],
                                                             batch["observed_mask"], self.observed_pos)
        if self.aux_name_weights is not None:
            for column, weight in enumerate(self.aux_name_weights):
                if weight:
                    loss = loss + weight * masked_bce(out["aux_logits"][..., column], batch["aux"][..., column],
                                                       batch["aux_mask"][..., column], None)
        elif self.aux_weight:
            loss = loss + self.aux_weight * masked_bce(out["aux_logits"], batch["aux"], batch["aux_mask"], None)
        return loss


class CrossingTask:
    """The crossing task's hooks for the one trainer, `evaluate`, `cv` and `ensemble`."""

    name = "crossing"
    config_class = CrossingTrainConfig
    output_keys = OUTPUT_KEYS
    val_columns = VAL_COLUMNS

    def sample_set(self, cache, splits: str | Sequence[str], cfg: CrossingTrainConfig,
                   videos: Collection[str] | None = None) -> SampleSet:
        return sample_set(cache, splits, cfg, videos)

    def facts(self, cfg: CrossingTrainConfig, train_set: SampleSet, cache) -> dict[str, Any]:
        """What a model config needs of the data: the cache's dims (the pedestrian's with the appearance columns),
        its class count, the windows, the appearance groups read and their training dropout."""
        identity = cache.identity()
        return {**identity, "n_object_classes": int(train_set.n_object_classes),
                "pedestrian_dim": int(identity["pedestrian_dim"]) + appearance_width(cfg.appearance_groups),
                "appearance_width": appearance_width(cfg.appearance_groups),
                "protocol": cfg.protocol, "obs_frames": int(cfg.obs_frames), "appearance": cfg.appearance,
                "appearance_dropout": float(cfg.appearance_dropout) if cfg.appearance_groups else 0.0}

    def run_facts(self, cfg: CrossingTrainConfig, train_set: SampleSet, cache) -> dict[str, Any]:
        """What a crossing run records beside its configs: N, the object slots of its batches."""
        return {"max_objects": int(train_set.max_objects)}

    def loss(self, cfg: CrossingTrainConfig, train_set: SampleSet) -> WindowLoss:
        return WindowLoss(cfg, train_set)

    def inputs(self, batch: dict[str, torch.Tensor], device) -> dict[str, torch.Tensor]:
        return model_inputs(batch, device)

    def metrics(self, cfg: CrossingTrainConfig, samples: SampleSet, outputs: dict[str, np.ndarray]) -> dict[str, Any]:
        """Protocol metrics of a predictor's logits (probabilities at temperature 1)."""
        return split_metrics(cfg.protocol, samples, apply_temperature(outputs["future_logits"], 1.0))

    def score(self, metrics: dict[str, Any]) -> tuple[float, float]:
        """Model selection: val AUC (undefined: -1), ties broken by accuracy_mean."""
        auc = metrics.get("auc")
        return (-1.0 if auc is None else float(auc), float(metrics.get("accuracy_mean") or 0.0))

    def calibration_data(self, cfg: CrossingTrainConfig, samples: SampleSet,
                         outputs: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(scored logits, their labels, onset flags of their windows) for temperature scaling."""
        logits = outputs["future_logits"]
        onset = np.array([w.onset for w in samples.windows], dtype=bool)
        return scored_columns(cfg.protocol, logits), split_targets(cfg.protocol, samples, logits.shape[1]), onset

    def interval_arrays(self, cfg: CrossingTrainConfig, samples: SampleSet, outputs: dict[str, np.ndarray]
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(labels, probabilities, video, onset flag) of the scored predictions, for bootstrap intervals:
        (W, K) per future frame (paper) or (W,) per window (benchmark)."""
        prob = scored_columns(cfg.protocol, apply_temperature(outputs["future_logits"], 1.0))
        labels = split_targets(cfg.protocol, samples, outputs["future_logits"].shape[1])
        videos = np.array([w.video for w in samples.windows])
        return labels, prob, videos, np.array([w.onset for w in samples.windows], dtype=bool)

    def eval_config(self, run_cfg: CrossingTrainConfig, eval_cfg: EvalConfig, horizon: int) -> CrossingTrainConfig:
        """The run's settings with what `eval` overrides: protocol, subset, stride and the horizon."""
        protocol = eval_cfg.protocol or run_cfg.protocol
        subset = eval_cfg.subset or run_cfg.subset
        if protocol not in PROTOCOLS:
            raise InputError(f"unknown protocol {protocol!r}; expected one of {', '.join(PROTOCOLS)}")
        if subset not in SUBSETS:
            raise InputError(f"unknown subset {subset!r}; expected one of {', '.join(SUBSETS)}")
        return dataclasses.replace(run_cfg, protocol=protocol, subset=subset, horizon_frames=horizon,
                                stride_frames=int(eval_cfg.stride_frames or run_cfg.stride_frames))

    def describe(self, cfg: CrossingTrainConfig) -> dict[str, Any]:
        """The settings that name a crossing run's windows (calibration records carry them)."""
        return {"protocol": cfg.protocol, "subset": cfg.subset}

    def result_head(self, cfg: CrossingTrainConfig) -> dict[str, Any]:
        """The keys `eval --json` puts first, then after the metrics."""
        return {"protocol": cfg.protocol}

    def result_tail(self, cfg: CrossingTrainConfig, samples: SampleSet, outputs: dict[str, np.ndarray]) -> dict:
        """The keys after the metrics: the windows' settings, and for a run reading appearance flags which groups
        and whether they were hidden."""
        tail = {"subset": cfg.subset, "obs_frames": int(cfg.obs_frames)}
        if samples.appearance_width:
            tail.update(appearance=cfg.appearance, appearance_hidden=bool(samples.hidden is not None
                                                                            and samples.hidden.all()))
        return tail


CROSSING = CrossingTask()
