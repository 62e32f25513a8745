"""Per-frame boxes, objects and frame context -> that frame's geometry-mode feature rows, by stage one's functions.

Every geometry feature is causal (backward differences over at most `LONG_LAG_FRAMES` rows of a
track, frame context over at most the spec's `lookback` frames), so the last rows of each track
and the last frames of context give exactly the row `stipgraph features` stores for that frame.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from stipgraph.datasets.records import Track, Video
from stipgraph.errors import InputError
from stipgraph.extract.geometry import (
    LONG_LAG_FRAMES,
    OBJECT_CLASSES,
    PEDESTRIAN_FIELDS,
    NodeTable,
    box_motion,
    canvas_boxes,
    context_features,
    context_spec,
    object_nodes,
    pedestrian_features,
)
from stipgraph.online.inputs import FrameFeatures, FrameObject, Pedestrian, checked_box, class_id

HISTORY_ROWS = LONG_LAG_FRAMES + 1
"""Rows of a track the geometry features of its latest row read (the longest lag and the row itself)."""


class BoxHistory:
    """The last HISTORY_ROWS boxes of one track: frames, float32 boxes (own camera), occlusion."""

    def __init__(self) -> None:
        self.rows: deque[tuple[int, np.ndarray, int]] = deque(maxlen=HISTORY_ROWS)
        self.last_frame = -1

    def add(self, frame: int, box: np.ndarray, occlusion: int = 0) -> None:
        self.rows.append((frame, box, occlusion))
        self.last_frame = frame

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        frames = np.array([row[0] for row in self.rows], dtype=np.int64)
        boxes = np.stack([row[1] for row in self.rows]).astype(np.float32)
        occlusion = np.array([row[2] for row in self.rows], dtype=np.int8)
        return frames, boxes, occlusion


def encode_values(values: Mapping[str, Any], vocabularies: Mapping[str, Sequence[str]], record: str) -> dict[str, float]:
    """Context or scene values as the readers encode them: a categorical value given as a word becomes its
    code in the vocabulary; numbers pass (as float)."""
    encoded = {}
    for name, value in values.items():
        if isinstance(value, str):
            vocabulary = vocabularies.get(name)
            if vocabulary is None or value not in vocabulary:
                known = list(vocabulary) if vocabulary is not None else "a number"
                raise InputError(f"{name} is {value!r}, expected one of {known}", record=record)
            value = list(vocabulary).index(value)
        try:
            encoded[name] = float(value)
        except (TypeError, ValueError):
            raise InputError(f"{name} is {value!r}, not a number or a vocabulary word", record=record) from None
    return encoded


class GeometryFeatures:
    """Geometry-mode feature rows frame by frame for one video (`reset` for the next).

    `dataset` names the context spec (JAAD, STIP, PIE or a manifest's); width, height and fps are
    the video's; `max_objects` the extraction's; an object track unseen for more than `patience`
    frames is forgotten. Objects are the other pedestrians of the frame (class person) and the given
    objects, in that order, the order the readers list tracks in. Context values the spec reads
    and the caller leaves out are 0, what the readers store for a frame without annotation (the
    `*_known` flags then say so); categorical values may be codes or vocabulary words.
    """

    mode = "geometry"

    def __init__(self, dataset: str, width: int, height: int, fps: float, max_objects: int, patience: int = 30):
        self.dataset = dataset
        self.width, self.height, self.fps = int(width), int(height), float(fps)
        self.max_objects = int(max_objects)
        self.patience = int(patience)
        self.spec = context_spec(dataset)
        self.lookback = int(self.spec.lookback(self.fps)) if self.spec.lookback is not None else 0
        words = {name: vocabulary for name, vocabulary in self.spec.categorical + self.spec.scene_categorical}
        self.vocabularies = words
        spec = self.spec
        self.context_names = spec.binary + tuple(name for name, _ in spec.categorical + spec.scalar) + spec.known_flags
        self.reset()

    def reset(self, scene: Mapping[str, Any] | None = None) -> None:
        """Forget every track and frame; `scene` holds the next video's video-level values (e.g. road_type)."""
        self.people: dict[str, BoxHistory] = {}
        self.things: dict[str, BoxHistory] = {}
        self.context_rows: deque[tuple[int, dict[str, float]]] = deque()
        self.scene = {name: int(value) for name, value in encode_values(scene or {}, self.vocabularies,
                                                                          "scene").items()}

    def drop(self, track_id: str) -> None:
        """Forget a pedestrian track (it vanished): a later box with its id starts a new track."""
        self.people.pop(track_id, None)

    def _prune_objects(self, frame: int) -> None:
        stale = [key for key, history in self.things.items() if frame - history.last_frame > self.patience]
        for key in stale:
            del self.things[key]

    def _context_row(self, frame: int, context: Mapping[str, Any], persons: int) -> np.ndarray:
        record = f"frame {frame}"
        self.context_rows.append((frame, encode_values(context, self.vocabularies, record)))
        while self.context_rows and frame - self.context_rows[0][0] > self.lookback:
            self.context_rows.popleft()
        first = self.context_rows[0][0]
        count = frame - first + 1
        arrays = {name: np.zeros(count) for name in self.context_names + tuple(self.context_rows[-1][1])}
        for at, values in self.context_rows:
            for name, value in values.items():
                if name in arrays:
                    arrays[name][at - first] = value
        people = [Track(str(i), "ped", np.array([count - 1], np.int32), np.zeros((1, 4), np.float32),
                        np.zeros(1, np.int8)) for i in range(persons)]
        video = Video(record, count, self.width, self.height, self.fps, people, context=arrays, scene=self.scene)
        return context_features(video, self.spec)[-1]

    def frame(self, frame: int, pedestrians: Sequence[Pedestrian], objects: Sequence[FrameObject] = (),
              context: Mapping[str, Any] | None = None, image: np.ndarray | None = None) -> FrameFeatures:
        """The feature rows of one frame (frames strictly increasing; `image` is not read in this mode)."""
        width, height, fps = self.width, self.height, self.fps
        boxes, canvas, motion, classes = [], [], [], []
        rows = []
        for pedestrian in pedestrians:
            record = f"frame {frame} pedestrian {pedestrian.track_id!r}"
            box = checked_box(pedestrian.box, width, height, record)
            history = self.people.setdefault(pedestrian.track_id, BoxHistory())
            history.add(frame, box, int(pedestrian.occlusion))
            frames, track_boxes, occlusion = history.arrays()
            rows.append(pedestrian_features(frames, track_boxes, occlusion, width, height, fps)[-1])
            motion.append(box_motion(frames, track_boxes, LONG_LAG_FRAMES, fps, width, height)[-1])
            boxes.append(box)
            canvas.append(canvas_boxes(box, float(pedestrian.x_offset))[0])
            classes.append(0)
        self._prune_objects(frame)
        persons = len(pedestrians)
        for index, obj in enumerate(objects):
            record = f"frame {frame} object {obj.track_id if obj.track_id is not None else index}"
            box = checked_box(obj.box, width, height, record)
            classes.append(class_id(obj.kind, OBJECT_CLASSES, record))
            persons += int(obj.kind == "person")
            canvas.append(canvas_boxes(box, float(obj.x_offset))[0])
            if obj.track_id is None:
                motion.append(np.zeros(3))
                continue
            history = self.things.setdefault(str(obj.track_id), BoxHistory())
            history.add(frame, box)
            frames, track_boxes, _ = history.arrays()
            motion.append(box_motion(frames, track_boxes, LONG_LAG_FRAMES, fps, width, height)[-1])
        count = len(canvas)
        table = NodeTable(np.full(count, frame, dtype=np.int64), np.asarray(canvas, np.float64).reshape(-1, 4),
                          np.asarray(motion, np.float64).reshape(-1, 3), np.arange(count, dtype=np.int64),
                          np.asarray(classes, np.int16))
        at = np.array([frame], dtype=np.int64)
        nodes = [object_nodes(table, i, at, table.boxes[i : i + 1], table.motion[i : i + 1], width, height,
                              self.max_objects) for i in range(len(pedestrians))]
        return FrameFeatures(
            pedestrian=np.asarray(rows, np.float32).reshape(len(pedestrians), len(PEDESTRIAN_FIELDS)),
            context=self._context_row(frame, context or {}, persons).astype(np.float32),
            boxes=np.asarray(boxes, np.float32).reshape(-1, 4),
            objects=[node["object_features"] for node in nodes],
            spatial=[node["object_spatial"] for node in nodes],
            object_class=[node["object_class"].astype(np.int64) for node in nodes],
        )
