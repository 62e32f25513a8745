"""PIE reader: the CVAT annotation, attribute and OBD XML files of one PIE root -> `Video` records.

Video ids are `<set>_<video>` (e.g. `set01_video_0001`). Pedestrian tracks are kind `beh`
with behaviour cross/action/look/hand_gesture/nod; traffic objects go to `Video.objects` with
kind = their label and the encoded `type` attribute (traffic lights carry a per-box `state`
in `behaviour`). Boxes with outside=1 are skipped. `Video.context` holds the JAAD-style flags
derived from the objects, the 14 OBD signals and a derived `vehicle_action`.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from functools import partial
from pathlib import Path

import numpy as np

from stipgraph.datasets.manifest import load_manifest
from stipgraph.datasets.parsing import (
    MAX_MAGNITUDE,
    check_dataset_root,
    clip_box,
    encode,
    integer,
    label,
    number,
    parse_xml,
    show,
)
from stipgraph.datasets.records import Track, Video
from stipgraph.errors import InputError

NAME = "pie"
ROOT_LAYOUT = "annotations/setNN/video_NNNN_annt.xml (and annotations_attributes/, annotations_vehicle/)"
"""What a PIE root holds, for the message about a folder that is not one."""
MAX_FRAMES = 1_000_000  # about 9 hours at 30 fps; per-frame context arrays are this long
MAX_IMAGE_SIDE = 100_000
_VIDEO_ID = re.compile(r"(set\d+)_(video_\d+)")
REQUIRED_OBD_FIELDS = ("OBD_speed", "heading_angle")
"""OBD attributes a frame element must carry: the vehicle action and the ego-motion features come from them."""
OBD_RANGES = {"OBD_speed": (0.0, 400.0), "latitude": (-90.0, 90.0), "longitude": (-180.0, 180.0)}
"""Bounds of OBD attributes with a physical range (km/h, degrees); the others need only be finite."""


_manifest = partial(load_manifest, NAME)
"""The PIE manifest (layout, vocabularies, fps, OBD fields)."""


def _encode(vocabulary: str, value: str | None, path: Path, record: str) -> int:
    """The code of a word of a PIE vocabulary (`parsing.encode` over the PIE manifest)."""
    return encode(_manifest(), vocabulary, value, path, record)


def split_video_id(video_id: str) -> tuple[str, str]:
    """`set01_video_0001` -> (`set01`, `video_0001`)."""
    match = _VIDEO_ID.fullmatch(video_id)
    if not match:
        raise InputError(f"video id {show(video_id)} is not of the form setNN_video_NNNN")
    return match.group(1), match.group(2)


def annotation_path(root: Path, kind: str, video_id: str) -> Path:
    """Path of one annotation file; kind is annotations|attributes|vehicle."""
    set_id, video = split_video_id(video_id)
    template = {
        "annotations": "annotations/{set}/{video}_annt.xml",
        "attributes": "annotations_attributes/{set}/{video}_attributes.xml",
        "vehicle": "annotations_vehicle/{set}/{video}_obd.xml",
    }[kind]
    return Path(root) / template.format(set=set_id, video=video)


def video_path(root: Path, video_id: str, camera: str | None = None) -> Path:
    """Path of the video clip of one video (PIE has one camera; `camera` is accepted for a uniform reader API)."""
    set_id, video = split_video_id(video_id)
    return Path(root) / "PIE_clips" / set_id / f"{video}.mp4"


def check_root(root: Path) -> Path:
    """Refuse a root that does not exist or has no `annotations/` folder."""
    return check_dataset_root(root, "PIE", "annotations")


def list_videos(root: Path) -> list[str]:
    """All video ids with a spatial annotation file, sorted."""
    root = check_root(root)
    ids = []
    for path in (root / "annotations").glob("set*/video_*_annt.xml"):
        video_id = f"{path.parent.name}_{path.name[: -len('_annt.xml')]}"
        if _VIDEO_ID.fullmatch(video_id):
            ids.append(video_id)
    return sorted(ids)


def read_splits(root: Path, split_type: str = "default") -> dict[str, str]:
    """Map video id -> split by set (train set01/02/04, val set05/06, test set03)."""
    root = check_root(root)
    manifest = _manifest()
    if split_type not in manifest["split_types"]:
        raise InputError(f"unknown split type {show(split_type)}; expected one of {manifest['split_types']}")
    sets = manifest["set_splits"]
    return {v: sets[split_video_id(v)[0]] for v in list_videos(root) if split_video_id(v)[0] in sets}


def _task(annotations: ET.Element, path: Path) -> tuple[int, int, int]:
    task = annotations.find("meta/task")
    if task is None:
        raise InputError("no meta/task element", path)
    n_frames = integer(task.findtext("size"), path, "meta/task/size", "frame count")
    default_width, default_height = _manifest()["image_size"]["default"]
    width_text = task.findtext("original_size/width")
    height_text = task.findtext("original_size/height")
    width = default_width if width_text is None else integer(width_text, path, "meta/task/original_size", "width")
    height = default_height if height_text is None else integer(height_text, path, "meta/task/original_size", "height")
    if not (0 < n_frames <= MAX_FRAMES and 0 < width <= MAX_IMAGE_SIDE and 0 < height <= MAX_IMAGE_SIDE):
        raise InputError(f"size {n_frames} frames {width}x{height} is outside 1..{MAX_FRAMES} frames of "
                         f"1..{MAX_IMAGE_SIDE} pixels", path, "meta/task")
    return n_frames, width, height


# ------------------------------------------------------------------------------ tracks


def _read_track(
    element: ET.Element, index: int, n_frames: int, width: int, height: int, path: Path
) -> tuple[Track, int] | None:
    manifest = _manifest()
    track_label = element.get("label")
    if track_label != "pedestrian" and track_label not in manifest["object_labels"]:
        raise InputError(f"track label {show(track_label)} is not one of {['pedestrian'] + manifest['object_labels']}",
                         path, f"track {index}")
    is_pedestrian = track_label == "pedestrian"
    rows: list[tuple[int, tuple[float, float, float, float], int, dict[str, int]]] = []
    track_id: str | None = None
    object_type: int | None = None
    clipped = 0
    for box_index, box in enumerate(element.findall("box")):
        record = f"track {label(track_id) if track_id else index} box {box_index}"
        outside = box.get("outside", "0").strip()
        if outside not in ("0", "1"):
            raise InputError(f"outside is {show(outside)}, expected 0 or 1", path, record)
        if outside == "1":
            continue
        frame = integer(box.get("frame"), path, record, "frame")
        attributes = {a.get("name"): (a.text or "").strip() for a in box.findall("attribute")}
        box_id = attributes.get("id", "")
        if not box_id:
            raise InputError("box has no id attribute", path, record)
        if track_id is None:
            track_id = box_id
            if track_label in manifest["object_type_vocabularies"]:
                vocabulary = manifest["object_type_vocabularies"][track_label]
                type_record = f"track {label(track_id)} frame {frame}"
                object_type = _encode(vocabulary, attributes.get("type"), path, type_record)
        elif box_id != track_id:
            raise InputError(f"id changes from {show(track_id)} to {show(box_id)} inside one track", path, record)
        record = f"track {label(track_id)} frame {frame}"
        if not 0 <= frame < n_frames:
            raise InputError(f"frame {frame} is outside the video's {n_frames} frames", path, record)
        x1, y1, x2, y2 = (number(box.get(k), path, record, k) for k in ("xtl", "ytl", "xbr", "ybr"))
        if x2 < x1 or y2 < y1:
            raise InputError(f"box ({x1}, {y1}, {x2}, {y2}) has negative size", path, record)
        occluded = box.get("occluded", "0").strip()
        if occluded not in ("0", "1"):
            raise InputError(f"occluded is {show(occluded)}, expected 0 or 1", path, record)
        values: dict[str, int] = {}
        if is_pedestrian:
            if "occlusion" in attributes:
                occlusion = _encode("occlusion", attributes["occlusion"], path, record)
            else:
                occlusion = int(occluded)
            for source, name in manifest["behaviour_map"].items():
                values[name] = _encode(name, attributes.get(source), path, record)
            values["nod"] = int(attributes.get("gesture") == "nod")
        else:
            occlusion = int(occluded)
            if track_label == "traffic_light":
                values["state"] = _encode("traffic_light_state", attributes.get("state", "__undefined__"), path, record)
        kept, was_clipped = clip_box((x1, y1, x2, y2), width, height)
        clipped += int(was_clipped)
        if kept is not None:
            rows.append((frame, kept, occlusion, values))
    if track_id is None:
        return None
    rows.sort(key=lambda r: r[0])
    frames = np.asarray([r[0] for r in rows], dtype=np.int32)
    if len(frames) > 1 and np.any(np.diff(frames) == 0):
        duplicate = int(frames[1:][np.diff(frames) == 0][0])
        raise InputError(f"two boxes for frame {duplicate}", path, f"track {label(track_id)}")
    if is_pedestrian:
        names = list(manifest["behaviour_map"].values()) + ["nod"]
    else:
        names = ["state"] if track_label == "traffic_light" else []
    track = Track(
        track_id=track_id,
        kind="beh" if is_pedestrian else str(track_label),
        frames=frames,
        boxes=np.asarray([r[1] for r in rows], dtype=np.float32).reshape(-1, 4),
        occlusion=np.asarray([r[2] for r in rows], dtype=np.int8),
        behaviour={n: np.asarray([r[3][n] for r in rows], dtype=np.int8) for n in names},
        attributes={} if object_type is None else {"type": object_type},
    )
    return track, clipped


def _read_attributes(path: Path, n_frames: int) -> dict[str, dict[str, int | float]]:
    element = parse_xml(path, "ped_attributes")
    manifest = _manifest()
    integers = set(manifest["integer_attributes"])
    frame_valued = set(manifest["frame_attributes"])
    floats = set(manifest["float_attributes"])
    categorical = set(manifest["categorical_attributes"])
    result: dict[str, dict[str, int | float]] = {}
    for index, pedestrian in enumerate(element.findall("pedestrian")):
        track_id = pedestrian.get("id")
        record = f"pedestrian {label(track_id) if track_id else index}"
        if not track_id:
            raise InputError("pedestrian has no id", path, record)
        values: dict[str, int | float] = {}
        for name, text in pedestrian.attrib.items():
            if name in integers:
                value = integer(text, path, record, name)
                if name in frame_valued and not (value == -1 or 0 <= value < n_frames):
                    raise InputError(f"{name} is {value}, not -1 or a frame of the video's {n_frames}", path, record)
                if name == "crossing" and value not in (-1, 0, 1):
                    raise InputError(f"crossing is {value}, expected -1, 0 or 1", path, record)
                if name == "num_lanes" and not 0 <= value <= 100:
                    raise InputError(f"num_lanes is {value}, expected 0..100", path, record)
                values[name] = value
            elif name in floats:
                value = number(text, path, record, name)
                if not 0.0 <= value <= 1.0:
                    raise InputError(f"{name} is {show(text)}, not a probability", path, record)
                values[name] = value
            elif name in categorical:
                values[name] = _encode(name, text, path, record)
        if track_id in result:
            raise InputError(f"pedestrian {show(track_id)} occurs twice", path, record)
        result[track_id] = values
    return result


# ------------------------------------------------------------------------------ context


def _traffic_context(objects: list[Track], n_frames: int) -> dict[str, np.ndarray]:
    manifest = _manifest()
    context = {name: np.zeros(n_frames, np.int8) for name in ("ped_sign", "stop_sign", "ped_crossing", "traffic_light")}
    light_codes = {1: 1, 3: 2, 2: 3}  # PIE state red/green/yellow -> JAAD-style red 1, green 2, yellow 3
    best = np.full((n_frames, 2), -1.0)  # (is regular, box area) of the light chosen per frame
    for track in objects:
        if track.kind == "sign":
            if track.attributes.get("type") in manifest["ped_sign_types"]:
                context["ped_sign"][track.frames] = 1
            if track.attributes.get("type") in manifest["stop_sign_types"]:
                context["stop_sign"][track.frames] = 1
        elif track.kind == "crosswalk":
            context["ped_crossing"][track.frames] = 1
        elif track.kind == "traffic_light":
            regular = float(track.attributes.get("type") == 0)
            areas = (track.boxes[:, 2] - track.boxes[:, 0]) * (track.boxes[:, 3] - track.boxes[:, 1])
            for frame, area, state in zip(track.frames, areas, track.behaviour["state"]):
                if int(state) in light_codes and (regular, float(area)) > tuple(best[frame]):
                    best[frame] = (regular, float(area))
                    context["traffic_light"][frame] = light_codes[int(state)]
    context["traffic_known"] = np.ones(n_frames, np.int8)
    return context


def _vehicle_action(speed_kmh: np.ndarray, known: np.ndarray, fps: float) -> np.ndarray:
    manifest = _manifest()
    thresholds = manifest["vehicle_action_thresholds"]
    words = manifest["vocabularies"]["vehicle_action"]
    n = len(speed_kmh)
    half = max(1, int(round(thresholds["window_s"] * fps)))
    index = np.arange(n)
    after, before = np.minimum(index + half, n - 1), np.maximum(index - half, 0)
    span = np.maximum(after - before, 1) / fps
    rate = (speed_kmh[after] - speed_kmh[before]) / span
    action = np.where(speed_kmh < thresholds["slow_kmh"], words.index("moving_slow"), words.index("moving_fast"))
    action = np.where(rate > thresholds["change_kmh_per_s"], words.index("accelerating"), action)
    action = np.where(rate < -thresholds["change_kmh_per_s"], words.index("decelerating"), action)
    action = np.where(speed_kmh < thresholds["stopped_kmh"], words.index("stopped"), action)
    return np.where(known > 0, action, 0).astype(np.int8)


def _obd_value(element: ET.Element, source: str, path: Path, record: str) -> float | None:
    """One OBD attribute of a frame element (None when absent and optional), refused outside its range."""
    text = element.get(source)
    if text is None:
        if source in REQUIRED_OBD_FIELDS:
            raise InputError(f"{source} is missing", path, record)
        return None
    value = number(text, path, record, source)
    low, high = OBD_RANGES.get(source, (-MAX_MAGNITUDE, MAX_MAGNITUDE))
    if not low <= value <= high:
        raise InputError(f"{source} is {show(text)}, outside {low:g}..{high:g}", path, record)
    return value


def _vehicle_context(path: Path, n_frames: int, fps: float) -> dict[str, np.ndarray]:
    fields = _manifest()["obd_fields"]
    context = {name: np.zeros(n_frames, np.float32) for name in fields.values()}
    known = np.zeros(n_frames, np.int8)
    if path.exists():
        element = parse_xml(path, None)
        for index, frame_element in enumerate(element.iter("frame")):
            frame = integer(frame_element.get("id"), path, f"frame element {index}", "frame id")
            record = f"frame {frame}"
            if not 0 <= frame < n_frames:
                raise InputError(f"frame {frame} is outside the video's {n_frames} frames", path, record)
            if known[frame]:
                raise InputError(f"frame {frame} occurs twice", path, record)
            for source, name in fields.items():
                value = _obd_value(frame_element, source, path, record)
                if value is not None:
                    context[name][frame] = value
            known[frame] = 1
    context["vehicle_known"] = known
    context["vehicle_action"] = _vehicle_action(context["obd_speed"].astype(np.float64), known, fps)
    return context


# ------------------------------------------------------------------------------ videos


def read_video(root: Path, video_id: str) -> Video:
    """Read the annotation, attribute and (if present) OBD files of one video into a `Video`."""
    root = Path(root)
    path = annotation_path(root, "annotations", video_id)
    annotations = parse_xml(path, "annotations")
    n_frames, width, height = _task(annotations, path)
    fps = float(_manifest()["fps"])
    tracks: list[Track] = []
    objects: list[Track] = []
    clipped = 0
    seen: set[str] = set()
    for index, element in enumerate(annotations.findall("track")):
        result = _read_track(element, index, n_frames, width, height, path)
        if result is None:
            continue
        track, track_clipped = result
        if track.track_id in seen:
            raise InputError(f"track id {show(track.track_id)} occurs twice", path, f"track {index}")
        seen.add(track.track_id)
        clipped += track_clipped
        (tracks if track.kind == "beh" else objects).append(track)
    attributes = _read_attributes(annotation_path(root, "attributes", video_id), n_frames)
    for track in tracks:
        track.attributes = dict(attributes.get(track.track_id, {}))
    context = _traffic_context(objects, n_frames)
    context.update(_vehicle_context(annotation_path(root, "vehicle", video_id), n_frames, fps))
    return Video(video_id=video_id, n_frames=n_frames, width=width, height=height, fps=fps, tracks=tracks,
                 context=context, objects=objects, scene={}, clipped_boxes=clipped)


def intention_window(track: Track) -> np.ndarray:
    """Frames of a pedestrian track from `exp_start_point` to `critical_point` inclusive (PIE intention)."""
    start = track.attributes.get("exp_start_point")
    end = track.attributes.get("critical_point")
    if start is None or end is None:
        return np.zeros(0, dtype=np.int32)
    return track.frames[(track.frames >= int(start)) & (track.frames <= int(end))]
