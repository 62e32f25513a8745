"""JAAD `annotations_appearance/<video>_appearance.xml` -> the 24 per-box orientation and appearance flags
of a video's tracks, joined to the main file's tracks by (label, old_id): the file's ids of bystanders
disagree with the main file's, their old ids do not (DATASETS.md 1.5).

The files are 84 MB for 206 videos, so a file written the way JAAD writes them (every box one
`<box .../>` element with the 24 flags and `frame` in name order, values 0 or 1) is read by one
regular expression per track whose matches must cover the track's text exactly; anything else
(other attribute order, whitespace, entities, a bad value) is read by ElementTree, which names
what is wrong. Both give the same records for the same content.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stipgraph.cache.schema import APPEARANCE_DTYPE, APPEARANCE_FIELDS, APPEARANCE_GROUPS, ORIENTATION_FIELDS
from stipgraph.datasets.manifest import load_manifest
from stipgraph.datasets.parsing import label as _label
from stipgraph.datasets.parsing import show as _show
from stipgraph.datasets.records import Track
from stipgraph.errors import InputError

FOLDER = "annotations_appearance"
ROOT_TAG = "pedestrian_appearance"
FLAGS = ORIENTATION_FIELDS + APPEARANCE_FIELDS
"""The 24 flags of a box, in the order of `Track.appearance` and of the cache's two groups."""

_FILE_ORDER = tuple(sorted((*FLAGS, "frame")))
"""Attribute order of a box in JAAD's files (alphabetical): the fast path matches exactly this."""
_BOX = re.compile(
    ("<box " + " ".join('frame="([0-9]{1,9})"' if name == "frame" else f'{name}="[01]"' for name in _FILE_ORDER)
     + " />").encode("ascii")
)
_BOX_FIXED = len(_BOX.pattern.replace(b"([0-9]{1,9})", b"").replace(b"[01]", b"0"))
"""Length of a fast-path box element without its frame digits."""
_HEAD = re.compile(rb"\s*(?:<\?xml[^>]*\?>\s*)?<pedestrian_appearance>")
_EMPTY = re.compile(rb"\s*(?:<\?xml[^>]*\?>\s*)?(?:<pedestrian_appearance\s*/>\s*)?\Z")
_TRACK = re.compile(rb'<track id="([^"<&]*)" label="([^"<&]*)" old_id="([^"<&]*)">')
_TAIL = re.compile(rb"</pedestrian_appearance>\s*\Z")
_TRACK_END = b"</track>"


def _offsets() -> tuple[np.ndarray, np.ndarray]:
    """Per flag (in `FLAGS` order): the byte offset of its value in a fast-path box whose frame has
    no digits, and 1 where it comes after the frame (the frame's digits shift it), else 0."""
    offsets, after = [], []
    text = _BOX.pattern.replace(b"([0-9]{1,9})", b"").replace(b"[01]", b"0").decode("ascii")
    frame_at = text.index('frame=""')
    for name in FLAGS:
        offsets.append(text.index(f' {name}="') + len(name) + 3)
        after.append(offsets[-1] > frame_at)
    return np.asarray(offsets, dtype=np.int64), np.asarray(after, dtype=np.int64)


_FLAG_OFFSETS, _FLAG_AFTER_FRAME = _offsets()


@dataclass
class AppearanceTrack:
    """One `<track>` of an appearance file: its keys and its boxes' flags, sorted by frame."""

    track_id: str
    label: str
    old_id: str
    frames: np.ndarray  # (n,) int64, increasing
    flags: np.ndarray  # (n, 24) int8 0/1, columns `FLAGS`


def appearance_path(root: Path, video_id: str) -> Path:
    """Path of one video's appearance file."""
    return Path(root) / FOLDER / f"{video_id}_appearance.xml"


def has_appearance(root: Path) -> bool:
    """Whether a JAAD root has the appearance folder at all (older copies of JAAD do not)."""
    return (Path(root) / FOLDER).is_dir()


def appearance_groups(root: Path) -> tuple[str, ...]:
    """The cache's appearance groups of a JAAD root: both where it has the folder, none where not."""
    return tuple(APPEARANCE_GROUPS) if has_appearance(root) else ()


