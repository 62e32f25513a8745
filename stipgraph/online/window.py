"""Per-track feature rows of the last T frames -> each frame's window per track, scored by the run's predictor.

The online path of the models without a recurrent step (temporal=false, cnn1d, gru_boxes, the
classical estimators): the same code `eval` runs on the same windows."""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import numpy as np

from stipgraph.cache.spatial import context_spatial_vectors
from stipgraph.graphmodel.tasks.appearance import appearance_width
from stipgraph.graphmodel.tasks.crossing_samples import SampleSet, TrackSamples
from stipgraph.graphmodel.training.rundir import LoadedRun
from stipgraph.online.inputs import FrameFeatures
from stipgraph.protocols import AUX_NAMES


class WindowBuffer:
    """The last `obs_frames` feature rows of every live track; `predict` scores one window per track: its
    last T rows, or every row so far before T were seen. Rows end with the columns of the `appearance` groups
    the run reads."""

    def __init__(self, run: LoadedRun, obs_frames: int, max_objects: int, width: int, height: int,
                 appearance: Sequence[str] = ()):
        self.run = run
        self.obs_frames = int(obs_frames)
        self.max_objects = int(max_objects)
        self.width, self.height = int(width), int(height)
        cache = run.config["cache"]
        self.appearance = tuple(appearance)
        self.dims = {"pedestrian": int(cache["pedestrian_dim"]) + appearance_width(self.appearance),
                     "context": int(cache["context_dim"]),
                     "objects": int(cache["object_dim"])}
        self.n_object_classes = int(run.config["model"].get("n_object_classes", 0) or 0)
        self.rows: dict[str, deque] = {}

    def drop(self, track_id: str) -> None:
        self.rows.pop(track_id, None)

    def add(self, track_ids: Sequence[str], features: FrameFeatures) -> None:
        """Append this frame's row of each track."""
        spatial = context_spatial_vectors(features.boxes, self.width, self.height)  # (P, 8)
        for index, track_id in enumerate(track_ids):
            row = (features.pedestrian[index], features.context, spatial[index], features.objects[index],
                   features.spatial[index], features.object_class[index])
            self.rows.setdefault(track_id, deque(maxlen=self.obs_frames)).append(row)

    def _samples(self, track_id: str) -> TrackSamples:
        rows = self.rows[track_id]
        counts = np.array([len(row[3]) for row in rows], dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        length = len(rows)
        return TrackSamples(
            pedestrian=np.stack([row[0] for row in rows]).astype(np.float32),
            context=np.stack([row[1] for row in rows]).astype(np.float32),
            context_spatial=np.stack([row[2] for row in rows]).astype(np.float32),
            object_offsets=offsets,
            objects=np.concatenate([row[3] for row in rows]).reshape(-1, self.dims["objects"]).astype(np.float32),
            spatial=np.concatenate([row[4] for row in rows]).reshape(-1, 8).astype(np.float32),
            object_class=np.concatenate([row[5] for row in rows]).astype(np.int64),
            cross=np.full(length, -1, dtype=np.int8),
            aux=np.full((length, len(AUX_NAMES)), -1, dtype=np.int8),
        )

    def predict(self, track_ids: Sequence[str], horizon: int) -> tuple[np.ndarray, np.ndarray]:
        """Future logits (P, horizon) and whether each window spans T rows (P,), tracks in `track_ids` order."""
        logits = np.zeros((len(track_ids), horizon), dtype=np.float64)
        lengths = np.array([len(self.rows[track_id]) for track_id in track_ids], dtype=np.int64)
        for length in np.unique(lengths):  # a batch holds windows of one length
            members = np.flatnonzero(lengths == length)
            samples = SampleSet.from_tracks([self._samples(track_ids[i]) for i in members], self.run.train.protocol,
                                            self.dims, self.max_objects, self.n_object_classes, self.appearance)
            logits[members] = self.run.predict(samples, horizon)["future_logits"][:, :horizon]
        return logits, lengths == self.obs_frames
