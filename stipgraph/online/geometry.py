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
    ContextSpec,
    NodeTable,
    box_motion,
    canvas_boxes,
    context_features,
    context_spec,
    object_nodes,
    pedestrian_features,
)
from stipgraph.online.inputs import (
    CheckedFrame,
    FrameFeatures,
    FrameObject,
    Pedestrian,
    check_objects,
    check_pedestrians,
    is_integer,
    is_number,
)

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


def check_values(values: Any, spec: ContextSpec, scene: bool, record: str) -> dict[str, float]:
    """Frame context (or, with `scene`, video-level) values as the readers encode them, else an InputError
    naming the value: a name the dataset's reader records, categorical values as codes (-1 unknown) or
    vocabulary words, flags 0 or 1, other values finite numbers. Values no column reads are left out."""
    what = "scene" if scene else "context"
    if values is None:
        return {}
    if not isinstance(values, Mapping):
        raise InputError(f"{what} is a {type(values).__name__}, expected a mapping of names to values", record=record)
    categorical = dict(spec.scene_categorical if scene else spec.categorical)
    flags = () if scene else spec.binary + spec.known_flags
    numeric = () if scene else tuple(name for name, _ in spec.scalar) + spec.inputs
    passive = spec.passive_scene if scene else spec.passive
    encoded = {}
    for name, value in values.items():
        if name in categorical:
            vocabulary = list(categorical[name])
            if isinstance(value, str) and value in vocabulary:
                value = vocabulary.index(value)
            elif not is_integer(value) or not -1 <= value < len(vocabulary):
                raise InputError(f"{name} is {value!r}, expected one of {vocabulary} or its code "
                                 f"(-1..{len(vocabulary) - 1}, -1 unknown)", record=record)
        elif name in flags:
            if not (is_integer(value) or isinstance(value, (bool, np.bool_))) or value not in (0, 1):
                raise InputError(f"{name} is {value!r}, expected 0 or 1", record=record)
        elif name in numeric:
            if not is_number(value):
                raise InputError(f"{name} is {value!r}, expected a finite number", record=record)
        elif name in passive:
            if not (isinstance(value, str) or is_number(value) or is_integer(value)):
                raise InputError(f"{name} is {value!r}, expected a number or a word", record=record)
            continue
        else:
            known = sorted(set(categorical) | set(flags) | set(numeric) | set(passive))
            raise InputError(f"{name!r} is not a {what} value of this dataset; known: {', '.join(known) or 'none'}",
                             record=record)
        encoded[name] = float(value)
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
        spec = self.spec
        self.context_names = (spec.binary + tuple(name for name, _ in spec.categorical + spec.scalar) + spec.known_flags
                              + spec.inputs)
        self.reset()

    def check_scene(self, scene: Mapping[str, Any] | None) -> dict[str, int]:
        """A video's scene values encoded (see `check_values`); changes nothing."""
        return {name: int(value) for name, value in check_values(scene, self.spec, True, "scene").items()}

    def reset(self, scene: Mapping[str, Any] | None = None) -> None:
        """Forget every track and frame; `scene` holds the next video's video-level values (e.g. road_type)."""
        encoded = self.check_scene(scene)
        self.people: dict[str, BoxHistory] = {}
        self.things: dict[str, BoxHistory] = {}
        self.context_rows: deque[tuple[int, dict[str, float]]] = deque()
        self.scene = encoded

    def drop(self, track_id: str) -> None:
        """Forget a pedestrian track (it vanished): a later box with its id starts a new track."""
        self.people.pop(track_id, None)

    def _prune_objects(self, frame: int) -> None:
        stale = [key for key, history in self.things.items() if frame - history.last_frame > self.patience]
        for key in stale:
            del self.things[key]

    def _context_row(self, frame: int, context: dict[str, float], persons: int) -> np.ndarray:
        record = f"frame {frame}"
        self.context_rows.append((frame, context))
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

    def check(self, frame: int, pedestrians: Sequence[Pedestrian], objects: Sequence[FrameObject] = (),
              context: Mapping[str, Any] | None = None, image: np.ndarray | None = None) -> CheckedFrame:
        """One frame's inputs checked and encoded (`image` is not read in this mode), or an InputError;
        changes nothing."""
        return CheckedFrame(frame, check_pedestrians(pedestrians, frame, self.width, self.height),
                            check_objects(objects, frame, self.width, self.height, OBJECT_CLASSES),
                            check_values(context, self.spec, False, f"frame {frame}"))

    def frame(self, checked: CheckedFrame) -> FrameFeatures:
        """The feature rows of one checked frame (frames strictly increasing)."""
        frame = checked.frame
        width, height, fps = self.width, self.height, self.fps
        boxes, canvas, motion, classes = [], [], [], []
        rows = []
        for pedestrian, box in checked.pedestrians:
            history = self.people.setdefault(pedestrian.track_id, BoxHistory())
            history.add(frame, box, int(pedestrian.occlusion))
            frames, track_boxes, occlusion = history.arrays()
            rows.append(pedestrian_features(frames, track_boxes, occlusion, width, height, fps)[-1])
            motion.append(box_motion(frames, track_boxes, LONG_LAG_FRAMES, fps, width, height)[-1])
            boxes.append(box)
            canvas.append(canvas_boxes(box, float(pedestrian.x_offset))[0])
            classes.append(0)
        self._prune_objects(frame)
        count_pedestrians = persons = len(checked.pedestrians)
        for obj, box, kind in checked.objects:
            classes.append(kind)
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
                              self.max_objects) for i in range(count_pedestrians)]
        return FrameFeatures(
            pedestrian=np.asarray(rows, np.float32).reshape(count_pedestrians, len(PEDESTRIAN_FIELDS)),
            context=self._context_row(frame, checked.context, persons).astype(np.float32),
            boxes=np.asarray(boxes, np.float32).reshape(-1, 4),
            objects=[node["object_features"] for node in nodes],
            spatial=[node["object_spatial"] for node in nodes],
            object_class=[node["object_class"].astype(np.int64) for node in nodes],
        )
