"""Per-video feature arrays and index rows -> crash-safe part files -> one complete `X.h5` + `X.parquet` cache."""

from __future__ import annotations

import errno as errno_codes
import hashlib
import json
import os
import shutil
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from stipgraph.cache.h5file import create_h5, write_h5_image
from stipgraph.cache.schema import (
    APPEARANCE_DTYPE,
    APPEARANCE_FIELDS,
    APPEARANCE_GROUPS,
    ARRAY_DIGESTS,
    ATTRIBUTES_DIGEST,
    INDEX_SCHEMA,
    LABEL_DTYPE,
    ORIENTATION_FIELDS,
    SCHEMA,
    SCHEMA_VERSION,
    TRACK_ARRAYS,
    UNCHAINED_ROOT_ATTRIBUTES,
    VIDEO_DIGEST,
    array_digest,
    attributes_digest,
    config_hash,
    index_path,
    is_true,
    video_digest,
)
from stipgraph.cache.spatial import SPATIAL_FIELDS
from stipgraph.errors import InputError
from stipgraph.io import (
    atomic_path,
    canonical_json,
    fsync_path,
    sha256_file,
    temporary_path,
    write_bytes_atomic,
)
from stipgraph.version import __version__

COMPRESSION_MIN_ELEMENTS = 4096  # smaller datasets stay contiguous; larger ones are chunked and
# deflated (level 1, byte shuffle): deterministic bytes, unlike lzf, whose output can vary run to run
MANIFEST_NAME = "manifest.json"


@dataclass(frozen=True)
class FeatureMode:
    """What one feature mode puts in a cache: its identity, its column names and its extractor.

    `extract_video(video)` returns `{"context": (n_frames, Dc), "tracks": {track_id: arrays}}`
    with the arrays of `TRACK_ARRAYS` plus `labels` (name -> (L,) int8) for every person track.
    """

    name: str
    encoder: str
    weights: str
    preprocessing: dict
    pedestrian_fields: tuple[str, ...]
    object_fields: tuple[str, ...]
    context_fields: tuple[str, ...]
    object_classes: tuple[str, ...]
    extract_video: Callable[[Any], dict[str, Any]] = field(compare=False)  # a reader's video record -> arrays


def _reason(error: OSError) -> str:
    if error.errno:
        return os.strerror(error.errno)
    return (error.strerror or str(error) or type(error).__name__).splitlines()[0]


def write_error(error: OSError, path: Path) -> InputError:
    """The one-line InputError for an OSError while writing `path` (or the file the error names)."""
    if error.errno == errno_codes.ENOSPC:
        hint = "free some space"
    elif error.errno in (errno_codes.EACCES, errno_codes.EPERM, errno_codes.EROFS):
        hint = "check that the folder is writable"
    else:
        hint = "check the free space and that the folder is writable"
    return InputError(f"cannot write the feature cache ({_reason(error)}); {hint} and rerun", error.filename or path)


@contextmanager
def output_errors(path: Path) -> Iterator[None]:
    """Turn an OSError while writing `path` (full disk, read-only folder, a file in the way) into
    one InputError naming the path; whatever was complete before stays as it was."""
    try:
        yield
    except OSError as error:
        raise write_error(error, path) from None


CACHE_SUFFIX = ".h5"
"""What the path of a cache ends in; its index is the same path ending in `.parquet` instead."""


def check_cache_out(out: str | Path) -> Path:
    """Refuse a cache path that is not `X.h5`: `X.txt` or `X.H5` would put its index at `X.parquet`,
    where it would replace the index of an existing `X.h5`."""
    out = Path(out)
    if out.is_dir():
        raise InputError("is a directory; the output must be an HDF5 file path such as cache.h5 "
                         "(its index goes beside it)", out)
    if out.suffix != CACHE_SUFFIX:
        index, twin = index_path(out).name, out.with_suffix(CACHE_SUFFIX).name
        raise InputError(f"the output must be an HDF5 file path ending in {CACHE_SUFFIX}: its index would go to "
                         f"{index}, the index of {twin} where there is one", out)
    return out


