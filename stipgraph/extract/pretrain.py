"""A dataset root with videos -> the paper's `concat` model trained end to end on frames -> `encoders.pt` for visual mode.

The "pre-train concat" recipe (Liu et al., Experiments, Graph-based vs Concatenation and the
location-centric / STIP horizon runs): per observed frame, the ground-truth pedestrian crop goes
through one ResNet-18 (appearance) and the union of all object masks of the frame (the context
mask image, as visual mode draws it) through a second ResNet-18 (mask); both are TRAINED here,
end to end. A pedestrian GRU runs over the appearance features, an aggregating GRU over the
concatenation of its states and the context features, and a prediction GRU seeded by the last
aggregated state gives one crossing logit per future frame (observed frames are supervised too,
crossing now). Windows are the paper protocol's (observe T, predict K) over behaviour tracks of the
train split; val, when it has windows, is scored after every epoch; test is never read.

Defaults are small for CPU: T = K = 8, stride 8, input 112. `frame_step` subsamples each track
(every `frame_step`-th box), so T = 8 with `frame_step` 4 observes ~1 s at 30 fps. Frames are
decoded sequentially, only those the windows observe; images are held only for windows in
progress and one batch. Videos are shuffled every epoch; inside a video, windows come in the order
their last observed frame is decoded (shuffling them would need the whole video's images in
memory), so a batch often holds neighbouring windows. Only front-camera tracks are used (STIP side
cameras are not decoded). JAAD's other behaviour labels are not used as auxiliary targets here.

Outputs in `out/`: `encoders.pt` = `{'appearance': state_dict, 'mask': state_dict, 'config': dict}`
(ResNet-18 trunks without classifier, as `encoders.load_encoder(path, role=...)` takes them; the
config carries `preprocessing`, so extraction uses the same input size and normalisation),
`config.json` and `metrics.csv` (one row per epoch). The checkpoint is rewritten atomically after
every epoch.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import sys
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F
from tqdm import tqdm

from stipgraph.datasets.records import Video
from stipgraph.datasets.registry import get_reader
from stipgraph.errors import InputError
from stipgraph.extract.encoders import FEATURE_DIM, Encoder, imagenet_preprocessing, load_encoder
from stipgraph.extract.masks import (
    DEFAULT_PEDESTRIAN_MARGIN,
    context_mask_image,
    pedestrian_crop,
)
from stipgraph.extract.segmenters import Segmenter, load_segmenter
from stipgraph.extract.video import iter_frames
from stipgraph.io import write_atomic, write_json_atomic
from stipgraph.protocols import paper_windows, targets_from_track

CHECKPOINT_FILE = "encoders.pt"
CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.csv"
METRIC_COLUMNS = (
    "epoch", "train_loss", "train_accuracy_mean", "train_accuracy_last", "train_windows",
    "val_loss", "val_accuracy_mean", "val_accuracy_last", "val_windows", "seconds",
)
INITS = ("imagenet", "random")


@dataclass
class PretrainConfig:
    """Options of one `stipgraph pretrain` run (`out` is the run directory)."""

    dataset: str
    root: Path
    out: Path
    epochs: int = 1
    obs_frames: int = 8  # T, observed boxes per window (after frame_step subsampling)
    horizon_frames: int = 8  # K, predicted future boxes
    stride_frames: int = 8  # between window starts, in subsampled boxes
    frame_step: int = 1  # keep every n-th box of a track
    batch_size: int = 4  # windows per step (each holds 2 x T images)
    lr: float = 1e-4
    weight_decay: float = 0.0
    input_size: int = 112
    init: str = "imagenet"  # encoder initialisation: imagenet | random
    weights: Path | None = None  # ImageNet ResNet-18 weights file (default: the torch hub cache)
    hidden_size: int = 128
    observed_weight: float = 1.0  # weight of the observed-frame (crossing now) loss
    segmenter: str = "gt"  # gt | maskrcnn | stip, as in visual mode
    segmenter_weights: Path | None = None
    split_type: str = "default"
    pedestrian_margin: float = DEFAULT_PEDESTRIAN_MARGIN
    seed: int = 0
    max_windows: int | None = None  # per split and epoch, a fixed random subset
    num_threads: int | None = None
    device: str = "cpu"
    progress: bool = True
    offline: bool = False  # never download weights (STIPGRAPH_OFFLINE=1 does the same)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able values (paths as strings)."""
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(self).items()}

    def check(self) -> None:
        """Refuse impossible values with one InputError."""
        positive = {
            "epochs": self.epochs, "obs_frames": self.obs_frames, "horizon_frames": self.horizon_frames,
            "stride_frames": self.stride_frames, "frame_step": self.frame_step, "batch_size": self.batch_size,
            "hidden_size": self.hidden_size,
        }
        bad = [f"{name}={value}" for name, value in positive.items() if int(value) < 1]
        if self.max_windows is not None and self.max_windows < 1:
            bad.append(f"max_windows={self.max_windows}")
        if self.num_threads is not None and self.num_threads < 1:
            bad.append(f"num_threads={self.num_threads}")
        if bad:
            raise InputError(f"pretrain options must be >= 1: {', '.join(bad)}")
        if self.input_size < 32:
            raise InputError(f"input_size must be >= 32 (ResNet-18 downsamples 32x), not {self.input_size}")
        if not self.lr > 0 or self.weight_decay < 0 or self.observed_weight < 0:
            raise InputError(f"need lr > 0, weight_decay >= 0, observed_weight >= 0; got {self.lr}, "
                             f"{self.weight_decay}, {self.observed_weight}")
        if self.init not in INITS:
            raise InputError(f"unknown encoder init {self.init!r}; expected one of {list(INITS)}")


