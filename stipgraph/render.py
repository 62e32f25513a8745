"""A video (a dataset's, a JAAD-format clip, or a blank canvas) and a run -> an mp4 with forecast boxes drawn.

Each annotated pedestrian's box is coloured by its forecast crossing probability, with a small bar of
its K-frame forecast; the mp4 has the source's frame count and size.

The forecasts come from `OnlinePredictor` fed the annotated boxes frame by frame (geometry mode
needs only them; visual mode also the decoded frames), so every box shows what the model would
have said online at that frame. Colour: green (probability 0) through yellow to red (1), of the
probability at the end of the horizon; a thin box while fewer than T frames of the track were
seen; grey before the first forecast. A box whose orientation the annotations give (JAAD's appearance
file) carries a white mark of it below its top edge, the orientation the predictor was given: an arrow
pointing left or right, a filled dot for front (facing the camera), a ring for back.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from stipgraph.cache.schema import APPEARANCE_FIELDS, ORIENTATION_FIELDS
from stipgraph.datasets import jaad
from stipgraph.datasets.records import Video
from stipgraph.datasets.registry import get_reader
from stipgraph.errors import InputError
from stipgraph.extract.video import iter_frames, probe_video
from stipgraph.online import FrameObject, OnlinePredictor, Pedestrian, Prediction
from stipgraph.online.inputs import ORIENTATIONS

BLANK_GREY = 48
"""Grey level of the blank canvas drawn when a dataset has no video."""
BAR_HEIGHT = 14
"""Pixels of the forecast bar drawn above each box."""
GREY = (160, 160, 160)
WHITE = (255, 255, 255)


def probability_colour(probability: float) -> tuple[int, int, int]:
    """RGB of a crossing probability: green at 0, yellow at 0.5, red at 1."""
    p = float(np.clip(probability, 0.0, 1.0))
    return (int(round(255 * min(1.0, 2 * p))), int(round(255 * min(1.0, 2 * (1 - p)))), 0)


def draw_orientation(image: np.ndarray, box: tuple[int, int, int, int], orientation: str) -> None:
    """Mark a box's orientation (one of ORIENTATIONS) in white just below its top edge, in place."""
    x1, y1, x2, y2 = box
    size = int(np.clip(min(x2 - x1, y2 - y1) // 3, 2, 12))
    centre = ((x1 + x2) // 2, y1 + size + 2)
    if orientation in ("left", "right"):
        sign = -1 if orientation == "left" else 1
        cv2.arrowedLine(image, (centre[0] - sign * size, centre[1]), (centre[0] + sign * size, centre[1]), WHITE, 1,
                        tipLength=0.5)
    else:
        cv2.circle(image, centre, max(size // 2, 1), WHITE, -1 if orientation == "front" else 1)


def draw_forecast(image: np.ndarray, box: np.ndarray, forecast: Prediction | None,
                  orientation: str | None = None) -> None:
    """Draw one pedestrian's box and forecast bar into `image` (H, W, 3) RGB uint8, in place; with an
    `orientation` (front, back, left, right), its mark too."""
    height, width = image.shape[:2]
    x1, y1, x2, y2 = (int(round(v)) for v in np.clip(np.asarray(box, np.float64), 0, [width - 1, height - 1] * 2))
    if orientation is not None:
        draw_orientation(image, (x1, y1, x2, y2), orientation)
    if forecast is None:
        cv2.rectangle(image, (x1, y1), (x2, y2), GREY, 1)
        return
    probabilities = np.asarray(forecast.probabilities, dtype=np.float64)
    cv2.rectangle(image, (x1, y1), (x2, y2), probability_colour(probabilities[-1]), 2 if forecast.complete else 1)
    steps = len(probabilities)
    bar_width = max(x2 - x1, min(2 * steps, width))
    left = int(min(max(x1, 0), max(width - bar_width, 0)))
    top = y1 - BAR_HEIGHT - 2 if y1 - BAR_HEIGHT - 2 >= 0 else min(y2 + 2, height - BAR_HEIGHT)
    cv2.rectangle(image, (left, top), (left + bar_width - 1, top + BAR_HEIGHT - 1), (0, 0, 0), -1)
    edges = np.linspace(0, bar_width, steps + 1).round().astype(int)
    for step, probability in enumerate(probabilities):
        filled = int(round(probability * (BAR_HEIGHT - 2)))
        if filled and edges[step + 1] > edges[step]:
            cv2.rectangle(image, (left + edges[step], top + BAR_HEIGHT - 1 - filled),
                          (left + edges[step + 1] - 1, top + BAR_HEIGHT - 2), probability_colour(probability), -1)


@dataclass
class Source:
    """What `predict` renders: the annotations, and the clip they belong to (None: a blank canvas)."""

    video: Video
    clip: Path | None


def dataset_source(dataset: str, root: Path, video_id: str) -> Source:
    """A dataset's annotations of one video and its video file, if the dataset folder has it."""
    reader = get_reader(dataset)
    if video_id not in reader.list_videos(root):
        raise InputError(f"no {dataset} annotations for video {video_id!r}", root)
    clip = Path(reader.video_path(root, video_id))
    return Source(reader.read_video(root, video_id), clip if clip.is_file() else None)


def clip_source(annotations: Path, clip: Path | None) -> Source:
    """One's own clip and its annotation file in the JAAD format."""
    if clip is not None and not Path(clip).is_file():
        raise InputError("video file not found", clip)
    return Source(jaad.read_annotation_file(annotations), None if clip is None else Path(clip))


def box_appearance(track, row: int) -> tuple[tuple[int, ...] | None, dict[str, int] | None]:
    """(orientation flags, appearance flags by name) of one annotated box, each None where unknown (the box has
    no appearance record), as `Pedestrian` takes them."""
    flags = track.appearance or {}
    found = []
    for names in (ORIENTATION_FIELDS, APPEARANCE_FIELDS):
        values = [int(flags[name][row]) for name in names if name in flags]
        found.append(values if len(values) == len(names) and min(values) >= 0 else None)
    orientation, appearance = found
    return (None if orientation is None else tuple(orientation),
            None if appearance is None else dict(zip(APPEARANCE_FIELDS, appearance)))


def orientation_word(orientation: tuple[int, ...] | None) -> str | None:
    """The one orientation (ORIENTATIONS) four flags set, or None (unknown, none set, or more than one)."""
    if orientation is None or sum(orientation) != 1:
        return None
    return ORIENTATIONS[list(orientation).index(1)]


def frame_objects(video: Video) -> dict[int, tuple[list[Pedestrian], list[FrameObject], list[bool]]]:
    """Frame -> its person boxes (with their annotated orientation and appearance flags, where known, and
    whether each is on this video's own camera) and other objects."""
    by_frame: dict[int, tuple[list[Pedestrian], list[FrameObject], list[bool]]] = {}
    for track in video.tracks:
        offset = float((track.attributes or {}).get("x_offset", 0) or 0)
        for row, (frame, box, occlusion) in enumerate(zip(np.asarray(track.frames).tolist(), track.boxes,
                                                          track.occlusion)):
            pedestrians, _, own = by_frame.setdefault(int(frame), ([], [], []))
            orientation, appearance = box_appearance(track, row)
            pedestrians.append(Pedestrian(track.track_id, box.tolist(), int(occlusion), offset, orientation,
                                          appearance))
            own.append(offset == 0)
    for obj in video.objects:
        offset = float((obj.attributes or {}).get("x_offset", 0) or 0)
        for frame, box in zip(np.asarray(obj.frames).tolist(), obj.boxes):
            by_frame.setdefault(int(frame), ([], [], []))[1].append(FrameObject(obj.kind, box.tolist(),
                                                                                track_id=obj.track_id,
                                                                                x_offset=offset))
    return by_frame


def _frames(source: Source) -> tuple[Iterator[tuple[int, np.ndarray | None]], int, float]:
    """(frame index, RGB or None for a blank canvas) of every frame, their count and the frame rate."""
    video = source.video
    if source.clip is None:
        return ((index, None) for index in range(video.n_frames)), video.n_frames, float(video.fps)
    info = probe_video(source.clip)
    count = info.n_frames if info.n_frames > 0 else video.n_frames
    last = max((int(np.max(item.frames)) for item in (*video.tracks, *video.objects) if len(item.frames)), default=-1)
    if last >= count:  # a clip of another video, or cut short: its boxes would be lost
        raise InputError(f"the clip has {count} frames, but its annotations ({video.video_id}) have boxes up to "
                         f"frame {last}; is it the clip of these annotations?", source.clip)
    fps = info.fps if info.fps > 0 else float(video.fps)
    return iter_frames(source.clip, range(count), expected_size=(video.width, video.height)), count, fps


def render(source: Source, checkpoint: Path, out: Path, progress: bool = True,
           options: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Write the forecast video of `source` to `out` (an .mp4); `options` go to `OnlinePredictor.load`."""
    out = Path(out)
    if out.suffix.lower() != ".mp4":
        raise InputError("the output must be an .mp4 file", out)
    video = source.video
    predictor = OnlinePredictor.load(checkpoint, video.width, video.height, video.fps, scene=video.scene,
                                     **dict(options or {}))
    visual = predictor.features.mode == "visual"
    if visual and source.clip is None:
        raise InputError("the run is in visual mode and needs the video's frames; no video file was found",
                         checkpoint)
    frames, count, fps = _frames(source)
    by_frame = frame_objects(video)
    out.parent.mkdir(parents=True, exist_ok=True)
    drawn = 0
    temporary = out.with_name(f".{out.stem}.partial.mp4")  # OpenCV picks the container by the suffix
    try:
        writer = cv2.VideoWriter(str(temporary), cv2.VideoWriter_fourcc(*"mp4v"), fps, (video.width, video.height))
        if not writer.isOpened():
            raise InputError("OpenCV cannot write an mp4 video here", out)
        try:
            for index, rgb in tqdm(frames, total=count, desc=f"predict {video.video_id}", unit="frame",
                                   disable=not progress, file=sys.stderr):
                pedestrians, objects, own = by_frame.get(index, ([], [], []))
                context = {name: values[index] for name, values in video.context.items() if index < len(values)}
                forecasts = predictor.update(index, pedestrians, objects, context, rgb if visual else None) \
                    if index < video.n_frames else {}
                image = np.full((video.height, video.width, 3), BLANK_GREY, np.uint8) if rgb is None else rgb.copy()
                for pedestrian, on_view in zip(pedestrians, own):
                    if on_view:
                        draw_forecast(image, np.asarray(pedestrian.box), forecasts.get(pedestrian.track_id),
                                      orientation_word(pedestrian.orientation))
                        drawn += 1
                writer.write(cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        finally:
            writer.release()
        os.replace(temporary, out)
    finally:
        temporary.unlink(missing_ok=True)
    return {"out": out, "frames": count, "width": video.width, "height": video.height, "fps": fps,
            "boxes": drawn, "recurrent": predictor.recurrent, "blank": source.clip is None}
