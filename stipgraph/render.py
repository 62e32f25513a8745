"""A video (a dataset's, one's own clip with JAAD annotations or a tracker's output, or a blank canvas) and a
run -> an mp4 with every pedestrian's forecast drawn so a person can read it.

Each pedestrian gets a box coloured by its crossing probability at the end of the horizon (green 0,
yellow 0.5, red 1; thin while fewer than T frames of the track were seen, grey before the first
forecast), a label with its track id and that probability in per cent, and beside the box a chart of
the K-frame forecast with the ground truth where the annotations have it. Every frame carries its
number and time, the scene context where known (traffic light, ego vehicle), a legend, other
annotated objects, and a banner when there is no video. The mp4 has the source's frame count and size.
A box whose orientation the annotations give (JAAD's appearance file) carries a white mark of it below
its top edge, the orientation the predictor was given: an arrow pointing left or right, a filled dot for
front (facing the camera), a ring for back.

The forecasts come from `OnlinePredictor` fed the boxes frame by frame (geometry mode needs only them;
visual mode also the decoded frames), so every box shows what the model would have said online at
that frame.
"""
from __future__ import annotations

import csv
import io
import os
import sys
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from stipgraph.cache.schema import APPEARANCE_FIELDS, ORIENTATION_FIELDS
from stipgraph.datasets import jaad
from stipgraph.datasets.mot import read_mot_tracks
from stipgraph.datasets.records import Video
from stipgraph.datasets.registry import get_reader
from stipgraph.errors import InputError
from stipgraph.extract.video import iter_frames, probe_video
from stipgraph.io import write_bytes_atomic
from stipgraph.online import FrameObject, OnlinePredictor, Pedestrian, Prediction
from stipgraph.online.inputs import ORIENTATIONS

BLANK_GREY = 48
"""Grey level of the blank canvas drawn when a dataset has no video."""
GREY = (160, 160, 160)
WHITE = (255, 255, 255)
TRUTH = (80, 200, 255)
"""Colour of the ground truth line in each forecast chart (light blue)."""
OBJECT = (120, 170, 255)
BANNER = (200, 30, 30)
PANEL = (16, 16, 16)
FONT = cv2.FONT_HERSHEY_SIMPLEX

Box = tuple[int, int, int, int]
"""A drawn region, x1, y1, x2, y2 in pixels (inclusive)."""


def probability_colour(probability: float) -> tuple[int, int, int]:
    """RGB of a crossing probability: green at 0, yellow at 0.5, red at 1."""
    p = float(np.clip(probability, 0.0, 1.0))
    return (round(255 * min(1.0, 2 * p)), round(255 * min(1.0, 2 * (1 - p))), 0)


@dataclass(frozen=True)
class Style:
    """Sizes of everything drawn, scaled to the frame: readable on 1920x1080 and still legible at 320x180."""

    scale: float
    thickness: int
    chart: tuple[int, int]  # forecast chart width, height

    @classmethod
    def for_frame(cls, width: int, height: int) -> Style:
        scale = max(0.35, min(width, height * 16 / 9) / 1920 * 1.1)
        return cls(scale, max(1, round(scale * 2)), (max(48, int(160 * scale)), max(24, int(70 * scale))))


def text_size(text: str, style: Style) -> tuple[int, int]:
    """(width, height) of `text` in pixels, its background margin included."""
    (width, height), baseline = cv2.getTextSize(text, FONT, style.scale, style.thickness)
    pad = max(2, int(4 * style.scale))
    return width + 2 * pad, height + baseline + 2 * pad


def draw_label(image: np.ndarray, text: str, at: tuple[int, int], style: Style, colour=WHITE,
               background=PANEL) -> Box:
    """Text on a filled box whose top-left corner is `at` (moved inside the image); returns the box."""
    height, width = image.shape[:2]
    box_width, box_height = text_size(text, style)
    left = int(min(max(at[0], 0), max(width - box_width, 0)))
    top = int(min(max(at[1], 0), max(height - box_height, 0)))
    pad = max(2, int(4 * style.scale))
    cv2.rectangle(image, (left, top), (left + box_width - 1, top + box_height - 1), background, -1)
    baseline = cv2.getTextSize(text, FONT, style.scale, style.thickness)[1]
    cv2.putText(image, text, (left + pad, top + box_height - pad - baseline), FONT, style.scale, colour,
                style.thickness, cv2.LINE_AA)
    return left, top, left + box_width - 1, top + box_height - 1


