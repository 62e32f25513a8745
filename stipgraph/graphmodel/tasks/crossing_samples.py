"""A feature cache and protocol windows -> batched model inputs and (separately) targets.

Each track a window needs is read from the cache and held in memory (objects stay ragged), all of
a split at once when it fits the memory budget, else through a bounded store; a batch gathers the
observed frames of its windows and pads objects to N, the largest object count of any frame of
the loaded tracks. Inputs come only from feature arrays, boxes and, when a run reads them
(`--appearance`), the per-box appearance flags of the observed frames appended to the pedestrian
node (`tasks.appearance`): no label, track kind or per-track attribute ever enters an input tensor.
"""

from __future__ import annotations

import copy
import dataclasses
from collections import OrderedDict
from dataclasses import dataclass
from typing import Iterator, Sequence

import numpy as np
import torch

from stipgraph.cache.reader import open_cache
from stipgraph.cache.spatial import context_spatial_vectors
from stipgraph.graphmodel.settings.config import RESIDENT_MB
from stipgraph.graphmodel.tasks.appearance import appearance_width, track_columns
from stipgraph.graphmodel.tasks.statistics import RunningStats, mean_std
from stipgraph.protocols import PROTOCOLS, Window, binarise_behaviour

INPUT_KEYS = ("pedestrian", "context", "objects", "spatial", "object_mask", "context_spatial", "object_class")
"""Model inputs: (B, T, Dp), (B, T, Dc), (B, T, N, Do), (B, T, N, 8), (B, T, N) bool, (B, T, 8),
(B, T, N) int64. `object_class` is the class id of each detected object (an index into the
cache's `object_classes`; 0 on padding), a property of the detection, not a behaviour label."""
TARGET_KEYS = ("future", "observed", "observed_mask", "aux", "aux_mask", "label", "onset")
"""Targets: (B, K), (B, T), (B, T) bool, (B, T, n_aux), (B, T, n_aux) bool, (B,), (B,) bool."""


@dataclass
class TrackSamples:
    """One track's inputs and targets, in memory; objects are ragged rows by frame."""

    pedestrian: np.ndarray  # (L, Dp) float32, the appearance columns (if any) last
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


def load_track_samples(cache, video: str, track: str, context: np.ndarray,
                       appearance: Sequence[str] = ()) -> TrackSamples:
    """Read one track from an open `FeatureCache`; `context` is the video's (n_frames, Dc); the columns of the
    `appearance` groups are appended to its pedestrian rows."""
    arrays = cache.load_track(video, track)
    pedestrian = np.asarray(arrays.pedestrian, dtype=np.float32)
    if appearance:
        pedestrian = np.concatenate([pedestrian, track_columns(arrays, appearance)], axis=1)
    width, height = cache.video_size(video)
    frames = np.asarray(arrays.frames, dtype=np.int64)
    length = len(frames)
    labels = dict(arrays.labels or {})
    cross = labels.get("cross")
    cross = np.full(length, -1, dtype=np.int8) if cross is None else np.asarray(cross, dtype=np.int8)
    return TrackSamples(
        pedestrian=pedestrian,
        context=np.asarray(context[frames], dtype=np.float32),
        context_spatial=context_spatial_vectors(arrays.boxes, width, height),
        object_offsets=np.asarray(arrays.object_offsets, dtype=np.int64),
        objects=np.asarray(arrays.object_features, dtype=np.float32),
        spatial=np.asarray(arrays.object_spatial, dtype=np.float32),
        object_class=np.asarray(arrays.object_class, dtype=np.int64),
        cross=cross,
        aux=binarise_behaviour(labels, length),
    )


STAT_GROUPS = ("pedestrian", "context", "objects", "spatial", "context_spatial")


def _track_nbytes(track: TrackSamples) -> int:
    return sum(getattr(track, field.name).nbytes for field in dataclasses.fields(TrackSamples))


