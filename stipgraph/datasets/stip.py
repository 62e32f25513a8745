"""STIP reader: sequence folders (annotation JSON, segment lists, instance masks) -> `Video` records and masks.

Video ids are sequence folder names. One `Video` holds the front camera's pedestrians (kind
`beh`, per-frame `cross` from `crossed`) and, when their files exist, the side cameras'
pedestrians (kind `ped`, ids `<view>:<matchIds>`). Every track's attributes carry `camera`
(front/left/right) and `x_offset` (pixels to add to x when views are merged into one graph).
Frames are 0-based 20 fps indices; `context['annotated']` marks the hand-annotated (2 fps)
frames and `context['segment']` the 1-based segment of interest each frame falls in (0: none).
"""

from __future__ import annotations

import io
import json
import math
import pickle
import re
from collections import Counter
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from stipgraph.datasets.manifest import load_manifest
from stipgraph.datasets.parsing import check_dataset_root, clip_box, json_number, label, one_line, read_text, show
from stipgraph.datasets.records import Track, Video
from stipgraph.errors import InputError

NAME = "stip"
ROOT_LAYOUT = "one folder per sequence SEQ holding SEQ/new_SEQ_idx00.mkv.json (or SEQ/SEQ_idx00.mkv.json)"
"""What a STIP root holds, for the message about a folder that is not one."""
MAX_FRAMES = 1_000_000  # about 14 hours at 20 fps; per-frame context arrays are this long
MAX_IMAGE_SIDE = 100_000
MAX_MASK_PIXELS = 40_000_000


_manifest = partial(load_manifest, NAME)
"""The STIP manifest (layout, cameras, fps, key mapping, splits)."""


# ------------------------------------------------------------------------------ paths


def check_root(root: Path) -> Path:
    """Refuse a root that is not a directory."""
    return check_dataset_root(root, "STIP")


def annotation_path(root: Path, seq: str, source: str, camera: str) -> Path:
    """Path of one annotation file; source is raw, gt or interpolated; camera e.g. idx00."""
    name = {
        "raw": f"{seq}_{camera}.mkv.json",
        "gt": f"new_{seq}_{camera}.mkv.json",
        "interpolated": f"processed_interpolations_new_{seq}_{camera}.mkv.json",
    }[source]
    return Path(root) / seq / name


def video_path(root: Path, seq: str, camera: str | None = None) -> Path:
    """Path of one camera's 20 fps video (front camera by default)."""
    camera = camera or _manifest()["front_camera"]
    return Path(root) / seq / f"{seq}_{camera}.mkv"


def _front_sources(root: Path, seq: str) -> list[str]:
    camera = _manifest()["front_camera"]
    return [s for s in _manifest()["annotation_sources"] if annotation_path(root, seq, s, camera).exists()]


def list_videos(root: Path) -> list[str]:
    """Sequence folders holding a front-camera annotation file, sorted."""
    root = check_root(root)
    return sorted(p.name for p in root.iterdir() if p.is_dir() and _front_sources(root, p.name))


def _normalise(name: str) -> str:
    return name.lower().replace("-", "").replace("_", "")


def read_splits(root: Path, split_type: str = "default") -> dict[str, str]:
    """Map sequence -> split: the paper's test sequences, the rest train; `splits.json` overrides.

    `splits.json` at the root, if present, is `{split_type: {split: [sequence, ...]}}`; for a split
    type it names, it alone decides. `all_views` leaves out the sequences the paper's all-view
    run skipped.
    """
    root = check_root(root)
    manifest = _manifest()
    if split_type not in manifest["split_types"]:
        raise InputError(f"unknown split type {show(split_type)}; expected one of {manifest['split_types']}")
    videos = list_videos(root)
    override = root / "splits.json"
    if override.exists():
        data = _load_json(override)
        if not isinstance(data, dict):
            raise InputError("expected an object {split_type: {split: [sequence, ...]}}", override)
        if split_type in data:
            return _override_splits(data[split_type], set(videos), override, split_type)
    tests = {_normalise(name) for name in manifest["test_sequences"]}
    excluded = {_normalise(name) for name in manifest["all_views_excluded"]} if split_type == "all_views" else set()
    return {
        seq: "test" if _normalise(seq) in tests else "train" for seq in videos if _normalise(seq) not in excluded
    }