def draw_chart(image: np.ndarray, at: tuple[int, int], probabilities: np.ndarray, truth: np.ndarray | None,
               style: Style) -> Box:
    """The K-frame forecast as a line over a dark panel (probability 0 at the bottom, 1 at the top, a tick
    at 0.5), each segment coloured by its probability; `truth` (K,) with NaN where unknown: the ground
    truth (crossing 1, not 0) as a light-blue step line."""
    height, width = image.shape[:2]
    chart_width, chart_height = style.chart
    left = int(min(max(at[0], 0), max(width - chart_width, 0)))
    top = int(min(max(at[1], 0), max(height - chart_height, 0)))
    right, bottom = left + chart_width - 1, top + chart_height - 1
    patch = image[top:bottom + 1, left:right + 1]
    patch[:] = (0.3 * patch + 0.7 * np.array(PANEL)).astype(np.uint8)  # see-through: boxes behind stay visible
    cv2.rectangle(image, (left, top), (right, bottom), GREY, 1)
    middle = (top + bottom) // 2
    for x in range(left + 3, right - 2, 6):
        cv2.line(image, (x, middle), (min(x + 2, right - 3), middle), GREY, 1)
    steps = len(probabilities)
    pad = max(3, chart_height // 8)  # lines at 0 and 1 stay clear of the frame
    xs = np.linspace(left + pad, right - pad, max(steps, 2))
    inner = chart_height - 1 - 2 * pad

    def y_of(value: float) -> int:
        return round(bottom - pad - float(np.clip(value, 0, 1)) * inner)

    line = max(1, style.thickness)
    if truth is not None:
        for step in range(steps):
            if np.isfinite(truth[step]):
                x1 = round(xs[step])
                x2 = round(xs[min(step + 1, steps - 1)]) if step + 1 < steps else right - pad
                cv2.line(image, (x1, y_of(truth[step])), (x2, y_of(truth[step])), TRUTH, line + 1)
                if step + 1 < steps and np.isfinite(truth[step + 1]) and truth[step + 1] != truth[step]:
                    cv2.line(image, (x2, y_of(truth[step])), (x2, y_of(truth[step + 1])), TRUTH, line + 1)
    if steps == 1:
        y = y_of(probabilities[0])
        cv2.line(image, (left + pad, y), (right - pad, y), probability_colour(probabilities[0]), line, cv2.LINE_AA)
    for step in range(steps - 1):
        colour = probability_colour((probabilities[step] + probabilities[step + 1]) / 2)
        cv2.line(image, (round(xs[step]), y_of(probabilities[step])),
                 (round(xs[step + 1]), y_of(probabilities[step + 1])), colour, line, cv2.LINE_AA)
    return left, top, right, bottom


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


def draw_forecast(image: np.ndarray, box: np.ndarray, forecast: Prediction | None, track_id: str | None = None,
                  truth: np.ndarray | None = None, style: Style | None = None,
                  parts: Sequence[str] = ("chart", "box"), taken: list[Box] | None = None,
                  orientation: str | None = None) -> dict[str, Box]:
    """Draw one pedestrian into `image` (H, W, 3) RGB uint8, in place: its box coloured by the crossing
    probability at the end of the horizon (grey before the first forecast, thin while fewer than T frames
    were seen) with a label of its id and that probability (part `box`), and a chart of the K-frame
    forecast beside the box with the ground truth where `truth` has it (part `chart`; `render` draws every
    chart first, so boxes and ids stay on top). Labels and charts avoid the regions in `taken` where they
    can, and are added to it. With an `orientation` (front, back, left, right) the box carries its mark.
    Returns the drawn regions by name."""
    height, width = image.shape[:2]
    style = style or Style.for_frame(width, height)
    x1, y1, x2, y2 = (round(v) for v in np.clip(np.asarray(box, np.float64), 0, [width - 1, height - 1] * 2))
    name = "?" if track_id is None else str(track_id)
    regions: dict[str, Box] = {}
    if orientation is not None and "box" in parts:
        draw_orientation(image, (x1, y1, x2, y2), orientation)
    if forecast is None:
        if "box" in parts:
            cv2.rectangle(image, (x1, y1), (x2, y2), GREY, 1)
            label = f"{name} (no forecast yet)"
            regions["label"] = draw_label(image, label, (x1, y1 - text_size(label, style)[1]), style, GREY)
        return regions
    probabilities = np.asarray(forecast.probabilities, dtype=np.float64)
    if "chart" in parts:
        chart_width, chart_height = style.chart
        places = [(x2 + 3, y1), (x1 - 3 - chart_width, y1), (x1, y2 + 3), (x1, y1 - chart_height - 3)]
        inside = [(x, y) for x, y in places if 0 <= x and x + chart_width <= width and 0 <= y
                  and y + chart_height <= height] or places[:1]
        at = next((place for place in inside if not _overlaps(place, style.chart, taken)), inside[0])
        regions["chart"] = draw_chart(image, at, probabilities, truth, style)
    if "box" in parts:
        colour = probability_colour(probabilities[-1])
        cv2.rectangle(image, (x1, y1), (x2, y2), colour, 2 * style.thickness if forecast.complete else 1)
        label = f"{name} {100 * probabilities[-1]:.0f}%"
        size = text_size(label, style)
        tops = [y1 - size[1] - step * size[1] for step in range(4) if y1 - size[1] - step * size[1] >= 0] or [y2 + 1]
        top = next((y for y in tops if not _overlaps((x1, y), size, taken)), tops[0])
        regions["label"] = draw_label(image, label, (x1, top), style, colour)
    if taken is not None:
        taken.extend(regions.values())
    return regions


def _overlaps(at: tuple[int, int], size: tuple[int, int], taken: list[Box] | None) -> bool:
    """Whether a region of `size` at `at` overlaps one already drawn (crowds: labels and charts step aside)."""
    left, top = at
    right, bottom = left + size[0] - 1, top + size[1] - 1
    return any(left <= x2 and x1 <= right and top <= y2 and y1 <= bottom for x1, y1, x2, y2 in taken or ())


def draw_legend(image: np.ndarray, horizon: int, obs_frames: int, truth: bool, style: Style) -> Box:
    """The key, top right: the colour scale of the crossing probability and what boxes and lines mean."""
    width = image.shape[1]
    lines = [(f"crossing probability at +{horizon} frames", WHITE), ("", WHITE),
             (f"line: forecast, next {horizon} frames", WHITE)]
    if truth:
        lines.append(("blue line: ground truth, high = crossing", TRUTH))
    lines += [(f"thin box: under {obs_frames} frames seen", WHITE), ("grey box: no forecast yet", GREY)]
    sizes = [text_size(text or "0%", style) for text, _ in lines]
    panel_width = max(w for w, _ in sizes)
    panel_height = sum(h for _, h in sizes)
    left, top = max(width - panel_width - 4, 0), 4
    cv2.rectangle(image, (left, top), (left + panel_width - 1, top + panel_height - 1), PANEL, -1)
    y = top
    for (text, colour), (_, line_height) in zip(lines, sizes):
        if text:
            draw_label(image, text, (left, y), style, colour)
        else:  # the colour scale, 0% to 100%
            low, high = draw_label(image, "0%", (left, y), style), text_size("100%", style)[0]
            draw_label(image, "100%", (left + panel_width - high, y), style)
            pad = max(2, int(4 * style.scale))
            start, stop = low[2] + pad, left + panel_width - high - pad
            for x in range(start, stop):
                cv2.line(image, (x, y + pad), (x, y + line_height - pad),
                         probability_colour((x - start) / max(stop - start - 1, 1)), 1)
        y += line_height
    return left, top, left + panel_width - 1, top + panel_height - 1


def context_words(context: Mapping[str, float], spec: Any) -> str:
    """The frame's scene context in words (`traffic light red, ego moving_slow, stop sign`), from the
    dataset's context spec; what its `*_known` flags mark unknown is left out."""
    if spec is None or not context:
        return ""
    known = {flag: bool(context.get(flag, 0)) for flag in spec.known_flags}
    traffic_known = known.get("traffic_known", True)
    vehicle_known = known.get("vehicle_known", True)
    words = []
    for name, vocabulary in spec.categorical:
        if name not in context:
            continue
        if (name.startswith("vehicle") and not vehicle_known) or (not name.startswith("vehicle")
                                                                  and not traffic_known):
            continue
        code = int(context[name])
        if 0 <= code < len(vocabulary) and vocabulary[code] != "n/a":
            words.append(f"{'ego' if name == 'vehicle_action' else name.replace('_', ' ')} {vocabulary[code]}")
    if traffic_known:
        words += [name.replace("_", " ") for name in spec.binary if context.get(name)]
    words += [f"{name.replace('_', ' ')} {context[name]:g}" for name, _ in spec.scalar if name in context]
    return ", ".join(words)


def draw_frame_panels(image: np.ndarray, frame: int, count: int, fps: float, context: str, blank: bool,
                      style: Style) -> dict[str, Box]:
    """Frame number (top left), the banner of a blank canvas (top centre) and the scene context (bottom left)."""
    height, width = image.shape[:2]
    regions = {"frame": draw_label(image, f"frame {frame}/{count - 1}  {frame / fps:.1f} s", (4, 4), style)}
    if blank:
        banner = "NO VIDEO: boxes on a blank canvas"
        banner_width = text_size(banner, style)[0]
        regions["banner"] = draw_label(image, banner, ((width - banner_width) // 2, regions["frame"][3] + 4),
                                       style, WHITE, BANNER)
    text = f"context: {context}" if context else "context: unknown"
    regions["context"] = draw_label(image, text, (4, height - text_size(text, style)[1] - 4), style)
    return regions


def draw_object(image: np.ndarray, kind: str, box: Sequence[float], style: Style) -> None:
    """Another annotated object (vehicle, traffic light, ...): a thin box with its class."""
    height, width = image.shape[:2]
    x1, y1, x2, y2 = (round(v) for v in np.clip(np.asarray(box, np.float64), 0, [width - 1, height - 1] * 2))
    cv2.rectangle(image, (x1, y1), (x2, y2), OBJECT, 1)
    small = Style(style.scale * 0.8, 1, style.chart)
    draw_label(image, kind.replace("_", " "), (x1, y2 + 1), small, OBJECT)


@dataclass
class Source:
    """What `predict` renders: the annotations, the clip they belong to (None: a blank canvas), the dataset
    whose context vocabulary they use (None: no context, as a tracker's output) and what they lack."""

    video: Video
    clip: Path | None
    dataset: str | None = "jaad"
    missing: tuple[str, ...] = ()


def dataset_source(dataset: str, root: Path, video_id: str) -> Source:
    """A dataset's annotations of one video and its video file, if the dataset folder has it."""
    reader = get_reader(dataset)
    if video_id not in reader.list_videos(root):
        raise InputError(f"no {dataset} annotations for video {video_id!r}", root)
    clip = Path(reader.video_path(root, video_id))
    return Source(reader.read_video(root, video_id), clip if clip.is_file() else None, dataset)


def clip_source(annotations: Path, clip: Path | None) -> Source:
    """One's own clip and its annotation file in the JAAD format."""
    if clip is not None and not Path(clip).is_file():
        raise InputError("video file not found", clip)
    return Source(jaad.read_annotation_file(annotations), None if clip is None else Path(clip), "jaad")


def tracks_source(tracks: Path, clip: Path, classes: str | None = None) -> Source:
    """Any clip and a multi-object tracker's output for it in the MOTChallenge format (`datasets.mot`):
    the frame context and the scene are unknown, and so are other objects unless `classes` reads them."""
    if not Path(clip).is_file():
        raise InputError("video file not found", clip)
    info = probe_video(clip)
    if info.n_frames <= 0 or info.width <= 0 or info.height <= 0:
        raise InputError("OpenCV reads no frames from this video", clip)
    video = read_mot_tracks(tracks, info.n_frames, info.width, info.height, info.fps if info.fps > 0 else 30.0,
                            classes=classes)
    missing = ["frame context (traffic light, signs, ego vehicle)", "scene (road type)"]
    if classes is None:
        missing.insert(0, "other objects (vehicles, traffic lights, signs: give --track-classes for a tracker "
                          "that writes a class column)")
    return Source(video, Path(clip), None, tuple(missing))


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


def crossing_truth(video: Video) -> dict[str, dict[int, int]]:
    """Track id -> frame -> its `cross` label, for the tracks that have one (drawn beside the forecast as the
    ground truth; a label is a target, so it never reaches the model)."""
    truth = {}
    for track in video.tracks:
        cross = track.behaviour.get("cross")
        if cross is not None and len(cross):
            truth[track.track_id] = dict(zip(np.asarray(track.frames).tolist(), np.asarray(cross).tolist()))
    return truth


def future_truth(labels: Mapping[int, int] | None, frame: int, horizon: int) -> np.ndarray | None:
    """The labels of frames frame+1 .. frame+horizon (NaN where the track has none); None without labels."""
    if not labels:
        return None
    values = np.array([labels.get(frame + step, np.nan) for step in range(1, horizon + 1)], np.float64)
    values[values < 0] = np.nan
    return values if np.isfinite(values).any() else None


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


def _context_spec(dataset: str | None) -> Any:
    if dataset is None:
        return None
    from stipgraph.extract.geometry import context_spec

    return context_spec(dataset)


def render(source: Source, checkpoint: Path, out: Path, progress: bool = True,
           options: Mapping[str, Any] | None = None, csv_out: Path | None = None) -> dict[str, Any]:
    """Write the forecast video of `source` to `out` (an .mp4), and with `csv_out` every forecast as a CSV
    row (frame, track, box, complete, p_1 .. p_K); `options` go to `OnlinePredictor.load`."""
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
    truth = crossing_truth(video)
    spec = _context_spec(source.dataset)
    style = Style.for_frame(video.width, video.height)
    out.parent.mkdir(parents=True, exist_ok=True)
    drawn, rows = 0, []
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
                for obj in objects:
                    if obj.x_offset == 0:
                        draw_object(image, obj.kind, obj.box, style)
                for pedestrian in pedestrians:
                    forecast = forecasts.get(pedestrian.track_id)
                    if forecast is not None:
                        rows.append((index, pedestrian.track_id, *np.asarray(pedestrian.box, float).tolist(),
                                     int(forecast.complete), *np.asarray(forecast.probabilities).tolist()))
                shown = [pedestrian for pedestrian, on_view in zip(pedestrians, own) if on_view]
                taken: list[Box] = []
                for part in ("chart", "box"):  # every chart first: boxes and ids stay on top
                    for pedestrian in shown:
                        labels = future_truth(truth.get(pedestrian.track_id), index, predictor.horizon)
                        draw_forecast(image, np.asarray(pedestrian.box), forecasts.get(pedestrian.track_id),
                                      pedestrian.track_id, labels, style, parts=(part,), taken=taken,
                                      orientation=orientation_word(pedestrian.orientation))
                drawn += len(shown)
                draw_frame_panels(image, index, count, fps, context_words(context, spec), source.clip is None, style)
                draw_legend(image, predictor.horizon, predictor.obs_frames, bool(truth), style)
                writer.write(cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        finally:
            writer.release()
        if csv_out is not None:
            write_forecast_csv(csv_out, rows, predictor.horizon)
        os.replace(temporary, out)
    finally:
        temporary.unlink(missing_ok=True)
    return {"out": out, "frames": count, "width": video.width, "height": video.height, "fps": fps,
            "boxes": drawn, "recurrent": predictor.recurrent, "blank": source.clip is None,
            "forecasts": len(rows), "csv": csv_out}


def write_forecast_csv(path: Path, rows: Sequence[tuple], horizon: int) -> None:
    """Every forecast, one row per frame and track: frame, track, x1, y1, x2, y2, complete, p_1 .. p_K."""
    header = ["frame", "track", "x1", "y1", "x2", "y2", "complete", *(f"p_{step}" for step in range(1, horizon + 1))]
    buffer = io.StringIO()
    table = csv.writer(buffer, lineterminator="\n")
    table.writerow(header)
    for frame, track, *values in rows:
        box, complete, probabilities = values[:4], values[4], values[5:]
        table.writerow([frame, track, *(f"{v:.1f}" for v in box), complete, *(f"{p:.6f}" for p in probabilities)])
    write_bytes_atomic(Path(path), buffer.getvalue().encode("utf-8"))