class TrackStore:
    """Tracks by (video, track): all resident, or streamed from the cache file through an LRU
    bounded to `budget_bytes` (the store then opens its own read handle and keeps it).
    `loads` counts track reads and `peak_bytes` the most track bytes held at once."""

    def __init__(self, cache, keys: Sequence[tuple[str, str]], budget_bytes: float | None,
                 appearance: Sequence[str] = ()):
        self.keys = list(dict.fromkeys(keys))
        self.appearance = tuple(appearance)
        self.path = cache.path
        self.sizes = {key: cache.track_nbytes(*key) for key in self.keys} if budget_bytes else {}
        stored = sum(self.sizes.values())
        self.streaming = bool(budget_bytes) and stored > budget_bytes
        self.budget = float(budget_bytes or 0)
        self.stored_bytes = stored
        self._tracks: OrderedDict[tuple[str, str], TrackSamples] = OrderedDict()
        self._held = 0
        self._contexts: OrderedDict[str, np.ndarray] = OrderedDict()
        self._cache = None
        self.loads = 0
        if not self.streaming:
            for video, track in self.keys:
                self._tracks[(video, track)] = self._read(cache, video, track)
        self.peak_bytes = self.held_bytes

    def _context(self, cache, video: str) -> np.ndarray:
        if video not in self._contexts:
            self._contexts[video] = np.asarray(cache.load_context(video))
            while len(self._contexts) > CONTEXT_VIDEOS:
                self._contexts.popitem(last=False)
        self._contexts.move_to_end(video)
        return self._contexts[video]

    def _read(self, cache, video: str, track: str) -> TrackSamples:
        self.loads += 1
        return load_track_samples(cache, video, track, self._context(cache, video), self.appearance)

    def _handle(self):
        if self._cache is None:
            self._cache = open_cache(self.path)
        return self._cache

    def get(self, key: tuple[str, str]) -> TrackSamples:
        """The samples of one track, read (and checked) from the cache if not resident."""
        found = self._tracks.get(key)
        if found is not None:
            if self.streaming:
                self._tracks.move_to_end(key)
            return found
        if not self.streaming:
            raise KeyError(key)
        track = self._read(self._handle(), *key)
        size = _track_nbytes(track)
        while self._tracks and self._held + size > self.budget:
            self._held -= _track_nbytes(self._tracks.popitem(last=False)[1])
        self._tracks[key] = track
        self._held += size
        self.peak_bytes = max(self.peak_bytes, self._held)
        return track

    def scan(self) -> Iterator[TrackSamples]:
        """Every track once, in key order, without filling the store beyond its bound."""
        if not self.streaming:
            yield from self._tracks.values()
            return
        cache = self._handle()
        for key in self.keys:
            yield self._tracks[key] if key in self._tracks else self._read(cache, *key)

    @property
    def held_bytes(self) -> int:
        """Bytes of track arrays resident now."""
        return self._held if self.streaming else sum(_track_nbytes(t) for t in self._tracks.values())

    def close(self) -> None:
        if self._cache is not None:
            self._cache.close()
            self._cache = None


class MemoryStore:
    """Tracks held in memory by (video, track), with the `TrackStore` calls a `SampleSet` makes."""

    streaming = False

    def __init__(self, tracks: dict[tuple[str, str], TrackSamples]):
        self._tracks = dict(tracks)
        self.keys = list(self._tracks)
        self.loads = 0

    def get(self, key: tuple[str, str]) -> TrackSamples:
        return self._tracks[key]

    def scan(self) -> Iterator[TrackSamples]:
        yield from self._tracks.values()

    @property
    def held_bytes(self) -> int:
        return sum(_track_nbytes(t) for t in self._tracks.values())

    peak_bytes = held_bytes

    def close(self) -> None:
        """Nothing to close: no cache handle is held."""


MEMORY_PER_STORED_BYTE = 1.5
"""Upper estimate of a loaded track's bytes per stored byte (context rows and int64 offsets added)."""
CONTEXT_VIDEOS = 4
"""Videos whose context rows a streaming store keeps (windows are visited video by video)."""