def refuse_other_finished_cache(out: Path, config_json: str) -> None:
    """Refuse to replace a finished cache at `out` made with another configuration (one line saying what is
    there and how to replace it); a missing file, an unfinished or unreadable one, or the same configuration
    pass, so a rerun of the same command still resumes and finishes as before."""
    out = Path(out)
    if not out.is_file():
        return
    try:
        with h5py.File(out, "r") as cache:
            attrs = dict(cache.attrs)
    except OSError:
        return
    found = attrs.get("config_hash")
    if not is_true(attrs.get("complete")) or found is None or str(found) == config_hash(config_json):
        return
    try:
        config = json.loads(str(attrs.get("config_json")))
    except ValueError:
        config = {}
    what = ", ".join(f"{name} {value}" for name, value in (("dataset", attrs.get("dataset")),
                                                             ("mode", attrs.get("mode")),
                                                             ("encoder", attrs.get("encoder")),
                                                             ("videos", attrs.get("n_videos")),
                                                             ("root", config.get("root"))) if value is not None)
    raise InputError(f"holds a finished cache of another configuration ({what}); pass --overwrite to replace "
                     "it, or give another --out", out)


def parts_dir(out: Path) -> Path:
    """`X.h5.parts/`: one finished part file per video while an extraction is unfinished."""
    return Path(f"{out}.parts")


def open_parts(folder: Path, config_json: str, groups: Sequence[str] = ()) -> Path:
    """Create the parts folder with its manifest, or check that an existing one matches.

    A folder left by an interrupted run of the same configuration and appearance `groups` is
    resumed; one of another is refused, since mixing their parts would give a cache that lies.
    """
    folder = Path(folder)
    digest = config_hash(config_json)
    manifest_file = folder / MANIFEST_NAME
    if folder.exists():
        if not folder.is_dir():
            raise InputError("is in the way of the extraction's parts folder; remove it", folder)
        if manifest_file.exists():
            try:
                manifest = json.loads(manifest_file.read_text(encoding="utf-8"))
            except (OSError, ValueError) as error:
                message = f"unreadable parts manifest ({error}); remove the folder to start over"
                raise InputError(message, folder) from None
            if manifest.get("config_hash") != digest or manifest.get("schema_version") != SCHEMA_VERSION:
                raise InputError(
                    f"holds parts of an unfinished extraction with another configuration "
                    f"(config_hash {manifest.get('config_hash')}, this run {digest}); rerun with the same "
                    "options to resume it, or remove the folder to start over",
                    folder,
                )
            if manifest.get("appearance_groups", []) != list(groups):
                raise InputError(
                    f"holds parts of an unfinished extraction with appearance groups "
                    f"{manifest.get('appearance_groups', [])}, this run has {list(groups)} (was the dataset's "
                    "appearance folder added or removed?); remove the folder to start over",
                    folder,
                )
            for stale in folder.glob("*.tmp"):
                stale.unlink()
            return folder
        if any(folder.glob("*.h5")):
            raise InputError("holds part files but no manifest; remove the folder to start over", folder)
    folder.mkdir(parents=True, exist_ok=True)
    manifest = {
        "appearance_groups": list(groups),
        "config": json.loads(config_json),
        "config_hash": digest,
        "schema": SCHEMA,
        "schema_version": SCHEMA_VERSION,
    }
    write_bytes_atomic(manifest_file, (json.dumps(manifest, sort_keys=True, indent=2) + "\n").encode("utf-8"))
    return folder


def part_path(folder: Path, video_id: str) -> Path:
    """The finished part file of one video."""
    return Path(folder) / f"{video_id}.h5"


def _check_name(name: str, what: str) -> str:
    if not name or "/" in name or name in (".", ".."):
        raise InputError(f"{what} {name!r} cannot name an HDF5 group")
    return name


def _write_array(group: h5py.Group, name: str, values: np.ndarray, dtype: Any) -> str:
    """Write one dataset; returns its `array_digest`."""
    values = np.ascontiguousarray(values, dtype=dtype)
    options = {}
    if values.size >= COMPRESSION_MIN_ELEMENTS:
        options = {"compression": "gzip", "compression_opts": 1, "shuffle": True}
    group.create_dataset(name, data=values, track_times=False, **options)
    return array_digest(values)


