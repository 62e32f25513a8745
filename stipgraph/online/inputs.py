"""The online predictor's per-frame inputs (pedestrians, objects) -> checked arrays; its per-pedestrian output."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from stipgraph.errors import InputError


@dataclass(frozen=True)
class Pedestrian:
    """One tracked pedestrian in one frame: a track id the tracker keeps, a box x1, y1, x2, y2 in pixels
    (clipped to the image, as the dataset readers clip annotations), its occlusion (0 none, 1 part,
    2 full; trackers without one leave 0) and, for STIP's side cameras, the x offset of its camera
    on the joint canvas (geometry mode)."""

    track_id: str
    box: Sequence[float]
    occlusion: int = 0
    x_offset: float = 0.0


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


def checked_box(box: Sequence[float], width: int, height: int, record: str) -> np.ndarray:
    """A box as float32 (4,) clipped to the image; not four finite numbers with x1 <= x2, y1 <= y2 is an InputError."""
    try:
        values = np.asarray(box, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"box {box!r} is not four numbers", record=record) from None
    if values.shape != (4,) or not np.all(np.isfinite(values)):
        raise InputError(f"box {box!r} is not four finite numbers x1, y1, x2, y2", record=record)
    if values[2] < values[0] or values[3] < values[1]:
        raise InputError(f"box {values.tolist()} has x2 < x1 or y2 < y1", record=record)
    limits = np.array([width, height, width, height], dtype=np.float64)
    return np.clip(values, 0.0, limits).astype(np.float32)


def check_pedestrians(pedestrians: Sequence[Pedestrian], frame: int) -> None:
    """Distinct string track ids and known occlusion codes, else an InputError naming the frame and track."""
    seen: set[str] = set()
    for pedestrian in pedestrians:
        record = f"frame {frame} pedestrian {pedestrian.track_id!r}"
        if not isinstance(pedestrian.track_id, str) or not pedestrian.track_id:
            raise InputError("track id must be a non-empty string", record=record)
        if pedestrian.track_id in seen:
            raise InputError("track id occurs twice in one frame", record=record)
        seen.add(pedestrian.track_id)
        if pedestrian.occlusion not in (0, 1, 2):
            raise InputError(f"occlusion {pedestrian.occlusion!r} is not 0, 1 or 2", record=record)
        if not isinstance(pedestrian.x_offset, (int, float)) or not math.isfinite(pedestrian.x_offset):
            raise InputError(f"x_offset {pedestrian.x_offset!r} is not a finite number of pixels", record=record)


def class_id(kind: str, classes: Sequence[str], record: str) -> int:
    """The class id of an object kind (its position in the cache's object classes)."""
    if kind not in classes:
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