def missing_appearance(root: Path, video_ids: Sequence[str]) -> list[str]:
    """The videos of `video_ids` whose appearance file is missing from a root that has the folder."""
    if not has_appearance(root):
        return []
    return [video_id for video_id in video_ids if not appearance_path(root, video_id).exists()]


def _fast_tracks(data: bytes) -> list[tuple[str, str, str, np.ndarray, np.ndarray]] | None:
    """The tracks of a file written exactly as JAAD writes them, or None where it is not (then
    ElementTree reads it); None is never a verdict on the content."""
    head = _HEAD.match(data)
    if head is None:
        return None
    tracks = []
    position = head.end()
    buffer = np.frombuffer(data, dtype=np.uint8)
    while True:
        track = _TRACK.match(data, position)
        if track is None:
            break
        begin, end = track.end(), data.find(_TRACK_END, track.end())
        if end < 0:
            return None
        frames = _BOX.findall(data, begin, end)
        lengths = np.fromiter(map(len, frames), dtype=np.int64, count=len(frames))
        if len(frames) * _BOX_FIXED + int(lengths.sum()) != end - begin:
            return None  # something between or inside the boxes the expression does not cover
        starts = begin + np.arange(len(frames), dtype=np.int64) * _BOX_FIXED + np.cumsum(lengths) - lengths
        where = starts[:, None] + _FLAG_OFFSETS[None, :] + lengths[:, None] * _FLAG_AFTER_FRAME[None, :]
        flags = (buffer[where] - ord("0")).astype(APPEARANCE_DTYPE)
        numbers = np.fromiter(map(int, frames), dtype=np.int64, count=len(frames))
        keys = tuple(part.decode("utf-8", errors="strict") for part in track.groups())
        tracks.append((*keys, numbers, flags.reshape(-1, len(FLAGS))))
        position = end + len(_TRACK_END)
    if _TAIL.match(data, position) is None:
        return None
    return tracks


def _frame(value: str | None, path: Path, record: str) -> int:
    text = (value or "").strip()
    if not (text.isascii() and text.isdigit()) or len(text) > 9:
        raise InputError(f"frame is {_show(value)}, not a frame number", path, record)
    return int(text)


def _tree_tracks(path: Path) -> list[tuple[str, str, str, np.ndarray, np.ndarray]]:
    """The tracks of any well-formed appearance file; what is wrong is one InputError naming the record."""
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as error:
        raise InputError(f"malformed XML ({error})", path) from None
    except (OSError, LookupError, ValueError) as error:
        raise InputError(f"unreadable ({error})", path) from None
    if root.tag != ROOT_TAG:
        raise InputError(f"root element is <{_show(root.tag)}>, expected <{ROOT_TAG}>", path)
    tracks = []
    for index, element in enumerate(root.findall("track")):
        keys = tuple(element.get(name, "") for name in ("id", "label", "old_id"))
        frames, rows = [], []
        for box_index, box in enumerate(element.findall("box")):
            shown = _label(keys[0]) if keys[0] else index
            frame = _frame(box.get("frame"), path, f"track {shown} box {box_index}")
            record = f"track {shown} frame {frame}"
            row = []
            for name in FLAGS:
                value = box.get(name)
                if value is None:
                    raise InputError(f"box has no {name} flag", path, record)
                if value.strip() not in ("0", "1"):
                    raise InputError(f"{name} is {_show(value)}, expected 0 or 1", path, record)
                row.append(int(value))
            frames.append(frame)
            rows.append(row)
        flags = np.asarray(rows, dtype=APPEARANCE_DTYPE).reshape(-1, len(FLAGS))
        tracks.append((*keys, np.asarray(frames, dtype=np.int64), flags))
    return tracks


