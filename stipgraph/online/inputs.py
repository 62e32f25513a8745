"""The online predictor's per-frame inputs (pedestrians, objects, sizes, frame numbers) -> checked arrays, or
an InputError before anything changes; its per-pedestrian output."""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from stipgraph.cache.schema import APPEARANCE_FIELDS, APPEARANCE_GROUPS, ORIENTATION_FIELDS
from stipgraph.errors import InputError
from stipgraph.graphmodel.tasks.appearance import appearance_columns


@dataclass(frozen=True)
class Pedestrian:
    """One tracked pedestrian in one frame: a track id the tracker keeps, a box x1, y1, x2, y2 in pixels
    (clipped to the image, and left out when entirely outside it, as the dataset readers take annotations), its occlusion (0 none, 1 part,
    2 full; trackers without one leave 0), for STIP's side cameras, the x offset of its camera
    on the joint canvas (geometry mode), and what a crop encoder or pose estimator saw of it, read by
    runs trained with `--appearance`: `orientation` ("front", "back", "left", "right", or the four flags
    pose_front, pose_back, pose_left, pose_right as 0/1) and `appearance` (flag name -> 0/1 for every
    name of `APPEARANCE_FIELDS`), each unknown when None (as for a box without an appearance record)."""

    track_id: str
    box: Sequence[float]
    occlusion: int = 0
    x_offset: float = 0.0
    orientation: str | Sequence[int] | None = None
    appearance: Mapping[str, int] | None = None


@dataclass(frozen=True)
class FrameObject:
    """One other object in one frame: its class name (`vehicle`, `traffic_light`, `sign`, `crosswalk`,
    `transit_station`, `person` for a person not to predict for, and in visual mode `road_user`),
    its box in pixels, optionally a (height, width) bool mask over the image (visual mode; else the
    filled box, as the `gt` segmenter draws annotations) and a track id (geometry mode reads the
    object's own motion from its earlier boxes; without one it has none)."""

    kind: str
    box: Sequence[float]
    mask: np.ndarray | None = None
    track_id: str | None = None
    x_offset: float = 0.0


@dataclass
class Prediction:
    """The forecast for one pedestrian at one frame.

    `probabilities` (K,): crossing at each of the next K frames (calibrated when the predictor
    was asked to be); `logits` (K,) before calibration; `complete`: the window read spans exactly
    T rows, the window `eval` scores (False while fewer than T rows of the track were seen: the
    forecast then reads every row seen so far); `rows`: rows of the track seen, this one included.
    """

    track_id: str
    probabilities: np.ndarray
    logits: np.ndarray
    complete: bool
    rows: int
    extra: dict = field(default_factory=dict)


MAX_FRAME = 2**31 - 1
"""The largest frame number (the cache stores frames as int32)."""
MAX_IMAGE_SIDE = 100_000
"""The largest image side in pixels, the readers' bound."""


def is_integer(value: Any) -> bool:
    """An integer (Python's or numpy's), not a bool."""
    return isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))


def is_number(value: Any) -> bool:
    """A finite real number (integer or float, Python's or numpy's), not a bool."""
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_)) and math.isfinite(value)


def check_image_size(width: Any, height: Any, fps: Any) -> tuple[int, int, float]:
    """Width and height as positive integers (at most MAX_IMAGE_SIDE) and fps as a finite positive rate,
    else an InputError naming the argument (OpenCV reports 0 fps for many streams: pass the camera's)."""
    for name, value in (("width", width), ("height", height)):
        if not is_integer(value) or not 1 <= value <= MAX_IMAGE_SIDE:
            raise InputError(f"{name} is {value!r}, expected a whole number of pixels in 1..{MAX_IMAGE_SIDE}")
    if not is_number(fps) or fps <= 0:
        raise InputError(f"fps is {fps!r}, expected a finite frame rate > 0 (a stream that reports 0 fps has "
                         "none: pass the camera's rate, or None for the training cache's)")
    return int(width), int(height), float(fps)