def _write_flags(group: h5py.Group, name: str, values: np.ndarray) -> str:
    """Write one appearance group array, contiguous and uncompressed, through h5py's low-level calls:
    a few bytes a box, where the high-level call's cost per dataset would be most of the time (see
    docs/cache.md); returns its `array_digest`."""
    values = np.ascontiguousarray(values, dtype=APPEARANCE_DTYPE)
    properties = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
    properties.set_obj_track_times(False)
    dataset = h5py.h5d.create(group.id, name.encode("utf-8"), h5py.h5t.py_create(values.dtype),
                              h5py.h5s.create_simple(values.shape), dcpl=properties)
    if values.size:
        dataset.write(h5py.h5s.ALL, h5py.h5s.ALL, values)
    return array_digest(values)


def _check_track_arrays(video_id: str, track_id: str, arrays: Mapping[str, Any], mode: FeatureMode,
                        groups: Sequence[str] = ()) -> None:
    """Refuse arrays whose shapes or values break the layout: an extractor bug, not bad input."""
    length = len(arrays["frames"])
    count = len(arrays["object_class"])
    expected = {
        "frames": (length,),
        "boxes": (length, 4),
        "pedestrian": (length, len(mode.pedestrian_fields)),
        "object_offsets": (length + 1,),
        "object_features": (count, len(mode.object_fields)),
        "object_spatial": (count, len(SPATIAL_FIELDS)),
        "object_class": (count,),
        **{group: (length, len(APPEARANCE_GROUPS[group])) for group in groups},
    }
    for name, shape in expected.items():
        if np.shape(arrays[name]) != shape:
            raise ValueError(f"{video_id}/{track_id}: {name} has shape {np.shape(arrays[name])}, expected {shape}")
    if arrays["object_offsets"][0] != 0 or arrays["object_offsets"][-1] != count:
        raise ValueError(f"{video_id}/{track_id}: object_offsets do not span the {count} objects")
    for group in groups:
        values = np.asarray(arrays[group])
        unknown = values < 0
        if values.size and (values.min() < -1 or values.max() > 1 or np.any(unknown.any(axis=1) != unknown.all(axis=1))):
            raise ValueError(f"{video_id}/{track_id}: {group} holds values outside -1/0/1 or partly unknown rows")
    for name, values in arrays["labels"].items():
        if np.shape(values) != (length,):
            raise ValueError(f"{video_id}/{track_id}: label {name} has shape {np.shape(values)}, expected ({length},)")


@dataclass(frozen=True)
class VideoPart:
    """What the cache records of one video besides its arrays: size, rate, clipped boxes and one
    index row per track (in the order its tracks are written; `track` names each one's arrays)."""

    video_id: str
    n_frames: int
    width: int
    height: int
    fps: float
    clipped_boxes: int
    rows: tuple[dict[str, Any], ...]


