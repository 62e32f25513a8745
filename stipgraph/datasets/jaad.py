"""JAAD 2.0 reader: the annotation XML folders of one JAAD root -> `Video` records."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from functools import partial
from pathlib import Path

import numpy as np

from stipgraph.datasets import jaad_appearance
from stipgraph.datasets.manifest import load_manifest
from stipgraph.datasets.parsing import check_dataset_root, clip_box, encode, read_text
from stipgraph.datasets.parsing import integer as _int
from stipgraph.datasets.parsing import label as _label
from stipgraph.datasets.parsing import number as _float
from stipgraph.datasets.parsing import parse_xml as _parse
from stipgraph.datasets.parsing import show as _show
from stipgraph.datasets.records import BEHAVIOUR_NAMES, Track, Video
from stipgraph.errors import InputError

NAME = "jaad"
ROOT_LAYOUT = ("annotations/video_NNNN.xml (and annotations_attributes/, annotations_traffic/, annotations_vehicle/, "
               "split_ids/; annotations_appearance/ optional)")
"""What a JAAD root holds, for the message about a folder that is not one."""

MAX_FRAMES = 1_000_000
"""Largest frame count accepted (about 9 hours at 30 fps); per-frame arrays are this long."""

MAX_IMAGE_SIDE = 100_000
"""Largest image width or height accepted, in pixels."""

INTEGER_RANGES = {
    "crossing": (-1, 1),
    "num_lanes": (0, 10_000),
    "group_size": (0, 10_000),
}
"""Inclusive bounds of the per-track integer attributes; the frame-valued ones are -1 or a frame."""

FRAME_ATTRIBUTES = ("crossing_point", "decision_point")


_manifest = partial(load_manifest, NAME)
"""The JAAD manifest (layout, vocabularies, fps)."""


def _encode(vocabulary: str, value: str | None, path: Path, record: str) -> int:
    """The code of a word of a JAAD vocabulary (`parsing.encode` over the JAAD manifest)."""
    return encode(_manifest(), vocabulary, value, path, record)


def annotation_path(root: Path, kind: str, video_id: str) -> Path:
    """Path of one annotation file; kind is annotations|attributes|traffic|vehicle|appearance."""
    template = {
        "appearance": "annotations_appearance/{video}_appearance.xml",
        "annotations": "annotations/{video}.xml",
        "attributes": "annotations_attributes/{video}_attributes.xml",
        "traffic": "annotations_traffic/{video}_traffic.xml",
        "vehicle": "annotations_vehicle/{video}_vehicle.xml",
    }[kind]
    return Path(root) / template.format(video=video_id)


def appearance_groups(root: Path) -> tuple[str, ...]:
    """The optional input groups a root gives the cache: both with `annotations_appearance/`, none without."""
    return jaad_appearance.appearance_groups(root)


def missing_appearance(root: Path, video_ids: list[str]) -> list[str]:
    """The videos whose appearance file is missing from the root's `annotations_appearance/`."""
    return jaad_appearance.missing_appearance(root, video_ids)


def video_path(root: Path, video_id: str, camera: str | None = None) -> Path:
    """Path of the video clip of one video (JAAD has one camera; `camera` is accepted for a uniform reader API)."""
    return Path(root) / "JAAD_clips" / f"{video_id}.mp4"


def check_root(root: Path) -> Path:
    """Refuse a root that does not exist or has no `annotations/` folder."""
    return check_dataset_root(root, "JAAD", "annotations")


def list_videos(root: Path) -> list[str]:
    """All video ids with a main annotation file, sorted."""
    root = check_root(root)
    return sorted(p.stem for p in (root / "annotations").glob("video_*.xml"))