def _override_splits(table: Any, videos: set[str], path: Path, split_type: str) -> dict[str, str]:
    splits = _manifest()["splits"]
    if not isinstance(table, dict):
        raise InputError("expected an object {split: [sequence, ...]}", path, split_type)
    result: dict[str, str] = {}
    for split, names in table.items():
        record = f"{split_type}/{split}"
        if split not in splits:
            raise InputError(f"split {show(split)} is not one of {splits}", path, record)
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise InputError("expected a list of sequence names", path, record)
        for name in names:
            if name not in videos:
                raise InputError(f"names sequence {show(name)}, which has no front-camera annotation", path, record)
            if name in result:
                raise InputError(f"sequence {show(name)} is already in split {result[name]!r}", path, record)
            result[name] = split
    return result


# ------------------------------------------------------------------------------ parsing helpers


class _DuplicateKey(ValueError):
    """A JSON object names one key twice (json.loads would keep the last silently)."""

    def __init__(self, key: str, keys: list[str]):
        super().__init__(key)
        self.key = key
        self.in_frames = all(re.fullmatch(r"\s*-?\d+\s*", k) for k in keys)


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """object_pairs_hook of json.loads: a dict, refusing a key that occurs twice."""
    result = dict(pairs)
    if len(result) != len(pairs):
        keys = [k for k, _ in pairs]
        raise _DuplicateKey(next(k for k, n in Counter(keys).items() if n > 1), keys)
    return result


def _duplicate_key_error(error: _DuplicateKey, path: Path) -> InputError:
    """The one-line error of a key that occurs twice: a frame key names its frame as the record."""
    if error.in_frames:
        return InputError(f"frame key {show(error.key)} occurs twice", path, f"frame {label(error.key.strip())}")
    return InputError(f"key {show(error.key)} occurs twice in one object", path)


def _load_json(path: Path) -> Any:
    if not path.exists():
        raise InputError("file is missing", path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as error:
        raise InputError(f"unreadable ({one_line(error)})", path) from None
    try:
        return json.loads(text, object_pairs_hook=_unique_keys)
    except _DuplicateKey as error:
        raise _duplicate_key_error(error, path) from None
    except json.JSONDecodeError as error:
        raise InputError(f"malformed JSON ({error.msg} at line {error.lineno} column {error.colno})", path) from None
    except RecursionError:
        raise InputError("malformed JSON (nested too deeply)", path) from None
    except ValueError as error:  # e.g. an integer literal too long to convert
        raise InputError(f"malformed JSON ({one_line(error)})", path) from None


def _integer_key(key: str, path: Path) -> int:
    if not re.fullmatch(r"\s*-?\d{1,9}\s*", str(key)):
        raise InputError(f"frame key {show(key)} is not an integer", path, f"frame {label(str(key))}")
    number = int(key)
    if not -1 <= number < MAX_FRAMES:
        raise InputError(f"frame key {number} is outside 0..{MAX_FRAMES - 1}", path, f"frame {number}")
    return number


def _frames(path: Path) -> dict[int, list]:
    """The `frames` object of one annotation file: integer key -> list of objects."""
    data = _load_json(path)
    if not isinstance(data, dict) or not isinstance(data.get("frames"), dict):
        raise InputError("no 'frames' object at the top level", path)
    frames: dict[int, list] = {}
    for key, objects in data["frames"].items():
        number = _integer_key(key, path)
        if number in frames:
            raise InputError(f"frame key {show(key)} repeats frame {number}", path, f"frame {number}")
        if not isinstance(objects, list):
            raise InputError(f"frame holds {type(objects).__name__}, not a list of objects", path, f"frame {number}")
        frames[number] = objects
    return frames


class _SafeUnpickler(pickle.Unpickler):
    """Unpickles plain containers and numpy arrays only."""

    ALLOWED = {
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "scalar"),
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("_codecs", "encode"),
        ("collections", "OrderedDict"),
    }

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in self.ALLOWED:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refusing to load {module}.{name}")