def read_appearance(path: Path) -> list[AppearanceTrack] | None:
    """The tracks of one appearance file, each sorted by frame; None when the file is missing.

    An empty file (no bytes, or a root element without tracks) has no tracks. A malformed file, a box
    without one of the 24 flags or with a flag other than 0/1, a track without label or old_id, a
    label the main files do not use, two boxes of one frame in a track and a (label, old_id) given
    twice are each one InputError naming the file and the record.
    """
    path = Path(path)
    if not path.exists():
        return None
    if not path.is_file():
        raise InputError("appearance path is not a regular file", path)
    try:
        data = path.read_bytes()
    except OSError as error:
        raise InputError(f"unreadable ({error.strerror or error})", path) from None
    if _EMPTY.match(data):
        return []
    try:
        raw = _fast_tracks(data)
    except UnicodeDecodeError:
        raw = None
    if raw is None:
        raw = _tree_tracks(path)
    labels = load_manifest("jaad")["track_labels"]
    tracks: list[AppearanceTrack] = []
    seen: set[tuple[str, str]] = set()
    for track_id, label, old_id, frames, flags in raw:
        record = f"track {_label(track_id) if track_id else len(tracks)}"
        if label not in labels:
            raise InputError(f"track label {_show(label)} is not one of {sorted(labels)}", path, record)
        if not old_id.strip():
            raise InputError("track has no old_id, so it cannot be joined to the main file's track", path, record)
        if (label, old_id) in seen:
            raise InputError(f"label {label} old_id {_show(old_id)} occurs in two tracks", path, record)
        seen.add((label, old_id))
        order = np.argsort(frames, kind="stable")
        frames, flags = frames[order], flags[order]
        if len(frames) > 1 and np.any(np.diff(frames) == 0):
            duplicate = int(frames[1:][np.diff(frames) == 0][0])
            raise InputError(f"two boxes for frame {duplicate}", path, record)
        tracks.append(AppearanceTrack(track_id, label, old_id, frames, flags))
    return tracks


def _main_file_keys(source: Path) -> set[tuple[str, str]]:
    """(kind, old_id) of every track of a main annotation file, those the reader leaves out included."""
    labels = load_manifest("jaad")["track_labels"]
    keys = set()
    for element in ET.parse(source).getroot().iter("track"):
        for attribute in element.iter("attribute"):
            if attribute.get("name") == "old_id":
                keys.add((labels.get(element.get("label"), ""), (attribute.text or "").strip()))
                break
    return keys


def join_appearance(tracks: Sequence[Track], appearance: Sequence[AppearanceTrack], path: Path,
                    source: Path) -> None:
    """Set `Track.appearance` of the main file's `tracks` from the appearance file's tracks.

    A track is joined by (kind of its label, old_id); each of its frames takes the flags of the
    appearance box of that frame, or -1 (unknown) where there is none. Boxes of frames the track
    lacks (outside the image, say) are left out. Tracks without an appearance track (JAAD's group
    boxes) keep an empty dict: unknown. An appearance track that matches no track of `source`,
    or two, is an InputError naming it, unless the reader left that track of `source` out
    (none of its boxes lies in the image).
    """
    labels = load_manifest("jaad")["track_labels"]
    by_key: dict[tuple[str, str], list[Track]] = {}
    dropped: set[tuple[str, str]] | None = None
    for track in tracks:
        by_key.setdefault((track.kind, track.old_id), []).append(track)
    for entry in appearance:
        key = (labels[entry.label], entry.old_id)
        matches = by_key.get(key, [])
        record = f"track {_label(entry.track_id)}"
        if len(matches) != 1:
            if not matches:
                dropped = _main_file_keys(source) if dropped is None else dropped
                if key in dropped:
                    continue
            found = "no track" if not matches else f"{len(matches)} tracks"
            raise InputError(f"label {entry.label} old_id {_show(entry.old_id)} matches {found} of {source}",
                             path, record)
        track = matches[0]
        frames = np.asarray(track.frames, dtype=np.int64)
        position = np.minimum(np.searchsorted(entry.frames, frames), max(len(entry.frames) - 1, 0))
        known = entry.frames[position] == frames if len(entry.frames) else np.zeros(len(frames), dtype=bool)
        values = np.full((len(FLAGS), len(frames)), -1, dtype=APPEARANCE_DTYPE)  # one row per flag
        values[:, known] = entry.flags[position[known]].T
        track.appearance = dict(zip(FLAGS, values))


def attach_appearance(root: Path, video_id: str, tracks: Sequence[Track], source: Path) -> None:
    """Join a video's appearance file, when the root has the folder and the file, to its tracks
    (read from `source`); without either, every track keeps an empty `appearance`: unknown."""
    if not has_appearance(root):
        return
    path = appearance_path(root, video_id)
    appearance = read_appearance(path)
    if appearance:
        join_appearance(tracks, appearance, path, source)