def read_splits(root: Path, split_type: str = "default") -> dict[str, str]:
    """Map video id -> split name from `split_ids/<split_type>/{train,val,test}.txt`.

    Videos of the root that no split file names are left out of the map; a split file
    naming a video that has no annotation file is an error.
    """
    root = check_root(root)
    manifest = _manifest()
    if split_type not in manifest["split_types"]:
        raise InputError(f"unknown split type {split_type!r}; expected one of {manifest['split_types']}")
    folder = root / "split_ids" / split_type
    if not folder.is_dir():
        raise InputError("split folder is missing", folder)
    available = set(list_videos(root))
    splits: dict[str, str] = {}
    for split in manifest["splits"]:
        path = folder / f"{split}.txt"
        if not path.exists():
            continue
        text = read_text(path)
        for line_number, line in enumerate(text.splitlines(), 1):
            video_id = line.strip()
            if not video_id:
                continue
            if video_id not in available:
                raise InputError(
                    f"names video {_show(video_id)} but "
                    f"{annotation_path(root, 'annotations', _label(video_id))} is missing",
                    path,
                    f"line {line_number}",
                )
            if splits.get(video_id, split) != split:
                raise InputError(
                    f"names video {_show(video_id)}, which {splits[video_id]}.txt names too",
                    path,
                    f"line {line_number}",
                )
            splits[video_id] = split
    return splits


def _task(annotations: ET.Element, path: Path) -> tuple[int, int, int, dict[str, int]]:
    task = annotations.find("meta/task")
    if task is None:
        raise InputError("no meta/task element", path)
    n_frames = _int(task.findtext("size"), path, "meta/task/size", "frame count")
    width = _int(task.findtext("original_size/width"), path, "meta/task/original_size", "width")
    height = _int(task.findtext("original_size/height"), path, "meta/task/original_size", "height")
    if n_frames <= 0 or width <= 0 or height <= 0:
        raise InputError(f"size {n_frames} frames {width}x{height} is not positive", path, "meta/task")
    if n_frames > MAX_FRAMES or max(width, height) > MAX_IMAGE_SIDE:
        raise InputError(
            f"size {n_frames} frames {width}x{height} exceeds {MAX_FRAMES} frames or {MAX_IMAGE_SIDE} pixels",
            path,
            "meta/task",
        )
    scene = {}
    for name in ("time_of_day", "weather", "location"):
        text = task.findtext(f"video_attributes/{name}")
        scene[name] = _encode(name, text, path, f"video_attributes/{name}") if text is not None else -1
    return n_frames, width, height, scene


def _read_track(
    element: ET.Element, index: int, n_frames: int, width: int, height: int, path: Path
) -> tuple[Track | None, int]:
    """One <track> as a Track (None when no box is left) and its number of clipped boxes."""
    label = element.get("label")
    kinds = _manifest()["track_labels"]
    if label not in kinds:
        raise InputError(f"track label {_show(label)} is not one of {sorted(kinds)}", path, f"track {index}")
    kind = kinds[label]
    frames, boxes, occlusion = [], [], []
    behaviour: dict[str, list[int]] = {name: [] for name in BEHAVIOUR_NAMES} if kind == "beh" else {}
    track_id = old_id = None
    clipped = 0
    for box_index, box in enumerate(element.iter("box")):
        record = f"track {index} box {box_index}"
        outside = box.get("outside", "0")
        if outside not in ("0", "1"):
            raise InputError(f"outside is {_show(outside)}, expected 0 or 1", path, record)
        if outside == "1":
            continue
        frame = _int(box.get("frame"), path, record, "frame")
        record = f"track {_label(track_id) if track_id else index} frame {frame}"
        if not 0 <= frame < n_frames:
            raise InputError(f"frame {frame} is outside the video's {n_frames} frames", path, record)
        x1, y1, x2, y2 = (_float(box.get(k), path, record, k) for k in ("xtl", "ytl", "xbr", "ybr"))
        attributes = {a.get("name"): (a.text or "") for a in box.findall("attribute")}
        box_id = attributes.get("id", "").strip()
        if not box_id:
            raise InputError("box has no id attribute", path, record)
        if track_id is None:
            track_id, old_id = box_id, attributes.get("old_id", "").strip()
        elif box_id != track_id:
            raise InputError(f"id changes from {_show(track_id)} to {_show(box_id)} inside one track", path, record)
        if x2 < x1 or y2 < y1:
            raise InputError(f"box ({x1}, {y1}, {x2}, {y2}) has negative size", path, record)
        kept, was_clipped = clip_box((x1, y1, x2, y2), width, height)
        clipped += int(was_clipped)
        if kept is None:
            continue  # entirely outside the image: nothing left to describe
        if "occlusion" in attributes:
            occ = _encode("occlusion", attributes["occlusion"], path, record)
        else:
            occ = 1 if box.get("occluded", "0") == "1" else 0
        frames.append(frame)
        boxes.append(kept)
        occlusion.append(occ)
        for name in behaviour:
            behaviour[name].append(_encode(name, attributes.get(name), path, record))
    if track_id is None or not frames:
        return None, clipped
    order = np.argsort(np.asarray(frames, dtype=np.int64), kind="stable")
    frames_array = np.asarray(frames, dtype=np.int32)[order]
    if len(frames_array) > 1 and np.any(np.diff(frames_array) == 0):
        duplicate = int(frames_array[1:][np.diff(frames_array) == 0][0])
        raise InputError(f"two boxes for frame {duplicate}", path, f"track {_label(track_id)}")
    track = Track(
        track_id=track_id,
        kind=kind,
        frames=frames_array,
        boxes=np.asarray(boxes, dtype=np.float32).reshape(-1, 4)[order],
        occlusion=np.asarray(occlusion, dtype=np.int8)[order],
        old_id=old_id or "",
        behaviour={name: np.asarray(values, dtype=np.int8)[order] for name, values in behaviour.items()},
    )
    return track, clipped


