"""A multi-object tracker's output in the MOTChallenge text format -> a `Video` record of person tracks.

One line per box: `frame,id,x,y,w,h,conf,...` (frames from 1, pixels, box top-left and size), the format
ByteTrack, OC-SORT and most trackers write (their 8th to 10th columns are -1). With `classes` set, the 8th
column is each box's class: `mot` (MOTChallenge ground truth: 1 pedestrian, 3-6 vehicles) or `coco` (0 person,
1-8 vehicles, 9 traffic light, 11 stop sign); boxes of other classes are ignored. A tracker knows nothing of
the frame's context (traffic light, ego vehicle) or the scene, so the record has none: unknown to a model.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from stipgraph.datasets.records import Track, Video
from stipgraph.errors import InputError

CLASS_MAPS: dict[str, Mapping[int, str]] = {
    "mot": {1: "pedestrian", 3: "vehicle", 4: "vehicle", 5: "vehicle", 6: "vehicle"},
    "coco": {0: "pedestrian", 1: "vehicle", 2: "vehicle", 3: "vehicle", 5: "vehicle", 6: "vehicle", 7: "vehicle",
             8: "vehicle", 9: "traffic_light", 11: "sign"},
}
"""Class column schemes -> class id -> `pedestrian` or an object kind of `records.OBJECT_KINDS`."""
MIN_COLUMNS = 6


def _number(text: str, path: Path, line: int, column: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise InputError(f"line {line}: {column} is {text.strip()!r}, not a number", path) from None
    if not math.isfinite(value):
        raise InputError(f"line {line}: {column} is {text.strip()!r}, not a finite number", path)
    return value


def _whole(value: float, path: Path, line: int, column: str) -> int:
    if value != int(value):
        raise InputError(f"line {line}: {column} is {value:g}, not a whole number", path)
    return int(value)


def read_mot_tracks(path: str | Path, n_frames: int, width: int, height: int, fps: float,
                    classes: str | None = None) -> Video:
    """The tracks of `path` for a clip of `n_frames` frames of `width` x `height` at `fps`, as a `Video`
    (frame f of the file is frame f - 1 of the clip; boxes clipped to the image and counted). A line
    that is not a box, a box of a frame outside the clip, or one track id twice in a frame is one
    InputError naming the file and the line."""
    path = Path(path)
    if classes is not None and classes not in CLASS_MAPS:
        raise InputError(f"unknown track class scheme {classes!r}; use one of {', '.join(CLASS_MAPS)}")
    if not path.is_file():
        raise InputError("tracks file not found", path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise InputError("is not a text file of tracks (MOTChallenge format: frame,id,x,y,w,h,conf,...)",
                         path) from None
    boxes: dict[tuple[str, str], dict[int, tuple[float, float, float, float]]] = {}
    for line, raw in enumerate(text.splitlines(), start=1):
        if not raw.strip() or raw.lstrip().startswith("#"):
            continue
        fields = raw.replace(" ", "").split(",") if "," in raw else raw.split()
        if len(fields) < MIN_COLUMNS:
            raise InputError(f"line {line} has {len(fields)} columns; a MOTChallenge line has at least "
                             "frame,id,x,y,w,h", path)
        frame = _whole(_number(fields[0], path, line, "the frame"), path, line, "the frame")
        track = _whole(_number(fields[1], path, line, "the track id"), path, line, "the track id")
        x, y, w, h = (_number(fields[2 + i], path, line, name) for i, name in enumerate("xywh"))
        kind = "pedestrian"
        if classes is not None:
            if len(fields) < 8:
                raise InputError(f"line {line} has no class column (the 8th) for --track-classes {classes}",
                                 path)
            code = _whole(_number(fields[7], path, line, "the class"), path, line, "the class")
            kind = CLASS_MAPS[classes].get(code, "")
            if not kind:
                continue
        if not 1 <= frame <= n_frames:
            raise InputError(f"line {line}: frame {frame} is outside the clip's frames 1..{n_frames} (MOTChallenge "
                             "frames count from 1); are these the tracks of this clip?", path)
        if w <= 0 or h <= 0:
            raise InputError(f"line {line}: box width {w:g} and height {h:g} must be positive", path)
        frames = boxes.setdefault((kind, str(track)), {})
        if frame - 1 in frames:
            raise InputError(f"line {line}: track {track} has a second box in frame {frame}", path)
        frames[frame - 1] = (x, y, x + w, y + h)
    pedestrians, objects, clipped = [], [], 0
    for (kind, track_id), by_frame in sorted(boxes.items(), key=lambda item: (item[0][0], int(item[0][1]))):
        frames = np.array(sorted(by_frame), np.int32)
        raw_boxes = np.array([by_frame[int(f)] for f in frames], np.float64)
        inside = np.clip(raw_boxes, 0, [width, height, width, height])
        clipped += int(np.sum(np.any(inside != raw_boxes, axis=1)))
        record = Track(track_id if kind == "pedestrian" else f"{kind}_{track_id}",
                       "ped" if kind == "pedestrian" else kind, frames, inside.astype(np.float32),
                       np.zeros(len(frames), np.int8))
        (pedestrians if kind == "pedestrian" else objects).append(record)
    if not pedestrians:
        raise InputError("holds no pedestrian boxes" + (f" (class scheme {classes})" if classes else ""), path)
    return Video(path.stem, int(n_frames), int(width), int(height), float(fps), pedestrians, objects=objects,
                 clipped_boxes=clipped)
