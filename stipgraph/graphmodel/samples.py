"""A feature cache and protocol windows -> batched model inputs and (separately) targets.

Each track a window needs is read once from the cache and held in memory (objects stay ragged);
a batch gathers the observed frames of its windows and pads objects to N, the largest object
count of any frame of the loaded tracks. Inputs come only from feature arrays and boxes: no
label, track kind or per-track attribute ever enters an input tensor.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator, Sequence

import numpy as np
import torch

from stipgraph.extract.spatial import spatial_vector
from stipgraph.graphmodel.config import AUX_NAMES
from stipgraph.graphmodel.windows import PROTOCOLS, Window

INPUT_KEYS = ("pedestrian", "context", "objects", "spatial", "object_mask", "context_spatial", "object_class")
"""Model inputs: (B, T, Dp), (B, T, Dc), (B, T, N, Do), (B, T, N, 8), (B, T, N) bool, (B, T, 8),
(B, T, N) int64. `object_class` is the class id of each detected object (an index into the
cache's `object_classes`; 0 on padding), a property of the detection, not a behaviour label."""
TARGET_KEYS = ("future", "observed", "observed_mask", "aux", "aux_mask", "label", "onset")
"""Targets: (B, K), (B, T), (B, T) bool, (B, T, n_aux), (B, T, n_aux) bool, (B,), (B,) bool."""


def binarise_behaviour(labels: dict[str, np.ndarray], length: int) -> np.ndarray:
    """Auxiliary targets (L, n_aux) int8 in AUX_NAMES order: 1, 0, or -1 unknown.

    action: walking; look: looking; nod: nodding; hand_gesture, reaction: anything but
    undefined. A name missing from `labels` is unknown on every frame.
    """
    out = np.full((length, len(AUX_NAMES)), -1, dtype=np.int8)
    for column, name in enumerate(AUX_NAMES):
        values = labels.get(name)
        if values is None:
            continue
        values = np.asarray(values, dtype=np.int64)
        known = values >= 0
        positive = values == 1 if name in ("action", "look", "nod") else values > 0
        out[known, column] = positive[known]
    return out


def context_spatial_vectors(boxes: np.ndarray, width: float, height: float) -> np.ndarray:
    """Spatial vector (L, 8) of the pedestrian vs the whole image: the context node's edge input."""
    boxes = np.asarray(boxes, dtype=np.float64)  # (L, 4)
    image = np.tile(np.array([0.0, 0.0, width, height]), (len(boxes), 1))  # (L, 4)
    return spatial_vector(boxes, image, width, height)


@dataclass
class TrackSamples:
    """One track's inputs and targets, in memory; objects are ragged rows by frame."""

    pedestrian: np.ndarray  # (L, Dp) float32
    context: np.ndarray  # (L, Dc) float32, video context at the track's frames
    context_spatial: np.ndarray  # (L, 8) float32
    object_offsets: np.ndarray  # (L+1,) int64
    objects: np.ndarray  # (M, Do) float32
    spatial: np.ndarray  # (M, 8) float32
    object_class: np.ndarray  # (M,) int64
    cross: np.ndarray  # (L,) int8, -1 unknown (all -1 without behaviour labels)
    aux: np.ndarray  # (L, n_aux) int8, -1 unknown

    @property
    def max_objects(self) -> int:
        counts = np.diff(self.object_offsets)
        return int(counts.max()) if counts.size else 0


def load_track_samples(cache, video: str, track: str, context: np.ndarray) -> TrackSamples:
    """Read one track from an open `FeatureCache`; `context` is the video's (n_frames, Dc)."""
    arrays = cache.load_track(video, track)
    width, height = cache.video_size(video)
    frames = np.asarray(arrays.frames, dtype=np.int64)
    length = len(frames)
    labels = dict(arrays.labels or {})
    cross = labels.get("cross")
    cross = np.full(length, -1, dtype=np.int8) if cross is None else np.asarray(cross, dtype=np.int8)
    return TrackSamples(
        pedestrian=np.asarray(arrays.pedestrian, dtype=np.float32),
        context=np.asarray(context[frames], dtype=np.float32),
        context_spatial=context_spatial_vectors(arrays.boxes, width, height),
        object_offsets=np.asarray(arrays.object_offsets, dtype=np.int64),
        objects=np.asarray(arrays.object_features, dtype=np.float32),
        spatial=np.asarray(arrays.object_spatial, dtype=np.float32),
        object_class=np.asarray(arrays.object_class, dtype=np.int64),
        cross=cross,
        aux=binarise_behaviour(labels, length),
    )


def _mean_std(rows: list[np.ndarray], dim: int) -> tuple[np.ndarray, np.ndarray]:
    data = np.concatenate([r.reshape(-1, dim) for r in rows], axis=0).astype(np.float64) if rows else np.zeros((0, dim))
    if len(data) == 0:
        return np.zeros(dim, np.float32), np.ones(dim, np.float32)
    return data.mean(axis=0).astype(np.float32), data.std(axis=0).astype(np.float32)


class SampleSet:
    """Windows of one split over an open cache, ready to batch.

    protocol 'paper': future targets are the per-frame crossing labels of the K frames after
    the observation; 'benchmark': one target per window, its label (K = 1). Observed-frame
    targets are per-frame `cross` where known, masked elsewhere (bystanders).
    """

    def __init__(self, cache, windows: Sequence[Window], protocol: str, max_objects: int | None = None):
        if protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {PROTOCOLS}, not {protocol!r}")
        self.protocol = protocol
        self.windows = list(windows)
        self.tracks: dict[tuple[str, str], TrackSamples] = {}
        contexts: dict[str, np.ndarray] = {}
        for window in self.windows:
            key = (window.video, window.track)
            if key in self.tracks:
                continue
            if window.video not in contexts:
                contexts[window.video] = np.asarray(cache.load_context(window.video))
            self.tracks[key] = load_track_samples(cache, window.video, window.track, contexts[window.video])
        for window in self.windows:
            length = len(self.tracks[(window.video, window.track)].pedestrian)
            needed = window.stop + (window.horizon if protocol == "paper" else 0)
            if needed > length:
                raise ValueError(f"window {window} runs past its track ({length} boxes)")
        self.n_object_classes = len(cache.attrs.get("object_classes") or ())
        largest = max((t.max_objects for t in self.tracks.values()), default=0)
        self.max_objects = max(largest, 1) if max_objects is None else max(max_objects, largest, 1)
        first = next(iter(self.tracks.values()), None)
        self.dims = {} if first is None else {
            "pedestrian": first.pedestrian.shape[1],
            "context": first.context.shape[1],
            "objects": first.objects.shape[1],
        }

    def __len__(self) -> int:
        return len(self.windows)

    def feature_stats(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Per-feature mean and std over every frame (objects: every object row) of the loaded tracks."""
        tracks = list(self.tracks.values())
        return {
            "pedestrian": _mean_std([t.pedestrian for t in tracks], self.dims["pedestrian"]),
            "context": _mean_std([t.context for t in tracks], self.dims["context"]),
            "objects": _mean_std([t.objects for t in tracks], self.dims["objects"]),
            "spatial": _mean_std([t.spatial for t in tracks], 8),
            "context_spatial": _mean_std([t.context_spatial for t in tracks], 8),
        }

    def future_targets(self) -> np.ndarray:
        """All future targets (W, K) int64."""
        return np.stack([self._future(w) for w in self.windows]) if self.windows else np.zeros((0, 1), np.int64)

    def observed_targets(self) -> tuple[np.ndarray, np.ndarray]:
        """Observed crossing targets (W, T) and their known mask."""
        cross = np.stack([self.tracks[(w.video, w.track)].cross[w.start : w.stop] for w in self.windows])
        return np.clip(cross, 0, 1).astype(np.int64), cross >= 0

    def _future(self, window: Window) -> np.ndarray:
        if self.protocol == "benchmark":
            return np.array([window.label], dtype=np.int64)
        track = self.tracks[(window.video, window.track)]
        return track.cross[window.stop : window.stop + window.horizon].astype(np.int64)

    def batch(self, indices: Sequence[int]) -> dict[str, torch.Tensor]:
        """Inputs (INPUT_KEYS), targets (TARGET_KEYS) and `index` of the windows at `indices`."""
        indices = [int(i) for i in indices]
        windows = [self.windows[i] for i in indices]
        if not windows:
            raise ValueError("empty batch")
        frames = windows[0].obs
        if any(w.obs != frames for w in windows):
            raise ValueError("windows of one batch must observe the same number of frames")
        batch, n_objects = len(windows), self.max_objects
        objects = np.zeros((batch, frames, n_objects, self.dims["objects"]), np.float32)
        spatial = np.zeros((batch, frames, n_objects, 8), np.float32)
        mask = np.zeros((batch, frames, n_objects), bool)
        object_class = np.zeros((batch, frames, n_objects), np.int64)
        pedestrian, context, context_spatial, observed, aux = [], [], [], [], []
        for b, window in enumerate(windows):
            track = self.tracks[(window.video, window.track)]
            span = slice(window.start, window.stop)
            pedestrian.append(track.pedestrian[span])
            context.append(track.context[span])
            context_spatial.append(track.context_spatial[span])
            observed.append(track.cross[span])
            aux.append(track.aux[span])
            offsets = track.object_offsets[window.start : window.stop + 1]
            counts = np.diff(offsets)  # (T,)
            first, last = offsets[0], offsets[-1]
            frame_of_row = np.repeat(np.arange(frames), counts)
            slot = np.arange(last - first) - np.repeat(offsets[:-1] - first, counts)
            objects[b, frame_of_row, slot] = track.objects[first:last]
            spatial[b, frame_of_row, slot] = track.spatial[first:last]
            object_class[b, frame_of_row, slot] = track.object_class[first:last]
            mask[b, frame_of_row, slot] = True
        observed = np.stack(observed)
        aux = np.stack(aux)
        return {
            "pedestrian": torch.from_numpy(np.stack(pedestrian)),  # (B, T, Dp)
            "context": torch.from_numpy(np.stack(context)),  # (B, T, Dc)
            "objects": torch.from_numpy(objects),  # (B, T, N, Do)
            "spatial": torch.from_numpy(spatial),  # (B, T, N, 8)
            "object_mask": torch.from_numpy(mask),  # (B, T, N)
            "context_spatial": torch.from_numpy(np.stack(context_spatial)),  # (B, T, 8)
            "object_class": torch.from_numpy(object_class),  # (B, T, N)
            "future": torch.from_numpy(np.stack([self._future(w) for w in windows]).astype(np.float32)),  # (B, K)
            "observed": torch.from_numpy(np.clip(observed, 0, 1).astype(np.float32)),  # (B, T)
            "observed_mask": torch.from_numpy(observed >= 0),  # (B, T)
            "aux": torch.from_numpy(np.clip(aux, 0, 1).astype(np.float32)),  # (B, T, n_aux)
            "aux_mask": torch.from_numpy(aux >= 0),  # (B, T, n_aux)
            "label": torch.tensor([w.label for w in windows], dtype=torch.float32),  # (B,)
            "onset": torch.tensor([w.onset for w in windows], dtype=torch.bool),  # (B,)
            "index": torch.tensor(indices, dtype=torch.long),  # (B,)
        }

    def batches(
        self, batch_size: int, shuffle: bool = False, rng: np.random.Generator | None = None
    ) -> Iterator[dict[str, torch.Tensor]]:
        """Consecutive batches over all windows; shuffled with `rng` when asked."""
        order = np.arange(len(self.windows))
        if shuffle:
            (rng or np.random.default_rng(0)).shuffle(order)
        for begin in range(0, len(order), batch_size):
            yield self.batch(order[begin : begin + batch_size])