def write_video_part(folder: Path, video: VideoPart, features: Mapping[str, Any], mode: FeatureMode,
                     digest: str, groups: Sequence[str] = ()) -> Path:
    """Write one video's arrays (and each track's arrays of the appearance `groups`), their digests and
    its index rows to its part file (built in memory, then written under a temp name, fsynced and
    renamed); a failed write leaves no temp file behind."""
    video_id = _check_name(video.video_id, "video id")
    context = np.asarray(features["context"], dtype=np.float32)
    if context.shape != (video.n_frames, len(mode.context_fields)):
        expected = (video.n_frames, len(mode.context_fields))
        raise ValueError(f"{video_id}: context has shape {context.shape}, expected {expected}")
    track_ids = [row["track"] for row in video.rows]
    for track_id in track_ids:
        _check_track_arrays(video_id, track_id, features["tracks"][track_id], mode, groups)
        _check_name(track_id, "track id")
    final = part_path(folder, video_id)

    def fill(part: h5py.File) -> None:
        part.attrs["config_hash"] = digest
        part.attrs["clipped_boxes"] = int(video.clipped_boxes)
        part.attrs["index_json"] = canonical_json(list(video.rows))
        group = part.create_group(f"videos/{video_id}")
        for name, value in (("width", video.width), ("height", video.height), ("n_frames", video.n_frames)):
            group.attrs[name] = int(value)
        group.attrs["fps"] = float(video.fps)
        group.attrs["clipped_boxes"] = int(video.clipped_boxes)
        context_digest = _write_array(group, "context", context, np.float32)
        tracks = group.create_group("tracks")
        for track_id in track_ids:
            arrays = features["tracks"][track_id]
            node = tracks.create_group(track_id)
            digests = {name: _write_array(node, name, arrays[name], dtype) for name, dtype in TRACK_ARRAYS.items()}
            for name in groups:
                digests[name] = _write_flags(node, name, arrays[name])
            labels = node.create_group("labels")
            for name in sorted(arrays["labels"]):
                digests[f"labels/{name}"] = _write_array(labels, name, arrays["labels"][name], LABEL_DTYPE)
            node.attrs[ARRAY_DIGESTS] = canonical_json(digests)
        group.attrs[ARRAY_DIGESTS] = canonical_json({"context": context_digest})
        group.attrs["complete"] = True
        group.attrs[VIDEO_DIGEST] = video_digest(group, video_id)

    with atomic_path(final) as temporary:
        write_h5_image(temporary, fill)
    return final


def open_part(path: Path) -> h5py.File:
    """Open a finished part for reading; a damaged one is an input error naming it."""
    if not h5py.is_hdf5(path):
        raise InputError("unreadable part file; remove it and rerun to extract that video again", path)
    return h5py.File(path, "r")


def part_fps(folder: Path, video_id: str) -> float:
    """The fps of one finished video."""
    with open_part(part_path(folder, video_id)) as part:
        return float(part[f"videos/{video_id}"].attrs["fps"])


def shard_info(shard: tuple[int, int], selection: Sequence[str]) -> dict[str, Any]:
    """The `shard` root attribute of shard `i` of `n` (1-based) cut from the sorted `selection`."""
    index, count = shard
    return {
        "count": int(count),
        "index": int(index),
        "n_videos_total": len(selection),
        "videos_sha256": hashlib.sha256(canonical_json(sorted(selection)).encode("utf-8")).hexdigest(),
    }


def root_attributes(
    mode: FeatureMode, dataset: str, config_json: str, fps: float, shard: Mapping[str, Any] | None = None,
    groups: Sequence[str] = (),
) -> dict[str, Any]:
    """Root attributes of a cache but those `write_cache` derives (videos, counts, digests, complete)."""
    return {
        "appearance_groups": canonical_json(list(groups)),
        "appearance_fields": canonical_json(list(APPEARANCE_FIELDS)),
        "orientation_fields": canonical_json(list(ORIENTATION_FIELDS)),
        "schema": SCHEMA,
        "schema_version": SCHEMA_VERSION,
        "dataset": dataset,
        "mode": mode.name,
        "encoder": mode.encoder,
        "weights": mode.weights,
        "preprocessing": canonical_json(mode.preprocessing),
        "spatial_fields": canonical_json(list(SPATIAL_FIELDS)),
        "pedestrian_fields": canonical_json(list(mode.pedestrian_fields)),
        "context_fields": canonical_json(list(mode.context_fields)),
        "object_fields": canonical_json(list(mode.object_fields)),
        "object_classes": canonical_json(list(mode.object_classes)),
        "config_json": config_json,
        "config_hash": config_hash(config_json),
        "fps": float(fps),
        "shard": canonical_json(None if shard is None else dict(shard)),
        "stipgraph_version": __version__,
    }


DERIVED_ROOT_ATTRIBUTES = ("videos", "n_videos", "n_tracks", *UNCHAINED_ROOT_ATTRIBUTES)
"""Root attributes `write_cache` sets itself from what it writes."""


VideoSource = tuple[str, h5py.Group, list[dict[str, Any]]]
"""(video id, its finished `/videos/<id>` group in another file, its index rows with split)."""