class SampleSet:
    """Windows of one split over an open cache, ready to batch.

    protocol 'paper': future targets are the per-frame crossing labels of the K frames after
    the observation; 'benchmark': one target per window, its label (K = 1). Observed-frame
    targets are per-frame `cross` where known, masked elsewhere (bystanders).
    `n_object_classes` is the length of the cache's `object_classes` (what `object_class` indexes).

    Tracks whose stored arrays fit in `resident_mb` megabytes (None or 0: no limit) are held in
    memory; otherwise they stream from the cache file through a store bounded to that budget, the
    feature statistics come from one streaming pass, and a shuffled epoch visits tracks in a
    random order, windows shuffled within chunks of tracks that fill half the budget, so each
    track is read about once per epoch. Memory then stays bounded whatever the split's size.

    `appearance` names the cache's appearance groups whose columns end the pedestrian rows
    (`tasks.appearance`; none: the rows as cached). With `appearance_dropout` p > 0, each shuffled
    pass (a training epoch) hides the groups of each window with probability p, drawn from the
    epoch's generator after the order: every appearance column of all its frames 0, as for a box
    without appearance record. `hidden_appearance` gives a view with chosen windows hidden.
    """

    def __init__(self, cache, windows: Sequence[Window], protocol: str, max_objects: int | None = None,
                 resident_mb: float | None = RESIDENT_MB, appearance: Sequence[str] = (),
                 appearance_dropout: float = 0.0):
        if protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {PROTOCOLS}, not {protocol!r}")
        self.protocol = protocol
        self.windows = list(windows)
        self._set_appearance(appearance, appearance_dropout)
        keys = [(window.video, window.track) for window in self.windows]
        self.store = TrackStore(cache, keys, None if not resident_mb else resident_mb * 1e6, self.appearance_groups)
        self.n_object_classes = len(cache.attrs.get("object_classes") or ())
        lengths = {(row["video"], row["track"]): int(row["n_frames"]) for row in cache.index}
        for window in self.windows:
            length = lengths[(window.video, window.track)]
            needed = window.stop + (window.horizon if protocol == "paper" else 0)
            if needed > length:
                raise ValueError(f"window {window} runs past its track ({length} boxes)")
        self.dims = {"pedestrian": cache.pedestrian_dim + self.appearance_width, "context": cache.context_dim,
                     "objects": cache.object_dim}
        dims = {name: 8 if "spatial" in name else self.dims[name] for name in STAT_GROUPS}
        largest = 0
        if self.streaming:
            stats = {name: RunningStats(dims[name]) for name in STAT_GROUPS}
            for track in self.store.scan():
                largest = max(largest, track.max_objects)
                for name in STAT_GROUPS:
                    stats[name].add(getattr(track, name))
            self._stats = {name: stats[name].result() for name in STAT_GROUPS}
        else:
            tracks = list(self.store.scan())
            largest = max((track.max_objects for track in tracks), default=0)
            self._stats = {name: mean_std([getattr(t, name) for t in tracks], dims[name]) for name in STAT_GROUPS}
        self.max_objects = max(largest, 1) if max_objects is None else max(max_objects, largest, 1)

    def _set_appearance(self, appearance: Sequence[str], dropout: float) -> None:
        self.appearance_groups = tuple(appearance)
        self.appearance_width = appearance_width(self.appearance_groups)
        self.appearance_dropout = float(dropout)
        self.hidden: np.ndarray | None = None  # (W,) bool: windows whose appearance columns read as unknown
        self._epoch_hidden: np.ndarray | None = None  # the current training epoch's dropout draw

    @classmethod
    def from_tracks(cls, tracks: Sequence[TrackSamples], protocol: str, dims: dict[str, int], max_objects: int,
                    n_object_classes: int = 0, appearance: Sequence[str] = ()) -> SampleSet:
        """One window over every row of each of `tracks` (in memory; no cache), named ("", "0"), ("", "1"), ...:
        what a run's predictor scores for tracks assembled elsewhere (the online predictor's window
        buffer). The tracks must be equally long; nothing is known of their future (no targets). Their
        pedestrian rows end with the columns of the `appearance` groups."""
        if protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {PROTOCOLS}, not {protocol!r}")
        lengths = {len(track.pedestrian) for track in tracks}
        if len(lengths) > 1 or 0 in lengths:
            raise ValueError(f"tracks must be non-empty and equally long, got lengths {sorted(lengths)}")
        samples = cls.__new__(cls)
        samples.protocol = protocol
        samples._set_appearance(appearance, 0.0)
        keys = [("", str(index)) for index in range(len(tracks))]
        length = lengths.pop() if lengths else 0
        samples.windows = [Window(video, track, 0, length, 0, -1, False) for video, track in keys]
        samples.store = MemoryStore(dict(zip(keys, tracks)))
        samples.n_object_classes = int(n_object_classes)
        samples.dims = dict(dims)
        samples._stats = {}
        samples.max_objects = max(int(max_objects), max((t.max_objects for t in tracks), default=0), 1)
        return samples

    @property
    def streaming(self) -> bool:
        """True when tracks stream from the cache rather than being held whole."""
        return self.store.streaming

    def hidden_appearance(self, hidden: np.ndarray | None = None) -> SampleSet:
        """A view of this set (the same windows, read through the same store) in which the appearance columns
        of the windows where `hidden` (W,) is True (None: every window) read as unknown, all 0: eval's
        `--hide-appearance`, the classical models' training dropout."""
        chosen = np.ones(len(self.windows), bool) if hidden is None else np.asarray(hidden, dtype=bool)
        if chosen.shape != (len(self.windows),):
            raise ValueError(f"hidden must be ({len(self.windows)},) booleans, not of shape {chosen.shape}")
        view = copy.copy(self)
        view.hidden = chosen if self.hidden is None else chosen | self.hidden
        view._epoch_hidden = None
        return view

    def _hidden_at(self, indices: Sequence[int]) -> np.ndarray | None:
        """(B,) whether each window of `indices` has its appearance hidden, or None when none is."""
        masks = [mask for mask in (self.hidden, self._epoch_hidden) if mask is not None]
        if not self.appearance_width or not masks:
            return None
        return np.logical_or.reduce([mask[np.asarray(indices, dtype=np.int64)] for mask in masks])

    def window_appearance(self, index: int) -> np.ndarray:
        """The appearance columns (T, width) float32 of window `index`'s observed frames (0 where hidden)."""
        window = self.windows[index]
        rows = self.track(window).pedestrian[window.start : window.stop]
        columns = rows[:, rows.shape[1] - self.appearance_width :].copy()
        hidden = self._hidden_at([index])
        if hidden is not None and hidden[0]:
            columns[:] = 0.0
        return columns

    def track(self, window: Window) -> TrackSamples:
        """The samples of the track a window lies on (read from the cache when streaming)."""
        return self.store.get((window.video, window.track))

    def close(self) -> None:
        """Close the cache handle a streaming set holds (a resident set holds none)."""
        self.store.close()

    def __len__(self) -> int:
        return len(self.windows)

    def feature_stats(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Per-feature mean and std over every frame (objects: every object row) of the split's tracks."""
        return {name: (mean.copy(), std.copy()) for name, (mean, std) in self._stats.items()}

    def future_targets(self) -> np.ndarray:
        """All future targets (W, K) int64."""
        return np.stack([self._future(w) for w in self.windows]) if self.windows else np.zeros((0, 1), np.int64)

    def observed_targets(self) -> tuple[np.ndarray, np.ndarray]:
        """Observed crossing targets (W, T) and their known mask."""
        cross = np.stack([self.track(w).cross[w.start : w.stop] for w in self.windows])
        return np.clip(cross, 0, 1).astype(np.int64), cross >= 0

    def _future(self, window: Window, track: TrackSamples | None = None) -> np.ndarray:
        if self.protocol == "benchmark":
            return np.array([window.label], dtype=np.int64)
        track = self.track(window) if track is None else track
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
        pedestrian, context, context_spatial, observed, aux, future = [], [], [], [], [], []
        for b, window in enumerate(windows):
            track = self.track(window)
            future.append(self._future(window, track))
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
        pedestrian = np.stack(pedestrian)
        hidden = self._hidden_at(indices)
        if hidden is not None and hidden.any():
            pedestrian[hidden, :, pedestrian.shape[-1] - self.appearance_width :] = 0.0
        return {
            "pedestrian": torch.from_numpy(pedestrian),  # (B, T, Dp)
            "context": torch.from_numpy(np.stack(context)),  # (B, T, Dc)
            "objects": torch.from_numpy(objects),  # (B, T, N, Do)
            "spatial": torch.from_numpy(spatial),  # (B, T, N, 8)
            "object_mask": torch.from_numpy(mask),  # (B, T, N)
            "context_spatial": torch.from_numpy(np.stack(context_spatial)),  # (B, T, 8)
            "object_class": torch.from_numpy(object_class),  # (B, T, N)
            "future": torch.from_numpy(np.stack(future).astype(np.float32)),  # (B, K)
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
        """Consecutive batches over all windows; shuffled with `rng` when asked (streaming: by chunks of videos)."""
        order = self.order(shuffle, rng)
        for begin in range(0, len(order), batch_size):
            yield self.batch(order[begin : begin + batch_size])

    def order(self, shuffle: bool = False, rng: np.random.Generator | None = None) -> np.ndarray:
        """The window indices `batches` visits: in order, or shuffled with `rng` (streaming: by chunks of videos).
        A shuffled order (a training epoch) also draws the epoch's appearance dropout (see the class)."""
        order = np.arange(len(self.windows))
        self._epoch_hidden = None
        if shuffle:
            rng = rng or np.random.default_rng(0)
            if self.streaming:
                order = self._chunked_order(rng)
            else:
                rng.shuffle(order)
            if self.appearance_width and self.appearance_dropout > 0:
                self._epoch_hidden = rng.random(len(self.windows)) < self.appearance_dropout
        return order

    def _chunked_order(self, rng: np.random.Generator) -> np.ndarray:
        """Window indices: tracks in random order, grouped into chunks that fill at most half the
        store's budget (a larger track alone), windows shuffled within each chunk, so a chunk and
        the next one, which a batch may straddle, stay resident together."""
        by_track: dict[tuple[str, str], list[int]] = {}
        for index, window in enumerate(self.windows):
            by_track.setdefault((window.video, window.track), []).append(index)
        tracks = list(by_track)
        order: list[int] = []
        chunk: list[int] = []
        filled = 0.0
        for position in rng.permutation(len(tracks)):
            key = tracks[position]
            size = MEMORY_PER_STORED_BYTE * self.store.sizes.get(key, 0)
            if chunk and filled + size > self.store.budget / 2:
                order.extend(rng.permutation(np.asarray(chunk)).tolist())
                chunk, filled = [], 0.0
            chunk.extend(by_track[key])
            filled += size
        if chunk:
            order.extend(rng.permutation(np.asarray(chunk)).tolist())
        return np.asarray(order, dtype=np.int64)