@dataclass(frozen=True)
class WindowPlan:
    """One window of one track: the boxes it observes and its targets."""

    track_index: int  # into video.tracks
    rows: np.ndarray  # (T,) observed rows of the track
    frames: np.ndarray  # (T,) their video frames, increasing
    observed: np.ndarray  # (T,) crossing now at each observed box
    future: np.ndarray  # (K,) crossing at each future box


@dataclass
class VideoPlan:
    """The windows of one video and where its frames are."""

    video: Video
    path: Path
    windows: list[WindowPlan] = field(default_factory=list)


def plan_windows(
    video: Video, obs_frames: int, horizon_frames: int, stride_frames: int, frame_step: int = 1
) -> list[WindowPlan]:
    """Paper-protocol windows over the front-camera behaviour tracks, each track subsampled by `frame_step`."""
    plans = []
    for index, track in enumerate(video.tracks):
        if str((track.attributes or {}).get("camera", "front")) != "front":
            continue
        targets = targets_from_track(video.video_id, track)
        if targets.cross is None:
            continue
        cross = np.asarray(targets.cross)[::frame_step]
        subsampled = dataclasses.replace(targets, n_frames=len(cross), cross=cross)
        for window in paper_windows([subsampled], obs_frames, horizon_frames, stride_frames):
            rows = (window.start + np.arange(obs_frames + horizon_frames)) * frame_step  # (T+K,)
            labels = np.asarray(targets.cross)[rows].astype(np.float32)
            observed_rows = rows[:obs_frames]
            plans.append(WindowPlan(
                track_index=index,
                rows=observed_rows,
                frames=np.asarray(track.frames)[observed_rows].astype(np.int64),
                observed=labels[:obs_frames],
                future=labels[obs_frames:],
            ))
    return plans