def _read_attributes(root: Path, video_id: str, n_frames: int) -> dict[str, dict[str, int]]:
    """Per-track attributes by track id; `n_frames` (from the main file) bounds the frame-valued ones."""
    source = annotation_path(root, "annotations", video_id)
    path = annotation_path(root, "attributes", video_id)
    element = _parse(path, "ped_attributes")
    manifest = _manifest()
    integers = set(manifest["integer_attributes"])
    vocabularies = manifest["vocabularies"]
    result: dict[str, dict[str, int]] = {}
    for index, pedestrian in enumerate(element.findall("pedestrian")):
        track_id = (pedestrian.get("id") or "").strip()
        record = f"pedestrian {_label(track_id) if track_id else index}"
        if not track_id:
            raise InputError("pedestrian has no id", path, record)
        if track_id in result:
            raise InputError(f"pedestrian id {_show(track_id)} occurs twice", path, record)
        values: dict[str, int] = {}
        for name, text in pedestrian.attrib.items():
            if name in ("id", "old_id"):
                continue
            if name in integers:
                values[name] = _int(text, path, record, name)
                if name in FRAME_ATTRIBUTES:
                    if not (values[name] == -1 or 0 <= values[name] < n_frames):
                        raise InputError(
                            f"{name} is {values[name]}, not -1 or one of the {n_frames} frames {source} gives",
                            path,
                            record,
                        )
                low, high = INTEGER_RANGES.get(name, (-(2**31), 2**31))
                if not low <= values[name] <= high:
                    raise InputError(f"{name} is {values[name]}, expected {low}..{high}", path, record)
            elif name in vocabularies:
                values[name] = _encode(name, text, path, record)
        result[track_id] = values
    return result


def _unknown_context(n_frames: int) -> dict[str, np.ndarray]:
    """The per-frame context arrays of frames without traffic or vehicle annotation: zeros, known flags 0."""
    context = {name: np.zeros(n_frames, dtype=np.int8) for name in _manifest()["binary_traffic_flags"]}
    for name in ("traffic_light", "vehicle_action", "traffic_known", "vehicle_known"):
        context[name] = np.zeros(n_frames, dtype=np.int8)
    return context