def check_frame_number(frame: Any, last_frame: int | None) -> int:
    """A frame number as an int in 0..MAX_FRAME after `last_frame`, else an InputError."""
    if not is_integer(frame) or not 0 <= frame <= MAX_FRAME:
        raise InputError(f"frame is {frame!r}, expected a whole number in 0..{MAX_FRAME}")
    frame = int(frame)
    if last_frame is not None and frame <= last_frame:
        raise InputError(f"frame {frame} does not come after frame {last_frame}; call reset() for a new video")
    return frame


def reader_box(box: Any, width: int, height: int, record: str) -> np.ndarray | None:
    """A box as the dataset readers take it: float32 (4,) clipped to the image, None when clipping leaves
    a side under a pixel (entirely outside); not four finite numbers with x1 <= x2, y1 <= y2 is an InputError."""
    try:
        values = np.asarray(box)
    except (TypeError, ValueError):
        values = None
    if values is None or values.dtype.kind not in "iuf" or values.shape != (4,):
        raise InputError(f"box {box!r} is not four numbers x1, y1, x2, y2", record=record)
    values = values.astype(np.float64)
    if not np.all(np.isfinite(values)):
        raise InputError(f"box {values.tolist()} is not four finite numbers x1, y1, x2, y2", record=record)
    if values[2] < values[0] or values[3] < values[1]:
        raise InputError(f"box {values.tolist()} has x2 < x1 or y2 < y1", record=record)
    limits = np.array([width, height, width, height], dtype=np.float64)
    clipped = np.clip(values, 0.0, limits)
    if np.any(clipped != values) and (clipped[2] - clipped[0] < 1.0 or clipped[3] - clipped[1] < 1.0):
        return None
    return clipped.astype(np.float32)


def _check_offset(value: Any, record: str) -> None:
    if not is_number(value):
        raise InputError(f"x_offset {value!r} is not a finite number of pixels", record=record)


def _records(items: Any, name: str, kind: type, frame: int) -> list[Any]:
    """`items` as a list of `kind` records, else an InputError naming the frame and what `name` holds instead."""
    if isinstance(items, (str, bytes, Mapping)) or not isinstance(items, Iterable):
        raise InputError(f"{name} is {type(items).__name__}, expected a list of {kind.__name__}",
                         record=f"frame {frame}")
    records = list(items)
    for index, item in enumerate(records):
        if not isinstance(item, kind):
            raise InputError(f"{name}[{index}] is a {type(item).__name__}, not a {kind.__name__}",
                             record=f"frame {frame}")
    return records


def check_pedestrians(pedestrians: Any, frame: int, width: int, height: int) -> list[tuple[Pedestrian, np.ndarray]]:
    """The frame's pedestrians with their boxes as the readers take them (one entirely outside the image is
    left out): Pedestrian records, distinct non-empty string track ids, occlusion 0, 1 or 2, finite x
    offsets and boxes, else an InputError naming the frame and the pedestrian."""
    kept, seen = [], set()
    for pedestrian in _records(pedestrians, "pedestrians", Pedestrian, frame):
        record = f"frame {frame} pedestrian {pedestrian.track_id!r}"
        if not isinstance(pedestrian.track_id, str) or not pedestrian.track_id:
            raise InputError("track id must be a non-empty string", record=record)
        if pedestrian.track_id in seen:
            raise InputError("track id occurs twice in one frame", record=record)
        seen.add(pedestrian.track_id)
        if not is_integer(pedestrian.occlusion) or pedestrian.occlusion not in (0, 1, 2):
            raise InputError(f"occlusion {pedestrian.occlusion!r} is not 0, 1 or 2", record=record)
        _check_offset(pedestrian.x_offset, record)
        box = reader_box(pedestrian.box, width, height, record)
        if box is not None:
            kept.append((pedestrian, box))
    return kept