def _unpickle(data: bytes, path: Path) -> Any:
    try:
        return _SafeUnpickler(io.BytesIO(data)).load()
    except Exception as error:  # a corrupt pickle can raise nearly anything
        raise InputError(f"unreadable pickle ({one_line(error)})", path) from None


def load_npy(path: Path) -> np.ndarray:
    """Load a .npy file; object arrays go through the restricted unpickler."""
    if not path.exists():
        raise InputError("file is missing", path)
    try:
        with open(path, "rb") as handle:
            version = np.lib.format.read_magic(handle)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(handle)
            else:
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(handle)
            if not dtype.hasobject:
                return np.load(path, allow_pickle=False)
            data = handle.read()
    except Exception as error:  # numpy's header parser raises ValueError, SyntaxError, TokenError, ...
        raise InputError(f"unreadable .npy file ({one_line(error)})", path) from None
    array = _unpickle(data, path)
    if not isinstance(array, np.ndarray):
        raise InputError(f"holds {type(array).__name__}, not an array", path)
    return array


def read_mapping(root: Path, seq: str, camera: str) -> dict[int, int] | None:
    """The 12 fps -> 20 fps index map `mapping_<camera>.pkl`, or None when the file is absent."""
    path = Path(root) / seq / f"mapping_{camera}.pkl"
    if not path.exists():
        return None
    try:
        data = path.read_bytes()
    except OSError as error:
        raise InputError(f"unreadable ({one_line(error)})", path) from None
    mapping = _unpickle(data, path)
    if not isinstance(mapping, dict):
        raise InputError(f"holds {type(mapping).__name__}, not a dict of frame indices", path)
    result: dict[int, int] = {}
    for key, value in mapping.items():
        record = f"key {show(key)}"
        if isinstance(key, bool) or isinstance(value, bool) or not all(
                isinstance(v, (int, np.integer)) or (isinstance(v, str) and v.strip().isascii() and v.strip().isdigit())
                for v in (key, value)):
            raise InputError(f"entry {show(key)}: {show(value)} is not a pair of frame indices", path, record)
        index, frame = int(key), int(value)
        if not (0 <= index < MAX_FRAMES and 0 <= frame < MAX_FRAMES):
            raise InputError(f"entry {index}: {frame} is outside 0..{MAX_FRAMES - 1}", path, record)
        result[index] = frame
    return result


def raw_key_to_frame(key: int, mapping: dict[int, int] | None) -> int | None:
    """20 fps frame of a raw 1-based 2 fps key, or None when the mapping drops it (always for key 1)."""
    spec = _manifest()["key_mapping"]
    index_12fps = (key - 1) * spec["step_12fps"] + spec["offset_12fps"]
    if mapping is not None:
        return mapping.get(index_12fps)
    if index_12fps < 0:
        return None
    numerator, denominator = spec["nominal_20fps_per_12fps"]
    return int(math.floor(index_12fps * numerator / denominator + 0.5))


def _camera_frames(root: Path, seq: str, camera: str, source: str) -> tuple[dict[int, list], dict[int, Path], set[int]]:
    """Objects per 20 fps frame from one source, the file each frame came from, its hand-annotated frames."""
    path = annotation_path(root, seq, source, camera)
    if source == "raw":
        mapping = read_mapping(root, seq, camera)
        frames: dict[int, list] = {}
        for key, objects in sorted(_frames(path).items()):
            frame = raw_key_to_frame(key, mapping)
            if frame is not None and frame >= 0:
                frames[frame] = objects
        return frames, {f: path for f in frames}, set(frames)
    frames = _frames(path)
    origin = {f: path for f in frames}
    if source == "gt":
        return frames, origin, set(frames)
    gt_path = annotation_path(root, seq, "gt", camera)
    if gt_path.exists():
        gt_frames = _frames(gt_path)
        for frame, objects in gt_frames.items():
            if frame not in frames:
                frames[frame] = objects
                origin[frame] = gt_path
        return frames, origin, set(gt_frames)
    annotated = {f for f, objects in frames.items()
                 if any(isinstance(o, dict) and str(o.get("UID", "-1")) != "-1" for o in objects)}
    return frames, origin, annotated


