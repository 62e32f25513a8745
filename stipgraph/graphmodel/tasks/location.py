"""The location task: a feature cache -> location-centric samples (one window per span of video frames),
the trapezoid losses, and the metrics of "will any pedestrian be crossing inside the trapezoid".

Inputs per observed frame: the video's context row (the ego-view centre node) and one node per
track box of that frame, of every track kind alike (kind is never an input): the track's
pedestrian feature row followed by `NODE_GEOMETRY_FIELDS`, computed from its boxes only (foot
point, size, where it lies relative to the trapezoid, causal foot velocity). At most `max_nodes`
per frame, the nearest to the trapezoid (distance of the foot point, ties by index order).
Targets come from `location_windows.frame_occupancy` (behaviour `cross` labels) and are never inputs.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from typing import Any, Iterator

import numpy as np
import torch

from stipgraph.errors import InputError
from stipgraph.graphmodel.scoring.calibrate import apply_temperature
from stipgraph.graphmodel.settings.config import EvalConfig, LocationTrainConfig
from stipgraph.graphmodel.scoring.metrics import binary_metrics
from stipgraph.location_protocol import (
    LabelledTrack,
    LocationWindow,
    cumulative_targets,
    foot_points,
    frame_occupancy,
    location_windows,
    nearest_offsets,
    points_in_polygon,
    trapezoid_polygon,
    window_future,
)
from stipgraph.graphmodel.tasks.losses import masked_bce, positive_weight
from stipgraph.graphmodel.tasks.statistics import mean_std

PROTOCOL = "location"

NODE_GEOMETRY_FIELDS = ("foot_x", "foot_y", "box_w", "box_h", "inside", "distance", "to_trapezoid_x",
                        "to_trapezoid_y", "vel5_foot_x", "vel5_foot_y")
"""Box-only node columns after the pedestrian feature: foot point and box size (image fractions),
foot point inside the trapezoid (0/1), its distance and vector to the nearest trapezoid point,
foot velocity in image fractions per second since the latest box >= 5 frames earlier (the
track's first box while none is that old; 0 at the first box), clipped to +-2."""
LOCATION_INPUT_KEYS = ("context", "nodes", "node_mask")
"""Model inputs: (B, T, Dc), (B, T, N, Dn), (B, T, N) bool."""


def node_geometry(frames: np.ndarray, boxes: np.ndarray, width: float, height: float, fps: float,
                  polygon: np.ndarray) -> np.ndarray:
    """(L, 10) `NODE_GEOMETRY_FIELDS` of one track's boxes (L, 4) pixels at frames (L,), causal."""
    frames = np.asarray(frames, dtype=np.int64)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    foot = foot_points(boxes, width, height)  # (L, 2)
    size = np.stack([(boxes[:, 2] - boxes[:, 0]) / width, (boxes[:, 3] - boxes[:, 1]) / height], axis=-1)  # (L, 2)
    offsets = nearest_offsets(foot, polygon)  # (L, 2)
    inside = points_in_polygon(foot, polygon).astype(np.float64)[:, None]  # (L, 1)
    distance = np.linalg.norm(offsets, axis=-1, keepdims=True)  # (L, 1)
    earlier = np.maximum(np.searchsorted(frames, frames - 5, side="right") - 1, 0)  # (L,)
    elapsed = (frames - frames[earlier]).astype(np.float64) / fps  # (L,)
    moved = foot - foot[earlier]  # (L, 2)
    velocity = np.where(elapsed[:, None] > 0, moved / np.maximum(elapsed, 1e-9)[:, None], 0.0)
    velocity = np.clip(velocity, -2.0, 2.0)  # (L, 2)
    return np.concatenate([foot, size, inside, distance, offsets, velocity], axis=-1).astype(np.float32)


@dataclass
class VideoSamples:
    """One video's inputs and targets, in memory; nodes are ragged rows by frame, nearest first."""

    context: np.ndarray  # (F, Dc) float32
    node_offsets: np.ndarray  # (F+1,) int64
    nodes: np.ndarray  # (M, Dn) float32, at most max_nodes per frame
    occupancy: np.ndarray  # (F,) int8 targets: 1, 0, -1 unknown
    inside_any: np.ndarray  # (F,) bool: some box's foot point inside (inputs only: the trivial baseline)


def load_video_samples(cache, video: str, rows: Sequence[dict], trapezoid: Sequence[float], max_nodes: int,
                       fps: float) -> VideoSamples:
    """Read every track of one video from an open `FeatureCache`; `rows` are its index rows in index order."""
    polygon = trapezoid_polygon(trapezoid)
    context = np.asarray(cache.load_context(video), dtype=np.float32)
    n_frames = len(context)
    width, height = cache.video_size(video)
    labelled, frame_ids, features, distances, insides = [], [], [], [], []
    for row in rows:
        arrays = cache.load_track(video, row["track"])
        frames = np.asarray(arrays.frames, dtype=np.int64)
        cross = arrays.labels.get("cross")
        if row["kind"] == "beh" and cross is not None:
            labelled.append(LabelledTrack(frames=frames, boxes=arrays.boxes, cross=cross))
        geometry = node_geometry(frames, arrays.boxes, width, height, fps, polygon)  # (L, 10)
        frame_ids.append(frames)
        features.append(np.concatenate([np.asarray(arrays.pedestrian, np.float32), geometry], axis=-1))
        distances.append(geometry[:, NODE_GEOMETRY_FIELDS.index("distance")])
        insides.append(geometry[:, NODE_GEOMETRY_FIELDS.index("inside")] > 0)
    node_dim = cache.pedestrian_dim + len(NODE_GEOMETRY_FIELDS)
    frame_of = np.concatenate(frame_ids) if frame_ids else np.zeros(0, np.int64)  # (M0,)
    rows_all = np.concatenate(features) if features else np.zeros((0, node_dim), np.float32)  # (M0, Dn)
    distance = np.concatenate(distances) if distances else np.zeros(0, np.float32)  # (M0,)
    inside = np.concatenate(insides) if insides else np.zeros(0, bool)  # (M0,)
    inside_any = np.zeros(n_frames, dtype=bool)
    inside_any[frame_of[inside]] = True
    order = np.lexsort((np.arange(len(frame_of)), distance, frame_of))  # by frame, then distance, then index order
    frame_of, rows_all = frame_of[order], rows_all[order]
    counts = np.bincount(frame_of, minlength=n_frames)  # (F,)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])  # (F,)
    rank = np.arange(len(frame_of)) - first[frame_of]  # (M0,)
    keep = rank < max_nodes
    kept_counts = np.minimum(counts, max_nodes)
    return VideoSamples(
        context=context,
        node_offsets=np.concatenate([[0], np.cumsum(kept_counts)]).astype(np.int64),
        nodes=rows_all[keep],
        occupancy=frame_occupancy(n_frames, labelled, width, height, trapezoid),
        inside_any=inside_any,
    )


class LocationSampleSet:
    """Location-centric windows of one split (or several) of an open cache, ready to batch.

    A video belongs to the split of its tracks' index rows (a video without tracks to none);
    `videos`, if given, keeps only those videos.
    """

    def __init__(self, cache, split: str | Sequence[str], obs_frames: int, horizon_frames: int, stride_frames: int,
                 trapezoid: Sequence[float], max_nodes: int, videos: Collection[str] | None = None):
        wanted = {split} if isinstance(split, str) else set(split)
        self.max_nodes = int(max_nodes)
        self.node_dim = cache.pedestrian_dim + len(NODE_GEOMETRY_FIELDS)
        self.context_dim = cache.context_dim
        by_video: dict[str, list[dict]] = {}
        for row in cache.index:
            by_video.setdefault(row["video"], []).append(row)
        self.videos: dict[str, VideoSamples] = {}
        self.windows: list[LocationWindow] = []
        for video in sorted(by_video):
            rows = by_video[video]
            splits = {row["split"] for row in rows}
            if len(splits) > 1:
                raise InputError(f"tracks of video {video!r} are in several splits {sorted(splits)}", cache.path)
            if not splits & wanted or (videos is not None and video not in videos):
                continue
            samples = load_video_samples(cache, video, rows, trapezoid, max_nodes, float(cache.fps))
            self.videos[video] = samples
            self.windows += location_windows(video, samples.occupancy, obs_frames, horizon_frames, stride_frames)

    def __len__(self) -> int:
        return len(self.windows)

    def feature_stats(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Mean and std of the context (every frame) and of the nodes (every kept row) of the loaded videos."""
        videos = list(self.videos.values())
        return {"context": mean_std([v.context for v in videos], self.context_dim),
                "nodes": mean_std([v.nodes for v in videos], self.node_dim)}

    def labels(self) -> np.ndarray:
        """(W,) int64 window labels: occupied within the horizon."""
        return np.array([w.label for w in self.windows], dtype=np.int64)

    def onset(self) -> np.ndarray:
        """(W,) bool: the last observed frame is not occupied."""
        return np.array([w.onset for w in self.windows], dtype=bool)

    def frame_targets(self) -> np.ndarray:
        """(W, K) int8 per-future-frame occupancy (-1 unknown)."""
        return np.stack([window_future(self.videos[w.video].occupancy, w) for w in self.windows])

    def inside_now(self) -> np.ndarray:
        """(W,) bool trivial baseline: some box's foot point is inside at the last observed frame."""
        return np.array([self.videos[w.video].inside_any[w.stop - 1] for w in self.windows], dtype=bool)

    def batch(self, indices: Sequence[int]) -> dict[str, torch.Tensor]:
        """Inputs (LOCATION_INPUT_KEYS), targets and `index` of the windows at `indices`."""
        windows = [self.windows[int(i)] for i in indices]
        if not windows:
            raise ValueError("empty batch")
        frames = windows[0].obs
        if any(w.obs != frames or w.horizon != windows[0].horizon for w in windows):
            raise ValueError("windows of one batch must share obs and horizon")
        size = len(windows)
        nodes = np.zeros((size, frames, self.max_nodes, self.node_dim), np.float32)
        mask = np.zeros((size, frames, self.max_nodes), bool)
        context, future = [], []
        for b, window in enumerate(windows):
            video = self.videos[window.video]
            context.append(video.context[window.start : window.stop])
            future.append(window_future(video.occupancy, window))
            offsets = video.node_offsets[window.start : window.stop + 1]
            counts = np.diff(offsets)  # (T,)
            first, last = offsets[0], offsets[-1]
            frame_of_row = np.repeat(np.arange(frames), counts)
            slot = np.arange(last - first) - np.repeat(offsets[:-1] - first, counts)
            nodes[b, frame_of_row, slot] = video.nodes[first:last]
            mask[b, frame_of_row, slot] = True
        future = np.stack(future)  # (B, K)
        cumulative = cumulative_targets(future)  # (B, K)
        return {
            "context": torch.from_numpy(np.stack(context)),  # (B, T, Dc)
            "nodes": torch.from_numpy(nodes),  # (B, T, N, Dn)
            "node_mask": torch.from_numpy(mask),  # (B, T, N)
            "frame": torch.from_numpy(np.clip(future, 0, 1).astype(np.float32)),  # (B, K)
            "frame_mask": torch.from_numpy(future >= 0),  # (B, K)
            "cumulative": torch.from_numpy(np.clip(cumulative, 0, 1).astype(np.float32)),  # (B, K)
            "cumulative_mask": torch.from_numpy(cumulative >= 0),  # (B, K)
            "label": torch.tensor([w.label for w in windows], dtype=torch.float32),  # (B,)
            "index": torch.tensor([int(i) for i in indices], dtype=torch.long),  # (B,)
        }

    def batches(self, batch_size: int, shuffle: bool = False,
                rng: np.random.Generator | None = None) -> Iterator[dict[str, torch.Tensor]]:
        """Consecutive batches over all windows; shuffled with `rng` when asked."""
        order = self.order(shuffle, rng)
        for begin in range(0, len(order), batch_size):
            yield self.batch(order[begin : begin + batch_size])

    def order(self, shuffle: bool = False, rng: np.random.Generator | None = None) -> np.ndarray:
        """The window indices `batches` visits: in order, or shuffled with `rng`."""
        order = np.arange(len(self.windows))
        if shuffle:
            (rng or np.random.default_rng(0)).shuffle(order)
        return order




def _pos_weight(targets: np.ndarray, device: str) -> torch.Tensor:
    return torch.tensor(positive_weight(targets, targets >= 0), device=device)


class LocationLoss:
    """Cumulative (occupied within 1..k) BCE + frame_weight * per-frame BCE, masked where unknown."""

    def __init__(self, cfg: LocationTrainConfig, train_set: LocationSampleSet):
        frames = train_set.frame_targets()  # (W, K) int8, -1 unknown
        self.device = cfg.device
        self.frame_weight = cfg.frame_weight
        self.frame_pos = _pos_weight(frames, cfg.device) if cfg.balanced else None
        self.cumulative_pos = _pos_weight(cumulative_targets(frames), cfg.device) if cfg.balanced else None

    def __call__(self, out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> torch.Tensor:
        batch = {key: value.to(self.device) for key, value in batch.items()}
        loss = masked_bce(out["cumulative_logits"], batch["cumulative"], batch["cumulative_mask"],
                           self.cumulative_pos)
        if self.frame_weight:
            loss = loss + self.frame_weight * masked_bce(out["frame_logits"], batch["frame"], batch["frame_mask"],
                                                          self.frame_pos)
        return loss


def location_inputs(batch: dict[str, torch.Tensor], device: torch.device | str) -> dict[str, torch.Tensor]:
    """The input tensors of a batch (LOCATION_INPUT_KEYS only), on `device`."""
    return {key: batch[key].to(device) for key in LOCATION_INPUT_KEYS}




def _frame_block(frame_true: np.ndarray, frame_prob: np.ndarray) -> dict[str, Any]:
    known = frame_true >= 0  # (W, K)
    flat = binary_metrics(frame_true[known], frame_prob[known])
    correct = (frame_prob > 0.5) == (frame_true == 1)  # (W, K)
    per_frame = [float(correct[known[:, k], k].mean()) if known[:, k].any() else None
                 for k in range(frame_true.shape[1])]
    return {
        "accuracy_mean": flat["accuracy"],
        "accuracy_last": per_frame[-1] if per_frame else None,
        "auc": flat["auc"],
        "f1": flat["f1"],
        "ece": flat["ece"],
        "positive_rate": float((frame_true[known] == 1).mean()) if known.any() else None,
        "accuracy_per_frame": per_frame,
    }


def location_metrics(labels: np.ndarray, prob: np.ndarray, frame_true: np.ndarray, frame_prob: np.ndarray,
                     onset: np.ndarray | None = None) -> dict[str, Any]:
    """Window-label metrics (binary_metrics + positive_rate), accuracy_mean / accuracy_last over the
    per-future-frame occupancy, a `per_frame` block, and the same on the onset subset if given."""
    labels = np.asarray(labels, dtype=np.int64)
    result = binary_metrics(labels, prob)
    result["positive_rate"] = float(labels.mean()) if labels.size else None
    if labels.size:
        frames = _frame_block(np.asarray(frame_true), np.asarray(frame_prob))
    else:
        frames = {key: None for key in ("accuracy_mean", "accuracy_last", "auc", "f1", "ece", "positive_rate")}
        frames["accuracy_per_frame"] = []
    result["accuracy_mean"], result["accuracy_last"] = frames["accuracy_mean"], frames["accuracy_last"]
    result["per_frame"] = frames
    if onset is not None:
        flags = np.asarray(onset, dtype=bool)
        result["onset"] = location_metrics(labels[flags], np.asarray(prob)[flags], np.asarray(frame_true)[flags],
                                           np.asarray(frame_prob)[flags])
    return result


def baseline_metrics(samples: LocationSampleSet) -> dict[str, Any]:
    """The trivial rule "some box's foot point is inside the trapezoid at the last observed frame",
    scored like the model (window label, and every future frame predicted the same), all and onset."""
    rule = samples.inside_now().astype(np.float64)
    frame_true = samples.frame_targets()
    frame_prob = np.repeat(rule[:, None], frame_true.shape[1], axis=1)
    metrics = location_metrics(samples.labels(), rule, frame_true, frame_prob, samples.onset())
    return {"inside_now": metrics}




class LocationTask:
    """The location task's hooks for the one trainer and `evaluate`."""

    name = "location"
    config_class = LocationTrainConfig
    output_keys = ("cumulative_logits", "frame_logits")
    val_columns = ("auc", "accuracy", "f1", "ece", "accuracy_mean", "accuracy_last")

    def sample_set(self, cache, splits: str | Sequence[str], cfg: LocationTrainConfig,
                   videos: Collection[str] | None = None) -> LocationSampleSet:
        """The location windows of `splits`; no window at all is an InputError naming the cache."""
        samples = LocationSampleSet(cache, splits, cfg.obs_frames, cfg.horizon_frames, cfg.stride_frames,
                                    cfg.trapezoid, cfg.max_nodes, videos)
        if not len(samples):
            names = splits if isinstance(splits, str) else ",".join(splits)
            raise InputError(f"no location windows (obs {cfg.obs_frames}, horizon {cfg.horizon_frames}) in "
                             f"split {names!r}", path=cache.path)
        return samples

    def facts(self, cfg: LocationTrainConfig, train_set: LocationSampleSet, cache) -> dict[str, Any]:
        """What the model config needs of the data: the context and node widths."""
        return {"context_dim": int(train_set.context_dim), "node_dim": int(train_set.node_dim)}

    def run_facts(self, cfg: LocationTrainConfig, train_set: LocationSampleSet, cache) -> dict[str, Any]:
        """What a location run records beside its configs: the node columns and the train positive rate."""
        fields = [str(name) for name in cache.attrs["pedestrian_fields"]]
        return {"protocol": PROTOCOL, "node_fields": [*fields, *NODE_GEOMETRY_FIELDS],
                "train_positive_rate": float(train_set.labels().mean())}

    def loss(self, cfg: LocationTrainConfig, train_set: LocationSampleSet) -> LocationLoss:
        return LocationLoss(cfg, train_set)

    def inputs(self, batch: dict[str, torch.Tensor], device) -> dict[str, torch.Tensor]:
        return location_inputs(batch, device)

    def metrics(self, cfg: LocationTrainConfig, samples: LocationSampleSet,
                outputs: dict[str, np.ndarray]) -> dict[str, Any]:
        """Window-label and per-frame metrics of a predictor's logits, all and onset."""
        prob = apply_temperature(outputs["cumulative_logits"][:, -1], 1.0)
        frame_prob = apply_temperature(outputs["frame_logits"], 1.0)
        return location_metrics(samples.labels(), prob, samples.frame_targets(), frame_prob, samples.onset())

    def score(self, metrics: dict[str, Any]) -> tuple[float, float]:
        """Model selection: val AUC of the window label (undefined: -1), ties broken by accuracy."""
        auc = metrics.get("auc")
        return (-1.0 if auc is None else float(auc), float(metrics.get("accuracy") or 0.0))

    def calibration_data(self, cfg: LocationTrainConfig, samples: LocationSampleSet,
                         outputs: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(window-label logits, labels, onset flags) for temperature scaling."""
        return outputs["cumulative_logits"][:, -1], samples.labels(), samples.onset()

    def interval_arrays(self, cfg: LocationTrainConfig, samples: LocationSampleSet, outputs: dict[str, np.ndarray]
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(window labels, their probabilities, video, onset flag) for bootstrap intervals."""
        prob = apply_temperature(outputs["cumulative_logits"][:, -1], 1.0)
        return samples.labels(), prob, np.array([w.video for w in samples.windows]), samples.onset()

    def eval_config(self, run_cfg: LocationTrainConfig, eval_cfg: EvalConfig, horizon: int) -> LocationTrainConfig:
        """The run's settings with what `eval` may override: the stride and the horizon."""
        for name in ("protocol", "subset"):
            if getattr(eval_cfg, name) is not None:
                raise InputError(f"--{name} does not apply to a location run (it has its own protocol)")
        return dataclasses.replace(run_cfg, horizon_frames=horizon,
                                   stride_frames=int(eval_cfg.stride_frames or run_cfg.stride_frames))

    def describe(self, cfg: LocationTrainConfig) -> dict[str, Any]:
        """The settings that name a location run's windows (calibration records carry them)."""
        return {"protocol": PROTOCOL}

    def result_head(self, cfg: LocationTrainConfig) -> dict[str, Any]:
        return {"protocol": PROTOCOL}

    def result_tail(self, cfg: LocationTrainConfig, samples: LocationSampleSet,
                    outputs: dict[str, np.ndarray]) -> dict[str, Any]:
        return {"baselines": baseline_metrics(samples), "obs_frames": int(cfg.obs_frames),
                "stride_frames": int(cfg.stride_frames), "trapezoid": list(cfg.trapezoid),
                "max_nodes": int(cfg.max_nodes)}


LOCATION = LocationTask()