def window_images(
    plan: VideoPlan, segmenter: Segmenter, size: int, margin: float = DEFAULT_PEDESTRIAN_MARGIN
) -> Iterator[tuple[WindowPlan, np.ndarray, np.ndarray]]:
    """Yield `(window, crops (T, S, S, 3), contexts (T, S, S, 3))` uint8, each window once its last
    observed frame is decoded. One sequential pass over the frames the windows observe; a crop or
    context image is kept only while a window still needs it."""
    video = plan.video
    crops_at: dict[int, set[tuple[int, int]]] = {}
    crop_users: Counter[tuple[int, int]] = Counter()
    context_users: Counter[int] = Counter()
    ending: dict[int, list[WindowPlan]] = {}
    for window in plan.windows:
        for row, frame in zip(window.rows.tolist(), window.frames.tolist()):
            crops_at.setdefault(frame, set()).add((window.track_index, row))
            crop_users[(window.track_index, row)] += 1
            context_users[frame] += 1
        ending.setdefault(int(window.frames[-1]), []).append(window)
    canvas = np.array([0, 0, video.width, video.height], dtype=np.float32)
    crops: dict[tuple[int, int], np.ndarray] = {}
    contexts: dict[int, np.ndarray] = {}
    for frame, rgb in iter_frames(plan.path, sorted(context_users), expected_size=(video.width, video.height)):
        objects = segmenter.segment(video, frame, rgb)
        contexts[frame] = context_mask_image([(o.mask, o.origin) for o in objects], canvas, size)
        for index, row in sorted(crops_at[frame]):
            box = np.asarray(video.tracks[index].boxes[row], dtype=np.float32)
            crops[(index, row)] = pedestrian_crop(rgb, box, size, margin)
        for window in ending.get(frame, []):
            keys = [(window.track_index, row) for row in window.rows.tolist()]
            frames = window.frames.tolist()
            item = (window, np.stack([crops[k] for k in keys]), np.stack([contexts[f] for f in frames]))
            for key in keys:
                crop_users[key] -= 1
                if not crop_users[key]:
                    del crops[key]
            for f in frames:
                context_users[f] -= 1
                if not context_users[f]:
                    del contexts[f]
            yield item


class ConcatPretrainModel(nn.Module):
    """Crops and context masks `(B, T, S, S, 3)` uint8 -> `future_logits (B, K)`, `observed_logits (B, T)`.

    Both ResNet-18 trunks are trained with the GRUs (this is not a frozen `Encoder`). Inputs are
    normalised exactly as `Encoder.encode` does (0..1, resize to the input size if needed,
    ImageNet mean/std), so the trained trunks see at extraction what they saw here.
    """

    def __init__(self, appearance: nn.Module, mask: nn.Module, preprocessing: dict[str, Any], hidden_size: int,
                 horizon_frames: int, feature_dim: int = FEATURE_DIM):
        super().__init__()
        self.appearance = appearance  # trained end to end
        self.mask = mask  # trained end to end
        self.input_size = int(preprocessing["input_size"])
        self.horizon_frames = int(horizon_frames)
        self.register_buffer("image_mean", torch.tensor(preprocessing["mean"], dtype=torch.float32).view(1, 3, 1, 1))
        self.register_buffer("image_std", torch.tensor(preprocessing["std"], dtype=torch.float32).view(1, 3, 1, 1))
        hidden = int(hidden_size)
        self.embed_pedestrian = nn.Sequential(nn.Linear(feature_dim, hidden), nn.ReLU())
        self.embed_context = nn.Sequential(nn.Linear(feature_dim, hidden), nn.ReLU())
        self.pedestrian_gru = nn.GRU(hidden, hidden, batch_first=True)
        self.aggregate_gru = nn.GRU(2 * hidden, hidden, batch_first=True)
        self.observed_head = nn.Linear(hidden, 1)
        self.prediction_gru = nn.GRU(hidden, hidden, batch_first=True)
        self.future_head = nn.Linear(hidden, 1)

    def _features(self, trunk: nn.Module, images: torch.Tensor) -> torch.Tensor:
        batch, frames = images.shape[:2]
        x = images.reshape(batch * frames, *images.shape[2:]).permute(0, 3, 1, 2).float() / 255.0  # (B*T, 3, S, S)
        if x.shape[-2:] != (self.input_size, self.input_size):
            x = F.interpolate(x, size=(self.input_size, self.input_size), mode="bilinear", align_corners=False,
                              antialias=True)
        x = (x - self.image_mean) / self.image_std
        return trunk(x).reshape(batch, frames, -1)  # (B, T, 512)

    def forward(self, crops: torch.Tensor, contexts: torch.Tensor) -> dict[str, torch.Tensor]:
        pedestrian = self.embed_pedestrian(self._features(self.appearance, crops))  # (B, T, H)
        context = self.embed_context(self._features(self.mask, contexts))  # (B, T, H)
        pedestrian_state, _ = self.pedestrian_gru(pedestrian)  # (B, T, H)
        aggregated, last = self.aggregate_gru(torch.cat([pedestrian_state, context], dim=-1))  # (B, T, H), (1, B, H)
        seed = last.transpose(0, 1).expand(-1, self.horizon_frames, -1).contiguous()  # (B, K, H)
        future, _ = self.prediction_gru(seed, last)  # (B, K, H)
        return {
            "future_logits": self.future_head(future).squeeze(-1),
            "observed_logits": self.observed_head(aggregated).squeeze(-1),
        }