def _read_context(root: Path, video_id: str, n_frames: int) -> tuple[dict[str, np.ndarray], dict[str, int]]:
    """Per-frame traffic and ego-vehicle arrays, and the road type; frames must lie in the main file's size."""
    source = annotation_path(root, "annotations", video_id)
    manifest = _manifest()
    context = _unknown_context(n_frames)
    seen_traffic = np.zeros(n_frames, dtype=bool)
    seen_vehicle = np.zeros(n_frames, dtype=bool)

    path = annotation_path(root, "traffic", video_id)
    traffic = _parse(path, "traffic_scene")
    road = traffic.findtext("road_type")
    scene = {"road_type": _encode("road_type", road, path, "road_type") if road is not None else -1}
    for element in traffic.findall("frame"):
        frame = _int(element.get("id"), path, "frame", "frame id")
        record = f"frame {frame}"
        if not 0 <= frame < n_frames:
            raise InputError(f"frame {frame} is outside the {n_frames} frames {source} gives", path, record)
        for name in manifest["binary_traffic_flags"]:
            value = _int(element.get(name, "0"), path, record, name)
            if value not in (0, 1):
                raise InputError(f"{name} is {value}, expected 0 or 1", path, record)
            context[name][frame] = value
        context["traffic_light"][frame] = _encode("traffic_light", element.get("traffic_light", "n/a"), path, record)
        seen_traffic[frame] = True

    path = annotation_path(root, "vehicle", video_id)
    vehicle = _parse(path, "vehicle_info")
    for element in vehicle.findall("frame"):
        frame = _int(element.get("id"), path, "frame", "frame id")
        record = f"frame {frame}"
        if not 0 <= frame < n_frames:
            raise InputError(f"frame {frame} is outside the {n_frames} frames {source} gives", path, record)
        context["vehicle_action"][frame] = _encode("vehicle_action", element.get("action"), path, record)
        seen_vehicle[frame] = True
    context["traffic_known"] = seen_traffic.astype(np.int8)
    context["vehicle_known"] = seen_vehicle.astype(np.int8)
    return context, scene


def read_annotation_file(path: Path) -> Video:
    """One JAAD annotation XML on its own (a clip of one's own, in the format of JAAD's `annotations/`) as a
    `Video` named after the file: its tracks, without attribute, traffic or vehicle files, so every
    frame's context is unknown (zeros, known flags 0) and the road type too."""
    path = Path(path)
    tracks, n_frames, width, height, scene, clipped = _read_tracks(path)
    return Video(video_id=path.stem, n_frames=n_frames, width=width, height=height, fps=float(_manifest()["fps"]),
                 tracks=tracks, context=_unknown_context(n_frames), scene={**scene, "road_type": -1},
                 clipped_boxes=clipped)


def _read_tracks(path: Path) -> tuple[list[Track], int, int, int, dict[str, int], int]:
    """The tracks of a main annotation file, its size, video attributes and clipped box count."""
    annotations = _parse(path, "annotations")
    n_frames, width, height, scene = _task(annotations, path)
    tracks: list[Track] = []
    clipped = 0
    seen: set[str] = set()
    for index, element in enumerate(annotations.findall("track")):
        track, track_clipped = _read_track(element, index, n_frames, width, height, path)
        clipped += track_clipped
        if track is None:
            continue
        if track.track_id in seen:
            raise InputError(f"track id {track.track_id!r} occurs twice", path, f"track {index}")
        seen.add(track.track_id)
        tracks.append(track)
    return tracks, n_frames, width, height, scene, clipped


def read_video(root: Path, video_id: str) -> Video:
    """Read every annotation file of one video into a `Video` record."""
    root = Path(root)
    path = annotation_path(root, "annotations", video_id)
    tracks, n_frames, width, height, scene, clipped = _read_tracks(path)
    attributes = _read_attributes(root, video_id, n_frames)
    unknown = sorted(set(attributes) - {track.track_id for track in tracks})
    if unknown:
        raise InputError(f"pedestrian id {_show(unknown[0])} is no track of {path}",
                         annotation_path(root, "attributes", video_id), f"pedestrian {_label(unknown[0])}")
    for track in tracks:
        if track.kind == "beh":
            track.attributes = dict(attributes.get(track.track_id, {}))
    jaad_appearance.attach_appearance(root, video_id, tracks, path)
    context, traffic_scene = _read_context(root, video_id, n_frames)
    scene.update(traffic_scene)
    return Video(
        video_id=video_id,
        n_frames=n_frames,
        width=width,
        height=height,
        fps=float(_manifest()["fps"]),
        tracks=tracks,
        context=context,
        scene=scene,
        clipped_boxes=clipped,
    )
