"""A feature cache -> location-centric samples, training (run directory) and evaluation (metrics dict, JSON).

Inputs per observed frame: the video's context row (the ego-view centre node) and one node per
track box of that frame, of every track kind alike (kind is never an input): the track's
pedestrian feature row followed by `NODE_GEOMETRY_FIELDS`, computed from its boxes only (foot
point, size, where it lies relative to the trapezoid, causal foot velocity). At most `max_nodes`
per frame, the nearest to the trapezoid (distance of the foot point, ties by index order).
Targets come from `location.frame_occupancy` (behaviour `cross` labels) and are never inputs.
Training reads the train split and keeps the epoch with the best val AUC of the window label;
the test split is read only by an explicit `run_location_eval(..., split="test")`.
"""

from __future__ import annotations

import csv
import dataclasses
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
import torch
from torch.nn import functional as F
from tqdm import tqdm

from stipgraph.errors import InputError
from stipgraph.graphmodel.cache_reader import open_cache
from stipgraph.graphmodel.config import ADJACENCY_NORMS, SPLITS
from stipgraph.graphmodel.evaluate import (
    CHECKPOINT_FILE,
    CONFIG_FILE,
    cache_identity,
    read_checkpoint,
    read_run_config,
    run_paths,
    save_torch_atomic,
    write_json_atomic,
)
from stipgraph.graphmodel.location import (
    DEFAULT_TRAPEZOID,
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
from stipgraph.graphmodel.location_model import LocationGraphModel, LocationModelConfig
from stipgraph.graphmodel.metrics import binary_metrics
from stipgraph.graphmodel.train import METRICS_FILE, evaluate_loss, seed_everything

PROTOCOL = "location"
NODE_GEOMETRY_FIELDS = ("foot_x", "foot_y", "box_w", "box_h", "inside", "distance", "to_trapezoid_x",
                        "to_trapezoid_y", "vel5_foot_x", "vel5_foot_y")
"""Box-only node columns after the pedestrian feature: foot point and box size (image fractions),
foot point inside the trapezoid (0/1), its distance and vector to the nearest trapezoid point,
foot velocity in image fractions per second since the latest box >= 5 frames earlier (the
track's first box while none is that old; 0 at the first box), clipped to +-2."""
LOCATION_INPUT_KEYS = ("context", "nodes", "node_mask")
"""Model inputs: (B, T, Dc), (B, T, N, Dn), (B, T, N) bool."""
LOCATION_METRIC_COLUMNS = ("epoch", "train_loss", "val_loss", "val_auc", "val_accuracy", "val_f1", "val_ece",
                           "val_accuracy_mean", "val_accuracy_last", "seconds", "best")


@dataclass
class LocationTrainConfig:
    """`stipgraph train --model location`: a cache, a run directory and the training recipe."""

    cache: Path
    out: Path
    obs_frames: int = 30  # T
    horizon_frames: int = 30  # K
    stride_frames: int = 10
    trapezoid: tuple[float, ...] = DEFAULT_TRAPEZOID  # x1, y1, ..., x4, y4 normalised
    max_nodes: int = 10  # N peripheral nodes per frame, nearest the trapezoid
    seed: int = 0
    epochs: int = 15
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-4
    hidden_size: int = 64
    edge_dim: int = 32
    graph_layers: int = 2
    shared_graph_weights: bool = True
    adjacency_norm: str = "row"
    dropout: float = 0.1
    frame_weight: float = 0.5  # weight of the per-future-frame loss beside the cumulative (within 1..k) loss
    balanced: bool = False  # class-balance both losses (pos_weight = negatives / positives)
    grad_clip: float = 5.0
    device: str = "cpu"
    num_threads: int = 1
    progress: bool = True

    def resolved(self) -> "LocationTrainConfig":
        """A validated copy (paths as Path, the trapezoid as 8 floats); ValueError if invalid."""
        for name in ("obs_frames", "horizon_frames", "stride_frames", "max_nodes", "epochs", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be positive, not {getattr(self, name)}")
        if self.adjacency_norm not in ADJACENCY_NORMS:
            raise ValueError(f"adjacency_norm must be one of {ADJACENCY_NORMS}, not {self.adjacency_norm!r}")
        if not 0 <= self.graph_layers <= 8:
            raise ValueError(f"graph_layers must be in 0..8, not {self.graph_layers}")
        trapezoid = tuple(float(v) for v in trapezoid_polygon(self.trapezoid).ravel())
        return dataclasses.replace(self, cache=Path(self.cache), out=Path(self.out), trapezoid=trapezoid)

    def to_dict(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        data.update(cache=str(self.cache), out=str(self.out), trapezoid=[float(v) for v in self.trapezoid])
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "LocationTrainConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown LocationTrainConfig fields: {', '.join(unknown)}")
        data = dict(data)
        for key in ("cache", "out"):
            if key in data:
                data[key] = Path(data[key])
        if "trapezoid" in data:
            data["trapezoid"] = tuple(data["trapezoid"])
        return cls(**data)


def mean_std(rows: Sequence[np.ndarray], dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Column mean and std (dim,) float32 over the rows of every array (0 and 1 when there are none)."""
    data = np.concatenate([np.asarray(r, np.float64).reshape(-1, dim) for r in rows]) if rows else np.zeros((0, dim))
    if not len(data):
        return np.zeros(dim, np.float32), np.ones(dim, np.float32)
    return data.mean(axis=0).astype(np.float32), data.std(axis=0).astype(np.float32)


def _fmt(value: Any) -> Any:
    return "" if value is None else (f"{value:.6f}" if isinstance(value, float) else value)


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
    """Location-centric windows of one split of an open cache, ready to batch.

    A video belongs to the split of its tracks' index rows (a video without tracks to none).
    """

    def __init__(self, cache, split: str, obs_frames: int, horizon_frames: int, stride_frames: int,
                 trapezoid: Sequence[float], max_nodes: int):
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
            if split not in splits:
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
        order = np.arange(len(self.windows))
        if shuffle:
            (rng or np.random.default_rng(0)).shuffle(order)
        for begin in range(0, len(order), batch_size):
            yield self.batch(order[begin : begin + batch_size])


def _pos_weight(targets: np.ndarray, device: str) -> torch.Tensor:
    known = targets[targets >= 0]
    positives, negatives = float((known == 1).sum()), float((known == 0).sum())
    return torch.tensor(negatives / positives if positives and negatives else 1.0, device=device)


def _masked_bce(logits: torch.Tensor, targets: torch.Tensor, mask: torch.Tensor,
                pos_weight: torch.Tensor | None) -> torch.Tensor:
    losses = F.binary_cross_entropy_with_logits(logits, targets, pos_weight=pos_weight, reduction="none")
    mask = mask.to(losses.dtype)
    return (losses * mask).sum() / mask.sum().clamp(min=1.0)


class LocationLoss:
    """Cumulative (occupied within 1..k) BCE + frame_weight * per-frame BCE, masked where unknown."""

    def __init__(self, cfg: LocationTrainConfig, train_set: LocationSampleSet):
        frames = train_set.frame_targets()
        self.device = cfg.device
        self.frame_weight = cfg.frame_weight
        self.frame_pos = _pos_weight(frames, cfg.device) if cfg.balanced else None
        self.cumulative_pos = _pos_weight(cumulative_targets(frames), cfg.device) if cfg.balanced else None

    def __call__(self, out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> torch.Tensor:
        batch = {key: value.to(self.device) for key, value in batch.items()}
        loss = _masked_bce(out["cumulative_logits"], batch["cumulative"], batch["cumulative_mask"],
                           self.cumulative_pos)
        if self.frame_weight:
            loss = loss + self.frame_weight * _masked_bce(out["frame_logits"], batch["frame"], batch["frame_mask"],
                                                          self.frame_pos)
        return loss


def location_inputs(batch: dict[str, torch.Tensor], device: torch.device | str) -> dict[str, torch.Tensor]:
    """The input tensors of a batch (LOCATION_INPUT_KEYS only), on `device`."""
    return {key: batch[key].to(device) for key in LOCATION_INPUT_KEYS}


@torch.inference_mode()
def predict_location(model: LocationGraphModel, samples: LocationSampleSet, batch_size: int,
                     horizon_frames: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Probabilities of every window, in window order: window label (W,) and per-future-frame (W, K')."""
    model.eval()
    device = next(model.parameters()).device
    labels, frames = [], []
    for batch in samples.batches(batch_size):
        out = model(**location_inputs(batch, device), horizon_frames=horizon_frames)
        labels.append(torch.sigmoid(out["cumulative_logits"][:, -1]).double().cpu().numpy())
        frames.append(torch.sigmoid(out["frame_logits"]).double().cpu().numpy())
    return np.concatenate(labels), np.concatenate(frames)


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


def _score(metrics: dict[str, Any]) -> tuple[float, float]:
    auc = metrics.get("auc")
    return (-1.0 if auc is None else float(auc), float(metrics.get("accuracy") or 0.0))


def run_location_train(cfg: LocationTrainConfig) -> dict[str, Any]:
    """Train on the train split, keep the epoch with the best val AUC; writes model.pt, config.json,
    metrics.csv under `cfg.out` and returns the run summary."""
    try:
        cfg = cfg.resolved()
    except ValueError as error:
        raise InputError(str(error)) from None
    torch.set_num_threads(max(1, cfg.num_threads))
    seed_everything(cfg.seed)
    started = time.perf_counter()
    with open_cache(cfg.cache) as cache:
        identity = cache_identity(cache)
        fps = float(cache.fps)
        pedestrian_fields = [str(name) for name in cache.attrs["pedestrian_fields"]]
        sets = {}
        for split in ("train", "val"):
            sets[split] = LocationSampleSet(cache, split, cfg.obs_frames, cfg.horizon_frames, cfg.stride_frames,
                                            cfg.trapezoid, cfg.max_nodes)
            if not len(sets[split]):
                raise InputError(f"no location windows (obs {cfg.obs_frames}, horizon {cfg.horizon_frames}) in "
                                 f"split {split!r}", path=cfg.cache)
    train_set, val_set = sets["train"], sets["val"]
    load_seconds = time.perf_counter() - started

    model_cfg = LocationModelConfig(
        context_dim=train_set.context_dim, node_dim=train_set.node_dim, hidden_size=cfg.hidden_size,
        edge_dim=cfg.edge_dim, graph_layers=cfg.graph_layers, shared_graph_weights=cfg.shared_graph_weights,
        adjacency_norm=cfg.adjacency_norm, horizon_frames=cfg.horizon_frames, dropout=cfg.dropout,
    )
    model = LocationGraphModel(model_cfg).to(cfg.device)
    model.set_feature_stats(train_set.feature_stats())
    loss_fn = LocationLoss(cfg, train_set)
    optimiser = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    rng = np.random.default_rng(cfg.seed)

    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    run_config = {
        "protocol": PROTOCOL,
        "train": cfg.to_dict(),
        "model": model_cfg.to_dict(),
        "cache": identity,
        "node_fields": [*pedestrian_fields, *NODE_GEOMETRY_FIELDS],
        "fps": fps,
        "train_windows": len(train_set),
        "val_windows": len(val_set),
        "train_positive_rate": float(train_set.labels().mean()),
    }
    write_json_atomic(out / CONFIG_FILE, run_config)

    val_labels, val_frames, val_onset = val_set.labels(), val_set.frame_targets(), val_set.onset()
    history, best, best_score = [], None, None
    with open(out / METRICS_FILE, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(LOCATION_METRIC_COLUMNS)
        bar = tqdm(range(1, cfg.epochs + 1), desc="train", unit="epoch", file=sys.stderr, disable=not cfg.progress)
        for epoch in bar:
            epoch_start = time.perf_counter()
            model.train()
            total, batches = 0.0, 0
            for batch in train_set.batches(cfg.batch_size, shuffle=True, rng=rng):
                optimiser.zero_grad()
                loss = loss_fn(model(**location_inputs(batch, cfg.device)), batch)
                loss.backward()
                if cfg.grad_clip:
                    torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
                optimiser.step()
                total, batches = total + loss.item(), batches + 1
            val_loss = evaluate_loss(model, val_set, loss_fn, cfg.batch_size, cfg.device, inputs=location_inputs)
            prob, frame_prob = predict_location(model, val_set, cfg.batch_size)
            val = location_metrics(val_labels, prob, val_frames, frame_prob, val_onset)
            score = _score(val)
            improved = best_score is None or score > best_score
            if improved:
                best_score, best = score, {"epoch": epoch, "val": val}
                save_torch_atomic({"state_dict": model.state_dict(), "config": run_config, "epoch": epoch},
                                  out / CHECKPOINT_FILE)
            row = {"epoch": epoch, "train_loss": total / max(batches, 1), "val_loss": val_loss, "val_auc": val["auc"],
                   "val_accuracy": val["accuracy"], "val_f1": val["f1"], "val_ece": val["ece"],
                   "val_accuracy_mean": val["accuracy_mean"], "val_accuracy_last": val["accuracy_last"],
                   "seconds": time.perf_counter() - epoch_start, "best": int(improved)}
            writer.writerow([_fmt(row[c]) for c in LOCATION_METRIC_COLUMNS])
            handle.flush()
            history.append(row)
            bar.set_postfix(loss=f"{row['train_loss']:.3f}", val_auc="-" if val["auc"] is None else f"{val['auc']:.3f}")
    return {
        "run_dir": str(out),
        "protocol": PROTOCOL,
        "best_epoch": best["epoch"],
        "val": best["val"],
        "history": history,
        "train_windows": len(train_set),
        "val_windows": len(val_set),
        "load_seconds": load_seconds,
        "seconds": time.perf_counter() - started,
    }


def load_location_model(state: dict) -> LocationGraphModel:
    """Rebuild the model of a location checkpoint dict and load its weights (train-split stats included)."""
    model = LocationGraphModel(LocationModelConfig.from_dict(state["config"]["model"]))
    model.load_state_dict(state["state_dict"])
    return model.eval()


def run_location_eval(cache: str | Path, run_dir: str | Path, split: str = "val", horizon: int | None = None,
                      json_out: str | Path | None = None, stride_frames: int | None = None, batch_size: int = 256,
                      device: str = "cpu", num_threads: int = 1) -> dict[str, Any]:
    """Score a location run (its folder or model.pt) on one split at `horizon` <= the trained K
    (None: K); writes `json_out` if given; returns the metrics, the trivial baseline's included."""
    if split not in SPLITS:
        raise InputError(f"unknown split {split!r}; expected one of {', '.join(SPLITS)}")
    folder, config_path = run_paths(Path(run_dir))
    run_config = read_run_config(config_path)
    if run_config.get("protocol") != PROTOCOL:
        raise InputError("not a location-centric run (config.json protocol is not 'location')", path=config_path)
    state, model_path = read_checkpoint(folder, run_config)
    train_cfg = LocationTrainConfig.from_dict(run_config["train"])
    model_horizon = int(run_config["model"]["horizon_frames"])
    horizon = model_horizon if horizon is None else int(horizon)
    if not 1 <= horizon <= model_horizon:
        raise InputError(f"horizon {horizon} frames is outside 1..{model_horizon}, the horizon this model was "
                         "trained for", path=model_path)
    stride = int(stride_frames or train_cfg.stride_frames)
    torch.set_num_threads(max(1, num_threads))
    with open_cache(cache) as opened:
        found = cache_identity(opened)
        for key, expected in run_config["cache"].items():
            if found.get(key) != expected:
                raise InputError(f"cache {key} is {found.get(key)!r} but the checkpoint was trained on {expected!r} "
                                 f"({config_path.name}, {model_path.name})", path=cache)
        samples = LocationSampleSet(opened, split, train_cfg.obs_frames, horizon, stride, train_cfg.trapezoid,
                                    train_cfg.max_nodes)
    if not len(samples):
        raise InputError(f"no location windows (obs {train_cfg.obs_frames}, horizon {horizon}) in split {split!r}",
                         path=cache)
    model = load_location_model(state).to(device)
    prob, frame_prob = predict_location(model, samples, batch_size, horizon)
    result: dict[str, Any] = {"protocol": PROTOCOL, "split": split, "horizon": horizon}
    result.update(location_metrics(samples.labels(), prob, samples.frame_targets(), frame_prob, samples.onset()))
    result.update({
        "baselines": baseline_metrics(samples),
        "obs_frames": train_cfg.obs_frames,
        "stride_frames": stride,
        "trapezoid": list(train_cfg.trapezoid),
        "max_nodes": train_cfg.max_nodes,
        "epoch": int(state["epoch"]),
        "checkpoint": str(model_path),
        "cache": str(cache),
    })
    if json_out is not None:
        write_json_atomic(Path(json_out), result)
    return result