def _image_size(frames: dict[int, list], origin: dict[int, Path]) -> tuple[int, int] | None:
    for frame in sorted(frames):
        path = origin[frame]
        for index, obj in enumerate(frames[frame]):
            if isinstance(obj, dict) and "width" in obj and "height" in obj:
                record = f"frame {frame} object {index}"
                width = json_number(obj["width"], path, record, "width")
                height = json_number(obj["height"], path, record, "height")
                if not (1 <= width <= MAX_IMAGE_SIDE and 1 <= height <= MAX_IMAGE_SIDE) or width != int(width) \
                        or height != int(height):
                    raise InputError(f"image size {show(obj['width'])}x{show(obj['height'])} is not two integers in "
                                     f"1..{MAX_IMAGE_SIDE}", path, record)
                return int(width), int(height)
    return None


def _tracks(
    frames: dict[int, list], origin: dict[int, Path], width: int, height: int, kind: str, view: str, offset: int
) -> tuple[list[Track], int]:
    per_track: dict[str, list[tuple[int, tuple[float, float, float, float], int]]] = {}
    clipped = 0
    for frame in sorted(frames):
        path = origin[frame]
        if frame < 0:
            raise InputError(f"frame {frame} is negative", path, f"frame {frame}")
        for index, obj in enumerate(frames[frame]):
            record = f"frame {frame} object {index}"
            if not isinstance(obj, dict):
                raise InputError(f"object is {type(obj).__name__}, not a JSON object", path, record)
            if "box" not in obj:
                continue
            box = obj["box"]
            if not isinstance(box, dict):
                raise InputError(f"box is {type(box).__name__}, not an object", path, record)
            match = obj.get("matchIds")
            if isinstance(match, bool) or not isinstance(match, (str, int)) or str(match) == "":
                raise InputError(f"matchIds is {show(match)}, not a track id", path, record)
            record = f"frame {frame} track {label(str(match))}"
            x1, y1, x2, y2 = (json_number(box.get(k), path, record, k) for k in ("x1", "y1", "x2", "y2"))
            if x2 < x1 or y2 < y1:
                raise InputError(f"box ({x1}, {y1}, {x2}, {y2}) has negative size", path, record)
            crossed = obj.get("crossed")
            if crossed not in (True, False, 0, 1) or isinstance(crossed, float):
                raise InputError(f"crossed is {show(crossed)}, not true or false", path, record)
            kept, was_clipped = clip_box((x1, y1, x2, y2), width, height)
            clipped += int(was_clipped)
            if kept is not None:
                per_track.setdefault(str(match), []).append((frame, kept, int(crossed)))
    tracks = []
    for match, rows in per_track.items():
        frame_list = [r[0] for r in rows]
        if len(set(frame_list)) != len(frame_list):
            duplicate = next(f for f in frame_list if frame_list.count(f) > 1)
            raise InputError(f"two boxes for frame {duplicate}", origin[duplicate], f"track {label(match)}")
        track_id = match if view == "front" else f"{view}:{match}"
        tracks.append(Track(
            track_id=track_id,
            kind=kind,
            frames=np.asarray(frame_list, dtype=np.int32),
            boxes=np.asarray([r[1] for r in rows], dtype=np.float32).reshape(-1, 4),
            occlusion=np.zeros(len(rows), dtype=np.int8),
            old_id=match,
            behaviour={"cross": np.asarray([r[2] for r in rows], dtype=np.int8)} if kind == "beh" else {},
            attributes={"camera": view, "x_offset": int(offset)},
        ))
    tracks.sort(key=lambda t: (int(t.frames[0]), t.track_id))
    return tracks, clipped


# ------------------------------------------------------------------------------ segments


