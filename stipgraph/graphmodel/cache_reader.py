"""A feature cache `X.h5` + `X.parquet` -> checked per-track arrays and protocol targets for stage two."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping

import h5py
import numpy as np
import pyarrow.parquet as pq

from stipgraph.errors import InputError
from stipgraph.extract.cache_writer import (
    ARRAY_DIGESTS,
    ATTRIBUTES_DIGEST,
    INDEX_SCHEMA,
    SCHEMA,
    SCHEMA_VERSION,
    TRACK_ARRAYS,
    VIDEO_DIGEST,
    array_digest,
    attributes_digest,
    config_hash,
    index_path,
    is_true,
    video_digest,
)
from stipgraph.graphmodel.windows import TrackTargets

JSON_ATTRIBUTES = (
    "preprocessing",
    "spatial_fields",
    "pedestrian_fields",
    "context_fields",
    "object_fields",
    "object_classes",
    "config_json",
    "videos",
    "shard",
)
"""Root attributes stored as JSON text; `FeatureCache.attrs` holds them decoded."""
VERIFY_MODES = ("lazy", "full")
"""`lazy`: open checks the attributes, the index and every video's checksum (metadata only) and
each array is checked when it is read; `full`: open also reads and checks every array."""
HDF5_ERRORS = (OSError, RuntimeError, KeyError, ValueError, TypeError, AttributeError)
"""What h5py raises on a damaged file (a failed filter, a bad object header, a link to nothing:
`Group.items()` then gives None)."""


@dataclass
class TrackArrays:
    """Every array of one track; objects of box l are rows `object_offsets[l]:object_offsets[l+1]`."""

    frames: np.ndarray  # (L,) int32 video frames
    boxes: np.ndarray  # (L, 4) float32 pixels
    pedestrian: np.ndarray  # (L, Dp) float32
    object_offsets: np.ndarray  # (L+1,) int64
    object_features: np.ndarray  # (M, Do) float32
    object_spatial: np.ndarray  # (M, 8) float32
    object_class: np.ndarray  # (M,) int16
    labels: dict[str, np.ndarray]  # name -> (L,) int8 targets; empty for non-behaviour tracks


def _decode(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.generic):
        return value.item()
    return value


def _reason(error: BaseException) -> str:
    return (str(error) or type(error).__name__).splitlines()[0]


def video_record(video: str, track: str | None = None) -> str:
    """The record name of a video (or one of its tracks) in error messages."""
    return f"videos/{video}" if track is None else f"videos/{video}/tracks/{track}"


def read_digests(node: h5py.Group, path: Path, record: str) -> dict[str, str]:
    """The `array_sha256` attribute of a video or track group: array name -> digest."""
    try:
        digests = json.loads(node.attrs[ARRAY_DIGESTS])
    except (*HDF5_ERRORS, json.JSONDecodeError) as error:
        raise InputError(f"array checksums missing or unreadable ({_reason(error)})", path, record) from None
    if not isinstance(digests, dict):
        raise InputError("array checksums are not a JSON object", path, record)
    return digests


def read_checked(node: h5py.Group, name: str, digests: Mapping[str, str], path: Path, record: str) -> np.ndarray:
    """Read one array whole and check it against its digest; damage is an InputError naming it."""
    try:
        values = node[name][()]
    except HDF5_ERRORS as error:
        raise InputError(f"array {name!r} is missing or unreadable ({_reason(error)}); re-extract the cache",
                         path, record) from None
    if not isinstance(values, np.ndarray) or digests.get(name) != array_digest(values):
        raise InputError(f"checksum mismatch in array {name!r}: the cache is damaged; re-extract it", path, record)
    return values


def root_problems(handle: h5py.File, path: Path) -> tuple[dict[str, Any] | None, list[InputError]]:
    """Decoded root attributes and what is wrong with them; None when the rest cannot be read."""
    try:
        attrs = {name: _decode(value) for name, value in handle.attrs.items()}
    except HDF5_ERRORS as error:
        return None, [InputError(f"unreadable root attributes ({_reason(error)})", path)]
    if attrs.get("schema") != SCHEMA:
        message = f"not a stipgraph feature cache (schema {attrs.get('schema')!r}, expected {SCHEMA!r})"
        return None, [InputError(message, path)]
    if attrs.get("schema_version") != SCHEMA_VERSION:
        message = (f"cache schema version {attrs.get('schema_version')!r}, this stipgraph reads {SCHEMA_VERSION}; "
                   "re-extract it with `stipgraph features`")
        return None, [InputError(message, path)]
    if attrs.get("complete") is not True:
        return None, [InputError("incomplete cache (its extraction did not finish); rerun `stipgraph features`", path)]
    for name in JSON_ATTRIBUTES:
        try:
            attrs[name] = json.loads(attrs[name])
        except (KeyError, TypeError, ValueError):
            return None, [InputError(f"root attribute {name!r} is missing or not JSON", path)]
    problems = []
    try:
        if attrs.get(ATTRIBUTES_DIGEST) != attributes_digest(handle.attrs):
            problems.append(InputError("root attributes differ from what was written (checksum mismatch)", path))
        if attrs.get("config_hash") != config_hash(handle.attrs["config_json"]):
            problems.append(InputError("config_hash is not the hash of config_json", path))
    except HDF5_ERRORS as error:  # a damaged name or value: bytes that are not UTF-8
        return None, [InputError(f"unreadable root attributes ({_reason(error)})", path)]
    videos = attrs["videos"]
    if not (isinstance(videos, list) and all(isinstance(video, str) for video in videos)) or (
        attrs.get("n_videos") != len(videos) or videos != sorted(set(videos))
    ):
        problems.append(InputError("root attributes videos / n_videos are not a sorted list and its length", path))
    shard = attrs["shard"]
    if shard is not None and not (
        isinstance(shard, dict) and {"index", "count", "n_videos_total", "videos_sha256"} <= set(shard)
        and all(isinstance(shard[key], int) for key in ("index", "count")) and 1 <= shard["index"] <= shard["count"]
    ):
        problems.append(InputError(f"root attribute shard {shard!r} is not a shard description", path))
    return attrs, problems


def index_problems(
    attrs: Mapping[str, Any], index_file: Path, path: Path
) -> tuple[list[dict] | None, list[InputError]]:
    """The index rows (None if unreadable) and what is wrong with the Parquet file itself."""
    if not index_file.exists():
        return None, [InputError("the cache's Parquet index is missing beside it", index_file)]
    digest = hashlib.sha256(index_file.read_bytes()).hexdigest()
    if digest != attrs.get("index_sha256"):
        return None, [InputError(f"this index does not belong to {path.name} (checksum differs)", index_file)]
    try:
        table = pq.read_table(index_file)
    except Exception as error:  # pyarrow raises several error types for a damaged file
        return None, [InputError(f"unreadable Parquet index ({_reason(error)})", index_file)]
    if not table.schema.remove_metadata().equals(INDEX_SCHEMA):
        return None, [InputError("index columns differ from the documented ones", index_file)]
    return table.to_pylist(), []


def video_problems(handle: h5py.File, video: str, path: Path) -> tuple[dict[str, int], list[InputError]]:
    """Track lengths of one video and what is wrong with its metadata: `complete` and `sha256`."""
    record = video_record(video)
    try:
        group = handle["videos"][video]
        if not is_true(group.attrs.get("complete")):
            return {}, [InputError("video group is incomplete", path, record)]
        lengths = {track: node["frames"].shape[0] for track, node in group["tracks"].items()}
        if group.attrs.get(VIDEO_DIGEST) != video_digest(group, video):
            return lengths, [InputError("checksum mismatch: the video's attributes or array checksums differ from "
                                        "what was written; the cache is damaged, re-extract it", path, record)]
    except HDF5_ERRORS as error:
        return {}, [InputError(f"unreadable video group ({_reason(error)}); re-extract the cache", path, record)]
    return lengths, []


def _expect(problems: list[InputError], condition: bool, message: str, path: Path, record: str) -> None:
    if not condition:
        problems.append(InputError(message, path, record))


def video_array_problems(
    handle: h5py.File, video: str, attrs: Mapping[str, Any], rows: Mapping[tuple[str, str], dict] | None, path: Path
) -> tuple[int, list[InputError]]:
    """Read every array of one video against its digest and the layout, and against its index
    rows unless `rows` is None (an unreadable index); returns (tracks checked, problems)."""
    problems: list[InputError] = []
    dims = {name: len(attrs[f"{name}_fields"]) for name in ("pedestrian", "context", "object", "spatial")}
    record = video_record(video)
    try:
        group = handle["videos"][video]
        context = read_checked(group, "context", read_digests(group, path, record), path, record)
        shape = (int(group.attrs["n_frames"]), dims["context"])
        _expect(problems, context.shape == shape and context.dtype == np.float32,
                f"context is {context.dtype} {context.shape}, expected float32 {shape}", path, record)
        tracks = list(group["tracks"].items())
    except InputError as error:
        return 0, [error]
    except HDF5_ERRORS as error:
        return 0, [InputError(f"unreadable video group ({_reason(error)})", path, record)]
    for track, node in tracks:
        record = video_record(video, track)
        try:
            digests = read_digests(node, path, record)
            labels = sorted(f"labels/{name}" for name in node["labels"])
            stored = sorted([*(name for name in node if name != "labels"), *labels])
            _expect(problems, stored == sorted(digests) and set(TRACK_ARRAYS) <= set(stored),
                    f"arrays {stored} do not match their checksums {sorted(digests)}", path, record)
            arrays = {name: read_checked(node, name, digests, path, record) for name in (*TRACK_ARRAYS, *labels)}
        except InputError as error:
            problems.append(error)
            continue
        except HDF5_ERRORS as error:
            problems.append(InputError(f"unreadable track ({_reason(error)})", path, record))
            continue
        length, count = len(arrays["frames"]), len(arrays["object_class"])
        shapes = {
            "frames": (length,), "boxes": (length, 4), "pedestrian": (length, dims["pedestrian"]),
            "object_offsets": (length + 1,), "object_features": (count, dims["object"]),
            "object_spatial": (count, dims["spatial"]), "object_class": (count,),
            **{name: (length,) for name in labels},
        }  # fmt: skip
        for name, shape in shapes.items():
            dtype = TRACK_ARRAYS.get(name, np.int8)
            _expect(problems, arrays[name].shape == shape and arrays[name].dtype == dtype,
                    f"{name} is {arrays[name].dtype} {arrays[name].shape}, expected {np.dtype(dtype)} {shape}",
                    path, record)
        frames, offsets = arrays["frames"], arrays["object_offsets"]
        _expect(problems, bool(np.all(np.diff(frames) > 0)), "frames are not increasing", path, record)
        _expect(problems, len(offsets) == length + 1 and offsets[0] == 0 and offsets[-1] == count
                and bool(np.all(np.diff(offsets) >= 0)), f"object_offsets do not split the {count} object rows",
                path, record)
        if rows is None:
            continue
        row = rows.get((video, track))
        if row is None:
            problems.append(InputError("track has no index row", path, record))
            continue
        extent = (int(frames[0]), int(frames[-1])) if length else (-1, -1)
        _expect(problems, (row["first_frame"], row["last_frame"], row["n_frames"]) == (*extent, length),
                f"index row says frames {row['first_frame']}..{row['last_frame']} ({row['n_frames']}), the arrays "
                f"{extent[0]}..{extent[1]} ({length})", path, record)
        _expect(problems, -1 <= row["crossing_point_index"] < length,
                f"index crossing_point_index {row['crossing_point_index']} is outside the track", path, record)
    return len(tracks), problems


def track_set_problems(
    lengths: Mapping[tuple[str, str], int], index: list[dict], index_file: Path, n_tracks: Any
) -> list[InputError]:
    """The index rows and the HDF5 tracks must name the same tracks with the same lengths, and
    there must be `n_tracks` (the root attribute) of them."""
    indexed = {(row["video"], row["track"]): row["n_frames"] for row in index}
    if len(indexed) == len(index) and indexed == dict(lengths):
        if n_tracks != len(index):
            return [InputError(f"index has {len(index)} rows, the cache says n_tracks {n_tracks}", index_file)]
        return []
    missing = sorted(set(lengths) - set(indexed))[:3]
    extra = sorted(set(indexed) - set(lengths))[:3]
    duplicated = len(index) - len(indexed)
    return [InputError(
        f"index rows do not match the cache's tracks (not indexed: {missing}, not in the cache: {extra}, "
        f"duplicated rows: {duplicated}, or lengths differ)", index_file,
    )]  # fmt: skip


class FeatureCache:
    """An open, verified cache; use `open_cache(path)` as a context manager.

    Opening checks the root attributes (and their checksum), the Parquet index (its SHA-256,
    columns and row count), that the index names exactly the HDF5 tracks, and every video's
    `complete` flag and `sha256`; every array read later is checked against its digest.
    """

    def __init__(self, path: str | Path, verify: str = "lazy"):
        if verify not in VERIFY_MODES:
            raise InputError(f"verify must be one of {list(VERIFY_MODES)}, not {verify!r}")
        self.path = Path(path)
        self.index_file = index_path(self.path)
        if not self.path.exists():
            raise InputError("feature cache does not exist (run `stipgraph features` first)", self.path)
        if not h5py.is_hdf5(self.path):
            raise InputError("not an HDF5 file", self.path)
        if not self.index_file.exists():
            raise InputError("the cache's Parquet index is missing beside it", self.index_file)
        try:
            self._h5 = h5py.File(self.path, "r")
        except OSError as error:
            raise InputError(f"unreadable HDF5 file ({_reason(error)})", self.path) from None
        try:
            self.attrs, self.index = self._check(verify)
        except HDF5_ERRORS as error:
            self._h5.close()
            raise InputError(f"damaged cache ({_reason(error)}); re-extract it", self.path) from None
        except BaseException:
            self._h5.close()
            raise
        self._rows = {(row["video"], row["track"]): row for row in self.index}

    def _check(self, verify: str) -> tuple[dict[str, Any], list[dict[str, Any]]]:
        attrs, problems = root_problems(self._h5, self.path)
        if problems:
            raise problems[0]
        index, problems = index_problems(attrs, self.index_file, self.path)
        if problems:
            raise problems[0]
        groups = self._h5.get("videos")
        if not isinstance(groups, h5py.Group):
            raise InputError("no /videos group", self.path)
        present = sorted(groups)
        if present != attrs["videos"]:
            missing = sorted(set(attrs["videos"]) - set(present))[:3]
            extra = sorted(set(present) - set(attrs["videos"]))[:3]
            raise InputError(f"video groups differ from the videos attribute (missing: {missing}, extra: {extra})",
                             self.path)
        lengths = {}
        for video in present:
            video_lengths, problems = video_problems(self._h5, video, self.path)
            if problems:
                raise problems[0]
            lengths.update({(video, track): length for track, length in video_lengths.items()})
        problems = track_set_problems(lengths, index, self.index_file, attrs.get("n_tracks"))
        if problems:
            raise problems[0]
        if verify == "full":
            rows = {(row["video"], row["track"]): row for row in index}
            for video in present:
                problems = video_array_problems(self._h5, video, attrs, rows, self.path)[1]
                if problems:
                    raise problems[0]
        return attrs, index

    @property
    def pedestrian_dim(self) -> int:
        return len(self.attrs["pedestrian_fields"])

    @property
    def context_dim(self) -> int:
        return len(self.attrs["context_fields"])

    @property
    def object_dim(self) -> int:
        return len(self.attrs["object_fields"])

    @property
    def fps(self) -> float:
        return float(self.attrs["fps"])

    def rows(self, split: str | None = None, kinds: Iterable[str] | None = None) -> list[dict[str, Any]]:
        """Index rows of one split (None: all) and of the given track kinds (None: all)."""
        kinds = None if kinds is None else set(kinds)
        return [
            row
            for row in self.index
            if (split is None or row["split"] == split) and (kinds is None or row["kind"] in kinds)
        ]

    def track_targets(self, split: str | None = None, kinds: Iterable[str] | None = None) -> list[TrackTargets]:
        """Protocol targets of the selected tracks, in index order."""
        targets = []
        for row in self.rows(split, kinds):
            cross = None
            if row["kind"] == "beh":
                group = self._track_group(row["video"], row["track"])
                digests = read_digests(group, self.path, video_record(row["video"], row["track"]))
                if "labels/cross" in digests:
                    cross = read_checked(group, "labels/cross", digests, self.path,
                                         video_record(row["video"], row["track"]))
            targets.append(
                TrackTargets(
                    video=row["video"],
                    track=row["track"],
                    kind=row["kind"],
                    n_frames=row["n_frames"],
                    cross=cross,
                    crossing=row["crossing"],
                    crossing_point_index=row["crossing_point_index"],
                )
            )
        return targets

    def _group(self, record: str) -> h5py.Group:
        try:
            return self._h5[record]
        except HDF5_ERRORS as error:
            raise InputError(f"unreadable group ({_reason(error)}); re-extract the cache", self.path, record) from None

    def _track_group(self, video: str, track: str) -> h5py.Group:
        if (video, track) not in self._rows:
            raise InputError(f"no track {track!r} in video {video!r}", self.path)
        return self._group(video_record(video, track))

    def _video_group(self, video: str) -> h5py.Group:
        if video not in self.attrs["videos"]:
            raise InputError(f"no video {video!r}", self.path)
        return self._group(video_record(video))

    def load_track(self, video: str, track: str) -> TrackArrays:
        """All arrays of one track, read whole and checked against their digests."""
        group = self._track_group(video, track)
        record = video_record(video, track)
        digests = read_digests(group, self.path, record)
        arrays = {name: read_checked(group, name, digests, self.path, record) for name in TRACK_ARRAYS}
        labels = {
            name.removeprefix("labels/"): read_checked(group, name, digests, self.path, record)
            for name in sorted(digests)
            if name.startswith("labels/")
        }
        return TrackArrays(labels=labels, **arrays)

    def track_nbytes(self, video: str, track: str) -> int:
        """Bytes of one track's arrays as stored (from HDF5 metadata; nothing is read or checked)."""
        group = self._track_group(video, track)
        names = list(TRACK_ARRAYS) + [name for name in read_digests(group, self.path, video_record(video, track))
                                      if name.startswith("labels/")]
        try:
            return int(sum(group[name].size * group[name].dtype.itemsize for name in names if name in group))
        except HDF5_ERRORS as error:
            raise InputError(f"unreadable array metadata ({_reason(error)}); re-extract the cache", self.path,
                             video_record(video, track)) from None

    def load_context(self, video: str) -> np.ndarray:
        """Context node features of every frame of one video, (n_frames, Dc) float32, checked."""
        group = self._video_group(video)
        record = video_record(video)
        return read_checked(group, "context", read_digests(group, self.path, record), self.path, record)

    def video_size(self, video: str) -> tuple[int, int]:
        """(width, height) in pixels."""
        group = self._video_group(video)
        try:
            return int(group.attrs["width"]), int(group.attrs["height"])
        except HDF5_ERRORS as error:
            raise InputError(f"unreadable video size ({_reason(error)})", self.path, video_record(video)) from None

    def videos(self) -> list[str]:
        """Video ids in the cache, sorted."""
        return list(self.attrs["videos"])

    def close(self) -> None:
        self._h5.close()

    def __enter__(self) -> FeatureCache:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def open_cache(path: str | Path, verify: str = "lazy") -> FeatureCache:
    """Open and verify a feature cache; refuses (InputError naming the file, and the video where
    one is at fault) anything else. `verify`: see `VERIFY_MODES`."""
    return FeatureCache(path, verify=verify)