class _Tally:
    """Running loss and accuracies over the windows of one split and epoch."""

    def __init__(self) -> None:
        self.windows = 0
        self.loss = 0.0
        self.correct_mean = 0.0
        self.correct_last = 0.0

    def add(self, loss: float, future_logits: torch.Tensor, future: torch.Tensor) -> None:
        hits = ((future_logits > 0).float() == future).float()  # (B, K)
        n = int(future.shape[0])
        self.windows += n
        self.loss += loss * n
        self.correct_mean += float(hits.mean(dim=1).sum())
        self.correct_last += float(hits[:, -1].sum())

    def summary(self, prefix: str) -> dict[str, Any]:
        n = max(self.windows, 1)
        return {
            f"{prefix}_loss": self.loss / n if self.windows else None,
            f"{prefix}_accuracy_mean": self.correct_mean / n if self.windows else None,
            f"{prefix}_accuracy_last": self.correct_last / n if self.windows else None,
            f"{prefix}_windows": self.windows,
        }


def _loss(outputs: dict[str, torch.Tensor], observed: torch.Tensor, future: torch.Tensor,
          pos_weight: torch.Tensor, observed_weight: float) -> torch.Tensor:
    loss = F.binary_cross_entropy_with_logits(outputs["future_logits"], future, pos_weight=pos_weight)
    if observed_weight:
        loss = loss + observed_weight * F.binary_cross_entropy_with_logits(
            outputs["observed_logits"], observed, pos_weight=pos_weight)
    return loss


def _step(model: ConcatPretrainModel, batch: list[tuple[WindowPlan, np.ndarray, np.ndarray]],
          optimiser: torch.optim.Optimizer | None, pos_weight: torch.Tensor, observed_weight: float,
          tally: _Tally) -> None:
    device = pos_weight.device
    crops = torch.from_numpy(np.stack([item[1] for item in batch])).to(device)  # (B, T, S, S, 3) uint8
    contexts = torch.from_numpy(np.stack([item[2] for item in batch])).to(device)  # (B, T, S, S, 3) uint8
    observed = torch.from_numpy(np.stack([item[0].observed for item in batch])).to(device)  # (B, T)
    future = torch.from_numpy(np.stack([item[0].future for item in batch])).to(device)  # (B, K)
    if optimiser is None:
        with torch.no_grad():
            outputs = model(crops, contexts)
            loss = _loss(outputs, observed, future, pos_weight, observed_weight)
    else:
        optimiser.zero_grad(set_to_none=True)
        outputs = model(crops, contexts)
        loss = _loss(outputs, observed, future, pos_weight, observed_weight)
        loss.backward()
        optimiser.step()
    tally.add(float(loss.detach()), outputs["future_logits"].detach(), future)


