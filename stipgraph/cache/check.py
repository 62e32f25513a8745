"""A feature cache `X.h5` + `X.parquet` -> what is wrong with it: the checks `open_cache` runs on opening,
and `check_cache`, which runs them all and reads every array into a `CheckReport`."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import h5py
import numpy as np
import pyarrow.parquet as pq

from stipgraph.cache import schema
from stipgraph.errors import InputError, reason
from stipgraph.io import sha256_file


def _decode(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.generic):
        return value.item()
    return value


def read_digests(node: h5py.Group, path: Path, record: str) -> dict[str, str]:
    """The `array_sha256` attribute of a video or track group: array name -> digest."""
    try:
        digests = json.loads(node.attrs[schema.ARRAY_DIGESTS])
    except (*schema.HDF5_ERRORS, json.JSONDecodeError) as error:
        raise InputError(f"array checksums missing or unreadable ({reason(error)})", path, record) from None
    if not isinstance(digests, dict):
        raise InputError("array checksums are not a JSON object", path, record)
    return digests


def read_checked(node: h5py.Group, name: str, digests: Mapping[str, str], path: Path, record: str) -> np.ndarray:
    """Read one array whole and check it against its digest; damage is an InputError naming it."""
    try:
        values = node[name][()]
    except schema.HDF5_ERRORS as error:
        raise InputError(f"array {name!r} is missing or unreadable ({reason(error)}); re-extract the cache",
                         path, record) from None
    if not isinstance(values, np.ndarray) or digests.get(name) != schema.array_digest(values):
        raise InputError(f"checksum mismatch in array {name!r}: the cache is damaged; re-extract it", path, record)
    return values


def root_problems(handle: h5py.File, path: Path) -> tuple[dict[str, Any] | None, list[InputError]]:
    """Decoded root attributes and what is wrong with them; None when the rest cannot be read."""
    try:
        attrs = {name: _decode(value) for name, value in handle.attrs.items()}
    except schema.HDF5_ERRORS as error:
        return None, [InputError(f"unreadable root attributes ({reason(error)})", path)]
    if attrs.get("schema") != schema.SCHEMA:
        message = f"not a stipgraph feature cache (schema {attrs.get('schema')!r}, expected {schema.SCHEMA!r})"
        return None, [InputError(message, path)]
    if attrs.get("schema_version") != schema.SCHEMA_VERSION:
        message = (f"cache schema version {attrs.get('schema_version')!r}, this stipgraph reads {schema.SCHEMA_VERSION}; "
                   "re-extract it with `stipgraph features`")
        return None, [InputError(message, path)]
    if attrs.get("complete") is not True:
        return None, [InputError("incomplete cache (its extraction did not finish); rerun `stipgraph features`", path)]
    for name in schema.JSON_ATTRIBUTES:
        try:
            attrs[name] = json.loads(attrs[name])
        except (KeyError, TypeError, ValueError):
            return None, [InputError(f"root attribute {name!r} is missing or not JSON", path)]
    problems = []
    try:
        if attrs.get(schema.ATTRIBUTES_DIGEST) != schema.attributes_digest(handle.attrs):
            problems.append(InputError("root attributes differ from what was written (checksum mismatch)", path))
        if attrs.get("config_hash") != schema.config_hash(handle.attrs["config_json"]):
            problems.append(InputError("config_hash is not the hash of config_json", path))
    except schema.HDF5_ERRORS as error:  # a damaged name or value: bytes that are not UTF-8
        return None, [InputError(f"unreadable root attributes ({reason(error)})", path)]
    videos = attrs["videos"]
    if not (isinstance(videos, list) and all(isinstance(video, str) for video in videos)) or (
        attrs.get("n_videos") != len(videos) or videos != sorted(set(videos))
    ):
        problems.append(InputError("root attributes videos / n_videos are not a sorted list and its length", path))
    groups = attrs["appearance_groups"]
    if not (isinstance(groups, list) and groups == [name for name in schema.APPEARANCE_GROUPS if name in groups]):
        problems.append(InputError(f"root attribute appearance_groups {groups!r} is not a list of "
                                   f"{list(schema.APPEARANCE_GROUPS)} in that order", path))
        attrs["appearance_groups"] = []
    for name, fields in schema.APPEARANCE_GROUPS.items():
        if attrs[f"{name}_fields"] != list(fields):
            problems.append(InputError(f"root attribute {name}_fields differs from this stipgraph's {list(fields)}",
                                       path))
    shard = attrs["shard"]
    if shard is not None and not (
        isinstance(shard, dict) and {"index", "count", "n_videos_total", "videos_sha256"} <= set(shard)
        and all(isinstance(shard[key], int) for key in ("index", "count")) and 1 <= shard["index"] <= shard["count"]
    ):
        problems.append(InputError(f"root attribute shard {shard!r} is not a shard description", path))
    return attrs, problems


def cache_file_problem(path: Path) -> InputError | None:
    """What keeps `path` from being opened as a cache file at all: missing, a directory, not a file."""
    if path.is_dir():
        return InputError("is a directory, not a feature cache file (give the path of its X.h5 file)", path)
    if not path.exists():
        return InputError("feature cache does not exist (run `stipgraph features` first)", path)
    if not path.is_file():
        return InputError("is not a regular file, so not a feature cache", path)
    return None


def index_file_problem(index_file: Path) -> InputError | None:
    """What keeps the index beside a cache from being read at all: missing, a directory, not a file."""
    if index_file.is_dir():
        return InputError("the cache's Parquet index path is a directory, not the index file; move it away "
                          "and re-extract the cache", index_file)
    if not index_file.exists():
        return InputError("the cache's Parquet index is missing beside it", index_file)
    if not index_file.is_file():
        return InputError("the cache's Parquet index path is not a regular file", index_file)
    return None


def index_problems(
    attrs: Mapping[str, Any], index_file: Path, path: Path
) -> tuple[list[dict] | None, list[InputError]]:
    """The index rows (None if unreadable) and what is wrong with the Parquet file itself."""
    problem = index_file_problem(index_file)
    if problem is not None:
        return None, [problem]
    try:
        digest = sha256_file(index_file)
    except OSError as error:
        return None, [InputError(f"unreadable Parquet index ({error.strerror or reason(error)})", index_file)]
    if digest != attrs.get("index_sha256"):
        return None, [InputError(f"this index does not belong to {path.name} (checksum differs)", index_file)]
    try:
        table = pq.read_table(index_file)
    except Exception as error:  # pyarrow raises several error types for a damaged file
        return None, [InputError(f"unreadable Parquet index ({reason(error)})", index_file)]
    if not table.schema.remove_metadata().equals(schema.INDEX_SCHEMA):
        return None, [InputError("index columns differ from the documented ones", index_file)]
    return table.to_pylist(), []


def video_problems(handle: h5py.File, video: str, path: Path) -> tuple[dict[str, int], list[InputError]]:
    """Track lengths of one video and what is wrong with its metadata: `complete` and `sha256`."""
    record = schema.video_record(video)
    try:
        group = handle["videos"][video]
        if not schema.is_true(group.attrs.get("complete")):
            return {}, [InputError("video group is incomplete", path, record)]
        lengths = {track: node["frames"].shape[0] for track, node in group["tracks"].items()}
        if group.attrs.get(schema.VIDEO_DIGEST) != schema.video_digest(group, video):
            return lengths, [InputError("checksum mismatch: the video's attributes or array checksums differ from "
                                        "what was written; the cache is damaged, re-extract it", path, record)]
    except schema.HDF5_ERRORS as error:
        return {}, [InputError(f"unreadable video group ({reason(error)}); re-extract the cache", path, record)]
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
    groups = tuple(attrs["appearance_groups"])
    record = schema.video_record(video)
    try:
        group = handle["videos"][video]
        context = read_checked(group, "context", read_digests(group, path, record), path, record)
        shape = (int(group.attrs["n_frames"]), dims["context"])
        _expect(problems, context.shape == shape and context.dtype == np.float32,
                f"context is {context.dtype} {context.shape}, expected float32 {shape}", path, record)
        tracks = list(group["tracks"].items())
    except InputError as error:
        return 0, [error]
    except schema.HDF5_ERRORS as error:
        return 0, [InputError(f"unreadable video group ({reason(error)})", path, record)]
    for track, node in tracks:
        record = schema.video_record(video, track)
        try:
            digests = read_digests(node, path, record)
            labels = sorted(f"labels/{name}" for name in node["labels"])
            stored = sorted([*(name for name in node if name != "labels"), *labels])
            expected = sorted([*schema.TRACK_ARRAYS, *groups, *labels])
            _expect(problems, stored == sorted(digests) and stored == expected,
                    f"arrays {stored} do not match their checksums {sorted(digests)} or the layout's {expected}",
                    path, record)
            names = (*schema.TRACK_ARRAYS, *groups, *labels)
            arrays = {name: read_checked(node, name, digests, path, record) for name in names}
        except InputError as error:
            problems.append(error)
            continue
        except schema.HDF5_ERRORS as error:
            problems.append(InputError(f"unreadable track ({reason(error)})", path, record))
            continue
        length, count = len(arrays["frames"]), len(arrays["object_class"])
        shapes = {
            "frames": (length,), "boxes": (length, 4), "pedestrian": (length, dims["pedestrian"]),
            "object_offsets": (length + 1,), "object_features": (count, dims["object"]),
            "object_spatial": (count, dims["spatial"]), "object_class": (count,),
            **{name: (length,) for name in labels},
            **{name: (length, len(schema.APPEARANCE_GROUPS[name])) for name in groups},
        }  # fmt: skip
        for name, shape in shapes.items():
            dtype = schema.TRACK_ARRAYS.get(name, np.int8)
            _expect(problems, arrays[name].shape == shape and arrays[name].dtype == dtype,
                    f"{name} is {arrays[name].dtype} {arrays[name].shape}, expected {np.dtype(dtype)} {shape}",
                    path, record)
        for name in (name for name in groups if arrays[name].ndim == 2):
            unknown = arrays[name] < 0
            _expect(problems, bool(np.isin(arrays[name], (-1, 0, 1)).all())
                    and bool(np.all(unknown.any(axis=1) == unknown.all(axis=1))),
                    f"{name} holds values other than 1, 0 and -1, or a row partly unknown", path, record)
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


@dataclass
class CacheProblem:
    """One thing wrong with a cache: the file, the record (`videos/<id>/...`) and what."""

    path: str
    record: str | None
    message: str

    @property
    def video(self) -> str | None:
        """The video at fault, when the problem lies inside one."""
        if self.record and self.record.startswith("videos/"):
            return self.record.split("/")[1]
        return None

    def __str__(self) -> str:
        return ": ".join(part for part in (self.path, self.record, self.message) if part)

    @classmethod
    def from_error(cls, error: InputError) -> CacheProblem:
        return cls(path=error.path or "", record=error.record, message=error.detail)


@dataclass
class CheckReport:
    """The outcome of `check_cache`: `ok` only when `problems` is empty."""

    path: Path
    videos_expected: int = 0
    videos_checked: int = 0
    tracks_checked: int = 0
    problems: list[CacheProblem] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    @property
    def bad_videos(self) -> list[str]:
        """Sorted ids of the videos with at least one problem."""
        return sorted({problem.video for problem in self.problems if problem.video})

    def summary(self) -> str:
        """One line: ok or the number of problems, and what was checked."""
        checked = f"{self.videos_checked} of {self.videos_expected} videos, {self.tracks_checked} tracks checked"
        if self.ok:
            return f"{self.path}: ok ({checked})"
        bad = f" in {len(self.bad_videos)} video(s)" if self.bad_videos else ""
        return f"{self.path}: {len(self.problems)} problem(s){bad} ({checked})"

    def lines(self) -> list[str]:
        """The summary, then one line per problem."""
        return [self.summary(), *(str(problem) for problem in self.problems)]


def check_cache(path: str | Path) -> CheckReport:
    """Verify a whole cache, reading every array; never raises for a damaged cache, reports it.

    Checks the root attributes (schema, version, complete, JSON, `attributes_sha256`,
    `config_hash`, `videos` against the video groups), the Parquet index (its SHA-256, columns,
    row count, one row per HDF5 track with first/last/n_frames equal to `frames`), and per video
    its `sha256`, every array against its digest, dtypes and shapes against the root field
    lists, increasing frames and `object_offsets` that split the object rows.
    """
    path = Path(path)
    report = CheckReport(path=path)

    def add(errors: list[InputError]) -> None:
        report.problems.extend(CacheProblem.from_error(error) for error in errors)

    problem = cache_file_problem(path)
    if problem is not None:
        add([problem])
        return report
    if not h5py.is_hdf5(path):
        add([InputError("not an HDF5 file", path)])
        return report
    try:
        handle = h5py.File(path, "r")
    except OSError as error:
        add([InputError(f"unreadable HDF5 file ({str(error).splitlines()[0]})", path)])
        return report
    with handle:
        attrs, problems = root_problems(handle, path)
        add(problems)
        if attrs is None:
            return report
        expected = list(attrs["videos"]) if isinstance(attrs["videos"], list) else []
        report.videos_expected = len(expected)
        index, problems = index_problems(attrs, schema.index_path(path), path)
        add(problems)
        try:
            groups = handle.get("videos")
            present = sorted(groups) if isinstance(groups, h5py.Group) else []
        except schema.HDF5_ERRORS as error:
            add([InputError(f"unreadable /videos group ({str(error).splitlines()[0]})", path)])
            present = []
        if not present:
            add([InputError("no video groups", path)])
        for video in sorted(set(expected) - set(present)):
            add([InputError("video listed in the root attributes has no group", path, f"videos/{video}")])
        for video in sorted(set(present) - set(expected)):
            add([InputError("video group not listed in the root attributes", path, f"videos/{video}")])
        rows = None if index is None else {(row["video"], row["track"]): row for row in index}
        lengths = {}
        for video in present:
            video_lengths, problems = video_problems(handle, video, path)
            lengths.update({(video, track): length for track, length in video_lengths.items()})
            add(problems)
            tracks, problems = video_array_problems(handle, video, attrs, rows, path)
            add(problems)
            report.videos_checked += 1
            report.tracks_checked += tracks
        if index is not None:
            add(track_set_problems(lengths, index, schema.index_path(path), attrs.get("n_tracks")))
            order = [row["video"] for row in index]
            if order != sorted(order):
                add([InputError("index rows are not in sorted video order", schema.index_path(path))])
    return report