ORIENTATIONS = tuple(name.removeprefix("pose_") for name in ORIENTATION_FIELDS)
"""The words `Pedestrian.orientation` may be: front, back, left, right (one flag of ORIENTATION_FIELDS set)."""
_ORIENTATION_ROWS = {word: (np.asarray(ORIENTATIONS) == word).astype(np.int8) for word in ORIENTATIONS}
_UNKNOWN_ORIENTATION = np.full(len(ORIENTATION_FIELDS), -1, dtype=np.int8)
_UNKNOWN_APPEARANCE = np.full(len(APPEARANCE_FIELDS), -1, dtype=np.int8)
for _row in (*_ORIENTATION_ROWS.values(), _UNKNOWN_ORIENTATION, _UNKNOWN_APPEARANCE):
    _row.setflags(write=False)


def _binary_flags(values: Sequence[int], names: Sequence[str], what: str, record: str) -> np.ndarray:
    """Flags as int8 (len(names),), each 0 or 1 (True/False too), else an InputError naming the record."""
    flags = []
    for name, value in zip(names, values):
        if isinstance(value, (bool, np.bool_)) or (isinstance(value, (int, np.integer)) and value in (0, 1)):
            flags.append(int(value))
        else:
            raise InputError(f"{what} {name} is {value!r}, not 0 or 1", record=record)
    return np.asarray(flags, dtype=np.int8)


def orientation_flags(orientation: str | Sequence[int] | None, record: str) -> np.ndarray:
    """`Pedestrian.orientation` as the cache stores it: (4,) int8 flags in ORIENTATION_FIELDS order, -1 when None
    (read-only: a shared row)."""
    if orientation is None:
        return _UNKNOWN_ORIENTATION
    if isinstance(orientation, str):
        if orientation not in _ORIENTATION_ROWS:
            raise InputError(f"orientation {orientation!r} is not one of {', '.join(ORIENTATIONS)} "
                             "(or four 0/1 flags)", record=record)
        return _ORIENTATION_ROWS[orientation]
    values = list(orientation) if isinstance(orientation, (Sequence, np.ndarray)) else None
    if values is None or len(values) != len(ORIENTATION_FIELDS):
        raise InputError(f"orientation {orientation!r} is not a word ({', '.join(ORIENTATIONS)}) nor four 0/1 "
                         f"flags {', '.join(ORIENTATION_FIELDS)}", record=record)
    return _binary_flags(values, ORIENTATION_FIELDS, "orientation", record)


def appearance_flags(appearance: Mapping[str, int] | None, record: str) -> np.ndarray:
    """`Pedestrian.appearance` as the cache stores it: (20,) int8 flags in APPEARANCE_FIELDS order, -1 when None;
    a mapping must name every flag (a box is all known or all unknown), and only those."""
    if appearance is None:
        return _UNKNOWN_APPEARANCE
    if not isinstance(appearance, Mapping):
        raise InputError(f"appearance {appearance!r} is not a mapping of flag name -> 0/1", record=record)
    missing = [name for name in APPEARANCE_FIELDS if name not in appearance]
    unknown = sorted(str(name) for name in appearance if name not in APPEARANCE_FIELDS)
    if missing or unknown:
        problems = ([f"lacks {', '.join(missing)}"] if missing else []) + \
                   ([f"has unknown names {', '.join(unknown)}"] if unknown else [])
        raise InputError(f"appearance {' and '.join(problems)} (it needs every flag of "
                         f"{', '.join(APPEARANCE_FIELDS)})", record=record)
    return _binary_flags([appearance[name] for name in APPEARANCE_FIELDS], APPEARANCE_FIELDS, "appearance", record)


def _columns(flags: np.ndarray) -> np.ndarray:
    """One box's flags (F,) int8, -1 unknown -> its appearance columns (F + 1,) float32, as a run reads them."""
    return appearance_columns([flags[None]])[0]


_ORIENTATION_COLUMNS = {None: _columns(_UNKNOWN_ORIENTATION), **{word: _columns(row) for word, row in _ORIENTATION_ROWS.items()}}
"""An orientation word (or None) -> its columns: what most frames of a stream give, read without arithmetic."""
_UNKNOWN_APPEARANCE_COLUMNS = _columns(_UNKNOWN_APPEARANCE)