def _check_video_digest(group: h5py.Group, video_id: str) -> None:
    """Refuse a finished video group whose `sha256` does not match (a damaged part or shard)."""
    try:
        matches = group.attrs.get(VIDEO_DIGEST) == video_digest(group, video_id)
    except (OSError, RuntimeError, KeyError, ValueError, TypeError, AttributeError):
        matches = False
    if not matches:
        message = "checksum mismatch or unreadable metadata in a finished video; remove that file and rerun"
        raise InputError(message, group.file.filename, f"videos/{video_id}")


def write_cache(
    out: Path, attributes: Mapping[str, Any], video_ids: Sequence[str], sources: Iterable[VideoSource]
) -> Path:
    """Write `X.h5` + `X.parquet` from finished video groups, given in sorted `video_ids` order.

    Root attributes go first (sorted by name, `complete = False`), then each video group is
    copied after its `sha256` is checked; then the index, the counts, `index_sha256`,
    `attributes_sha256` and `complete = True`. Both files are written under `.tmp` names,
    fsynced and renamed (index first) only once complete; on failure the temp files are removed
    and an existing cache at `out` is untouched. An `out` that is not `X.h5` is refused first.
    """
    out = check_cache_out(out)
    index_file = index_path(out)
    h5_tmp, index_tmp = temporary_path(out), temporary_path(index_file)
    video_ids = sorted(video_ids)
    rows: list[dict[str, Any]] = []
    try:
        with create_h5(h5_tmp) as cache:
            values = {name: value for name, value in attributes.items() if name not in DERIVED_ROOT_ATTRIBUTES}
            values.update(videos=canonical_json(video_ids), n_videos=len(video_ids), complete=False)
            for name in sorted(values):
                cache.attrs[name] = values[name]
            videos = cache.create_group("videos")
            written = []
            for video_id, group, video_rows in sources:
                _check_video_digest(group, video_id)
                group.file.copy(group, videos, name=video_id)
                rows += video_rows
                written.append(video_id)
            if written != video_ids:
                raise ValueError(f"video groups came as {written[:3]}..., expected the sorted {video_ids[:3]}...")
            pq.write_table(pa.Table.from_pylist(rows, schema=INDEX_SCHEMA), index_tmp)
            cache.attrs["n_tracks"] = len(rows)
            cache.attrs["index_sha256"] = sha256_file(index_tmp)
            cache.attrs[ATTRIBUTES_DIGEST] = attributes_digest(cache.attrs)
            cache.attrs["complete"] = True
        fsync_path(h5_tmp)
        fsync_path(index_tmp)
        os.replace(index_tmp, index_file)
        os.replace(h5_tmp, out)
    except BaseException:
        h5_tmp.unlink(missing_ok=True)
        index_tmp.unlink(missing_ok=True)
        raise
    return out


def _part_sources(
    folder: Path, video_ids: Sequence[str], digest: str, splits: Mapping[str, str], clipped: list[int]
) -> Iterator[VideoSource]:
    for video_id in sorted(video_ids):
        path = part_path(folder, video_id)
        with open_part(path) as part:
            if part.attrs.get("config_hash") != digest:
                found = part.attrs.get("config_hash")
                raise InputError(f"part of another configuration ({found}, expected {digest})", path)
            group = part.get(f"videos/{video_id}")
            if group is None or not is_true(group.attrs.get("complete")):
                raise InputError("part file without its complete video; remove it and rerun", path)
            clipped.append(int(part.attrs["clipped_boxes"]))
            split = splits.get(video_id, "none")
            yield video_id, group, [dict(row, split=split) for row in json.loads(part.attrs["index_json"])]


def assemble_cache(
    folder: Path, out: Path, video_ids: Sequence[str], splits: Mapping[str, str], attributes: Mapping[str, Any]
) -> tuple[Path, int]:
    """Join the parts of `video_ids` (sorted) into `X.h5` + `X.parquet` (`write_cache`), then drop
    the parts folder. Returns the cache path and the number of clipped boxes over all videos."""
    clipped: list[int] = []
    sources = _part_sources(folder, video_ids, attributes["config_hash"], splits, clipped)
    try:
        path = write_cache(out, attributes, video_ids, sources)
    finally:
        sources.close()
    shutil.rmtree(folder)
    return path, sum(clipped)