def _run_split(model: ConcatPretrainModel, plans: Sequence[VideoPlan], segmenter: Segmenter, cfg: PretrainConfig,
               optimiser: torch.optim.Optimizer | None, pos_weight: torch.Tensor, description: str) -> _Tally:
    """One pass over the windows of `plans`: training steps if `optimiser` is given, else scoring."""
    model.train(optimiser is not None)  # batch norm: batch statistics while training, running ones when scoring
    tally = _Tally()
    total = sum(len(p.windows) for p in plans)
    bar = tqdm(total=total, desc=description, unit="window", disable=not cfg.progress, file=sys.stderr)
    batch: list[tuple[WindowPlan, np.ndarray, np.ndarray]] = []
    for plan in plans:
        for item in window_images(plan, segmenter, cfg.input_size, cfg.pedestrian_margin):
            batch.append(item)
            if len(batch) == cfg.batch_size:
                _step(model, batch, optimiser, pos_weight, cfg.observed_weight, tally)
                bar.update(len(batch))
                batch = []
    if batch and (optimiser is None or len(batch) * cfg.obs_frames > 1):  # batch norm cannot train on one image
        _step(model, batch, optimiser, pos_weight, cfg.observed_weight, tally)
        bar.update(len(batch))
    bar.close()
    return tally


def _split_plans(cfg: PretrainConfig, split: str, rng: np.random.Generator) -> list[VideoPlan]:
    """Windows of one split grouped by video (videos in sorted order), capped at `max_windows`."""
    reader = get_reader(cfg.dataset)
    splits = reader.read_splits(cfg.root, cfg.split_type)
    plans = []
    for video_id in sorted(v for v, s in splits.items() if s == split):
        video = reader.read_video(cfg.root, video_id)
        windows = plan_windows(video, cfg.obs_frames, cfg.horizon_frames, cfg.stride_frames, cfg.frame_step)
        if windows:
            plans.append(VideoPlan(video, get_reader(cfg.dataset).video_path(cfg.root, video_id), windows))
    total = sum(len(p.windows) for p in plans)
    if cfg.max_windows is not None and total > cfg.max_windows:
        keep = set(rng.choice(total, size=cfg.max_windows, replace=False).tolist())
        position = 0
        for plan in plans:
            chosen = [w for i, w in enumerate(plan.windows, start=position) if i in keep]
            position += len(plan.windows)
            plan.windows = chosen
        plans = [p for p in plans if p.windows]
    for plan in plans:
        if not plan.path.is_file():
            raise InputError("video file not found (pretrain decodes the frames)", plan.path)
    return plans


def _positive_weight(plans: Sequence[VideoPlan]) -> float:
    labels = np.concatenate([w.future for p in plans for w in p.windows]) if plans else np.zeros(0)
    positives, negatives = float((labels == 1).sum()), float((labels == 0).sum())
    return negatives / positives if positives and negatives else 1.0


def _trunk_state(trunk: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().clone() for k, v in trunk.state_dict().items()}


def _fmt(value: Any) -> Any:
    return "" if value is None else (f"{value:.6f}" if isinstance(value, float) else value)


def _run_config(
    cfg: PretrainConfig, preprocessing: dict[str, Any], segmenter: Segmenter, initial: dict[str, Encoder],
    train_plans: Sequence[VideoPlan], val_plans: Sequence[VideoPlan], pos_weight: torch.Tensor,
) -> dict[str, Any]:
    """The settings, inputs and window counts of a pretraining run, as `config.json` and every checkpoint record them."""
    return {
        "model": "concat",
        "pretrain": cfg.to_dict(),
        "preprocessing": preprocessing,
        "pedestrian_margin": float(cfg.pedestrian_margin),
        "context": "context_mask_image of every segmenter object of the frame over the whole frame",
        "segmenter": segmenter.identity,
        "init": {role: {"identity": e.identity, "weights": e.weights} for role, e in initial.items()},
        "train_windows": sum(len(p.windows) for p in train_plans),
        "val_windows": sum(len(p.windows) for p in val_plans),
        "train_videos": [p.video.video_id for p in train_plans],
        "val_videos": [p.video.video_id for p in val_plans],
        "pos_weight": float(pos_weight),
        "torch": str(torch.__version__),
    }