def _group_columns(group: str, pedestrian: Pedestrian, frame: int) -> np.ndarray:
    """The columns of one `Pedestrian` for one group (APPEARANCE_GROUPS), an InputError naming the frame and
    the pedestrian where its value is not one the group takes."""
    if group == "orientation":
        value = pedestrian.orientation
        if value is None or (isinstance(value, str) and value in _ORIENTATION_COLUMNS):
            return _ORIENTATION_COLUMNS[value]
        return _columns(orientation_flags(value, f"frame {frame} pedestrian {pedestrian.track_id!r}"))
    if pedestrian.appearance is None:
        return _UNKNOWN_APPEARANCE_COLUMNS
    return _columns(appearance_flags(pedestrian.appearance, f"frame {frame} pedestrian {pedestrian.track_id!r}"))


def pedestrian_columns(pedestrians: Sequence[Pedestrian], groups: Sequence[str], frame: int) -> np.ndarray:
    """The appearance columns (P, width) float32 of every pedestrian for `groups`, as a run reads the cache's
    flags (`tasks.appearance.appearance_columns`); every group's values of every pedestrian checked, group by
    group, before anything is returned."""
    sizes = [len(APPEARANCE_GROUPS[group]) + 1 for group in groups]
    out = np.empty((len(pedestrians), sum(sizes)), dtype=np.float32)
    start = 0
    for group, size in zip(groups, sizes):
        for row, pedestrian in enumerate(pedestrians):
            out[row, start : start + size] = _group_columns(group, pedestrian, frame)
        start += size
    return out


def check_objects(objects: Any, frame: int, width: int, height: int,
                  classes: Sequence[str]) -> list[tuple[FrameObject, np.ndarray, int]]:
    """The frame's objects with their boxes as the readers take them and their class ids (an object entirely
    outside the image is left out): FrameObject records of known kinds, track ids None or distinct non-empty
    strings, finite x offsets and boxes, else an InputError naming the frame and the object."""
    kept, seen = [], set()
    for index, obj in enumerate(_records(objects, "objects", FrameObject, frame)):
        record = f"frame {frame} object {obj.track_id if obj.track_id is not None else index}"
        if obj.track_id is not None:
            if not isinstance(obj.track_id, str) or not obj.track_id:
                raise InputError(f"track id {obj.track_id!r} must be None or a non-empty string", record=record)
            if obj.track_id in seen:
                raise InputError("track id occurs twice in one frame", record=record)
            seen.add(obj.track_id)
        kind = class_id(obj.kind, classes, record)
        _check_offset(obj.x_offset, record)
        box = reader_box(obj.box, width, height, record)
        if box is not None:
            kept.append((obj, box, kind))
    return kept


def class_id(kind: Any, classes: Sequence[str], record: str) -> int:
    """The class id of an object kind (its position in the cache's object classes)."""
    if not isinstance(kind, str) or kind not in classes:
        raise InputError(f"object kind {kind!r} is not one of {list(classes)}", record=record)
    return list(classes).index(kind)


@dataclass
class FrameFeatures:
    """One frame's feature rows for its P pedestrians, in the cache's layout: what stage one would have
    stored for these boxes at this frame."""

    pedestrian: np.ndarray  # (P, Dp) float32
    context: np.ndarray  # (Dc,) float32: the frame's context row
    boxes: np.ndarray  # (P, 4) float32 pixels, each in its own camera's image
    objects: list[np.ndarray]  # per pedestrian (n_i, Do) float32, nearest first
    spatial: list[np.ndarray]  # per pedestrian (n_i, 8) float32
    object_class: list[np.ndarray]  # per pedestrian (n_i,) int64


@dataclass
class CheckedFrame:
    """One frame's inputs once checked, nothing changed yet: the pedestrians and objects kept with their
    boxes (and object class ids), the context values encoded, the image and object masks (visual mode)."""

    frame: int
    pedestrians: list[tuple[Pedestrian, np.ndarray]]
    objects: list[tuple[FrameObject, np.ndarray, int]]
    context: dict[str, float]
    image: np.ndarray | None = None
    masks: list[np.ndarray | None] = field(default_factory=list)