def read_segments(root: Path, seq: str) -> list[tuple[int, int, str]]:
    """Segments of interest from `<seq>.txt` as (first frame, last frame inclusive, text); [] if absent."""
    path = Path(root) / seq / f"{seq}.txt"
    if not path.exists():
        return []
    fps = int(_manifest()["fps"])
    segments = []
    text = read_text(path)
    for number, line in enumerate(text.splitlines(), 1):
        head, _, tail = line.partition('"')
        if "--" not in head:
            continue
        parts = [p.strip() for p in head.split("--")]
        if len(parts) != 2:
            raise InputError(f"expected 'MM:SS -- MM:SS', got {show(head.strip())}", path, f"line {number}")
        bounds = []
        for part in parts:
            match = re.fullmatch(r"(\d{1,4}):(\d{2})", part)
            if not match or int(match.group(2)) > 59:
                raise InputError(f"time {show(part)} is not MM:SS", path, f"line {number}")
            bounds.append((60 * int(match.group(1)) + int(match.group(2))) * fps)
        if bounds[1] >= MAX_FRAMES:
            raise InputError(f"segment ends past frame {MAX_FRAMES - 1}", path, f"line {number}")
        if bounds[1] < bounds[0]:
            raise InputError(f"segment ends before it starts ({parts[0]} -- {parts[1]})", path, f"line {number}")
        segments.append((bounds[0], bounds[1], tail.rstrip().rstrip('"')))
    return segments


# ------------------------------------------------------------------------------ videos


def read_video(
    root: Path, video_id: str, source: str | None = None, camera_views: dict[str, str] | None = None
) -> Video:
    """Read one sequence: front tracks from `source` (default: first available), side tracks, context.

    `camera_views` maps camera suffixes to views (front/left/right); default: the manifest's.
    """
    root = check_root(root)
    manifest = _manifest()
    camera_views = dict(manifest["cameras"] if camera_views is None else camera_views)
    fronts = [camera for camera, view in camera_views.items() if view == "front"]
    if len(fronts) != 1:
        raise InputError(f"camera_views must name exactly one front camera, got {camera_views}")
    front = fronts[0]
    available = [s for s in manifest["annotation_sources"] if annotation_path(root, video_id, s, front).exists()]
    if source is None:
        if not available:
            raise InputError("no front-camera annotation file", root / video_id)
        source = available[0]
    elif source not in manifest["annotation_sources"]:
        raise InputError(f"unknown annotation source {show(source)}; expected one of {manifest['annotation_sources']}")
    frames, origin, annotated = _camera_frames(root, video_id, front, source)
    path = annotation_path(root, video_id, source, front)

    size = _image_size(frames, origin)
    width, height = size if size else tuple(manifest["image_size"]["default"])
    tracks, clipped = _tracks(frames, origin, width, height, "beh", "front", 0)
    last = max([max(frames, default=-1)] + [max(annotated, default=-1)])

    for camera, view in sorted(camera_views.items()):
        if view == "front":
            continue
        if view not in manifest["view_offsets"]:
            raise InputError(f"camera {camera} maps to unknown view {show(view)}; expected one of "
                             f"{sorted(manifest['view_offsets'])}")
        side_source = next((s for s in ("gt", "raw") if annotation_path(root, video_id, s, camera).exists()), None)
        if side_source is None:
            continue
        side_frames, side_origin, _ = _camera_frames(root, video_id, camera, side_source)
        offset = manifest["view_offsets"][view] * width
        side_tracks, side_clipped = _tracks(side_frames, side_origin, width, height, "ped", view, offset)
        tracks.extend(side_tracks)
        clipped += side_clipped
        last = max(last, max(side_frames, default=-1))

    segments = read_segments(root, video_id)
    last = max([last] + [end for _, end, _ in segments])
    n_frames = last + 1
    if n_frames <= 0:
        raise InputError("no annotated frame", path)
    context = {"annotated": np.zeros(n_frames, np.int8), "segment": np.zeros(n_frames, np.int16)}
    context["annotated"][sorted(f for f in annotated if f >= 0)] = 1
    for number, (start, end, _) in enumerate(segments, 1):
        context["segment"][start: end + 1] = number
    return Video(
        video_id=video_id,
        n_frames=n_frames,
        width=int(width),
        height=int(height),
        fps=float(manifest["fps"]),
        tracks=tracks,
        context=context,
        scene={"segments": len(segments)},
        clipped_boxes=clipped,
    )