def run_pretrain(cfg: PretrainConfig) -> Path:
    """Train the concat model on the train split and write `cfg.out/encoders.pt` (returned),
    `config.json` and `metrics.csv`."""
    cfg.check()
    if cfg.num_threads is not None:
        torch.set_num_threads(int(cfg.num_threads))
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        raise InputError("is not a folder (pretrain writes a run directory)", out)

    train_plans = _split_plans(cfg, "train", rng)
    if not train_plans:
        raise InputError(f"no train windows (obs {cfg.obs_frames} + horizon {cfg.horizon_frames} boxes, "
                         f"frame_step {cfg.frame_step}) in any behaviour track of split type {cfg.split_type!r}",
                         cfg.root)
    val_plans = _split_plans(cfg, "val", rng)
    segmenter = load_segmenter(cfg.segmenter, weights_file=cfg.segmenter_weights,
                               stip_root=cfg.root if cfg.segmenter == "stip" else None,
                               **({"offline": cfg.offline} if cfg.segmenter == "maskrcnn" else {}))
    preprocessing = imagenet_preprocessing(cfg.input_size)
    try:
        device = torch.device(cfg.device)
    except RuntimeError as error:
        raise InputError(f"unknown device {cfg.device!r} ({error})") from None
    initial = {role: load_encoder(cfg.init, cfg.weights, role=role, seed=cfg.seed, input_size=cfg.input_size,
                                  device=device, offline=cfg.offline) for role in ("appearance", "mask")}
    trunks = {role: encoder.module for role, encoder in initial.items()}
    for trunk in trunks.values():
        trunk.requires_grad_(True)  # trained: load_encoder hands out frozen trunks, pretraining unfreezes them
    model = ConcatPretrainModel(trunks["appearance"], trunks["mask"], preprocessing, cfg.hidden_size,
                                cfg.horizon_frames).to(device)
    optimiser = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    pos_weight = torch.tensor(_positive_weight(train_plans), dtype=torch.float32, device=device)

    run_config = _run_config(cfg, preprocessing, segmenter, initial, train_plans, val_plans, pos_weight)
    try:
        out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(out / CONFIG_FILE, run_config)
        metrics_handle = open(out / METRICS_FILE, "w", newline="", encoding="utf-8")
    except OSError as error:
        raise InputError(f"cannot write the run directory ({error.strerror or error})", out) from None
    checkpoint_path = out / CHECKPOINT_FILE
    with metrics_handle:
        writer = csv.writer(metrics_handle)
        writer.writerow(METRIC_COLUMNS)
        for epoch in range(1, cfg.epochs + 1):
            started = time.perf_counter()
            order = [train_plans[i] for i in rng.permutation(len(train_plans))]
            row: dict[str, Any] = {"epoch": epoch}
            row.update(_run_split(model, order, segmenter, cfg, optimiser, pos_weight,
                                  f"pretrain epoch {epoch} train").summary("train"))
            row.update(_run_split(model, val_plans, segmenter, cfg, None, pos_weight,
                                  f"pretrain epoch {epoch} val").summary("val"))
            row["seconds"] = time.perf_counter() - started
            writer.writerow([_fmt(row.get(column)) for column in METRIC_COLUMNS])
            metrics_handle.flush()
            checkpoint = {
                "appearance": _trunk_state(model.appearance),
                "mask": _trunk_state(model.mask),
                "config": json.loads(json.dumps({**run_config, "epoch": epoch, "metrics": row})),  # plain types only
            }
            try:
                write_atomic(checkpoint_path, partial(torch.save, checkpoint))
            except OSError as error:
                raise InputError(f"cannot write the checkpoint ({error.strerror or error})", checkpoint_path) from None
    return checkpoint_path
