"""Shard caches `A.h5`, `B.h5`, ... (+ `.parquet`) of one configuration -> one cache equal to an unsharded run."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Iterator, Sequence

import h5py

from stipgraph.cache.lock import extraction_lock, lock_path
from stipgraph.cache.reader import open_cache
from stipgraph.cache.writer import VideoSource, check_cache_out, output_errors, write_cache
from stipgraph.errors import InputError
from stipgraph.io import canonical_json

SHARED_ATTRIBUTES = (
    "schema", "schema_version", "dataset", "mode", "encoder", "weights", "preprocessing", "spatial_fields",
    "pedestrian_fields", "context_fields", "object_fields", "object_classes", "config_json", "config_hash",
    "stipgraph_version", "appearance_groups", "orientation_fields", "appearance_fields",
)  # fmt: skip
"""Root attributes every shard of one extraction has in common (`config_hash` first of all)."""


def _raw_attributes(path: Path) -> dict[str, Any]:
    """Root attributes as h5py stores them, decoded to Python values."""
    with h5py.File(path, "r") as handle:
        return {name: value.item() if hasattr(value, "item") else value for name, value in handle.attrs.items()}


def _read_shard(path: Path) -> tuple[dict[str, Any], dict[str, Any], list[dict[str, Any]]]:
    """(raw root attributes, decoded `shard`, index rows) of one fully verified shard cache."""
    with open_cache(path, verify="full") as cache:
        shard, index = cache.attrs["shard"], cache.index
    if shard is None:
        raise InputError("is not a shard cache (it was extracted without a shard); only shards can be merged", path)
    return _raw_attributes(path), shard, index


def _check_shards(paths: Sequence[Path], shards: Sequence[tuple[dict, dict, list]]) -> None:
    """Refuse shards of different extractions, overlapping shards and missing shards."""
    first_path, (first, first_shard, _) = paths[0], shards[0]
    for path, (attrs, shard, _) in zip(paths[1:], shards[1:]):
        if attrs.get("config_hash") != first.get("config_hash"):
            raise InputError(
                f"shards of different configurations: {first_path} has config_hash {first.get('config_hash')}, "
                f"{path} has {attrs.get('config_hash')}", path,
            )  # fmt: skip
        for name in SHARED_ATTRIBUTES:
            if attrs.get(name) != first.get(name):
                raise InputError(
                    f"shards of different configurations: {name} differs between {first_path} "
                    f"({str(first.get(name))[:80]}) and {path} ({str(attrs.get(name))[:80]})", path,
                )  # fmt: skip
        if (shard["count"], shard["videos_sha256"]) != (first_shard["count"], first_shard["videos_sha256"]):
            raise InputError(
                f"shards of different splits: {first_path} is shard {first_shard['index']}/{first_shard['count']} "
                f"of {first_shard['n_videos_total']} videos, {path} is shard {shard['index']}/{shard['count']} "
                f"of {shard['n_videos_total']} videos (was the dataset root changed between runs?)", path,
            )  # fmt: skip
    seen: dict[int, Path] = {}
    for path, (_, shard, _) in zip(paths, shards):
        if shard["index"] in seen:
            raise InputError(
                f"overlapping shards: {seen[shard['index']]} and {path} are both shard "
                f"{shard['index']}/{shard['count']}", path,
            )  # fmt: skip
        seen[shard["index"]] = path
    count = first_shard["count"]
    missing = [f"{index}/{count}" for index in range(1, count + 1) if index not in seen]
    if missing:
        given = ", ".join(str(path) for path in paths)
        raise InputError(f"missing shard(s) {', '.join(missing)} (given: {given})", paths[0])


def _videos(paths: Sequence[Path], shards: Sequence[tuple[dict, dict, list]]) -> dict[str, Path]:
    """Video id -> the shard holding it; refuses a video in two shards or a union that is not the
    selection the shards were cut from."""
    owner: dict[str, Path] = {}
    for path, (attrs, _, _) in zip(paths, shards):
        for video in json.loads(attrs["videos"]):
            if video in owner:
                raise InputError(f"overlapping shards: video {video} is in both {owner[video]} and {path}", path)
            owner[video] = path
    shard = shards[0][1]
    digest = hashlib.sha256(canonical_json(sorted(owner)).encode("utf-8")).hexdigest()
    if digest != shard["videos_sha256"] or len(owner) != shard["n_videos_total"]:
        raise InputError(f"the shards hold {len(owner)} videos, not the {shard['n_videos_total']} they were cut from",
                         paths[0])
    return dict(sorted(owner.items()))


def _sources(owners: dict[str, Path], rows: dict[str, list[dict[str, Any]]]) -> Iterator[VideoSource]:
    handles: dict[Path, h5py.File] = {}
    try:
        for video, path in owners.items():
            if path not in handles:
                handles[path] = h5py.File(path, "r")
            yield video, handles[path][f"videos/{video}"], rows[video]
    finally:
        for handle in handles.values():
            handle.close()


def merge_caches(inputs: Sequence[str | Path], out: str | Path) -> Path:
    """Join the shard caches `inputs` (every shard i/n of one extraction, any order) into `out`
    (+ `.parquet`): the same arrays, attributes and index as the unsharded extraction.

    Every shard is fully verified first (`open_cache(verify="full")`); shards of different
    configurations, overlapping or missing shards are refused with an InputError naming the
    files. `out` is written like an extraction: under the lock, `.tmp` names, renamed once complete.
    """
    paths = [Path(path) for path in inputs]
    out = Path(out)
    if not paths:
        raise InputError("no shard caches to merge")
    check_cache_out(out)
    if out.parent.exists() and not out.parent.is_dir():
        raise InputError("is not a folder, so the cache cannot be written in it", out.parent)
    for path in paths:
        if path.resolve() == out.resolve():
            raise InputError("the merged cache cannot overwrite one of its shards", out)
    if len({path.resolve() for path in paths}) != len(paths):
        raise InputError(f"a shard is given twice: {', '.join(str(path) for path in paths)}", paths[0])
    shards = [_read_shard(path) for path in paths]
    _check_shards(paths, shards)
    owners = _videos(paths, shards)
    rows: dict[str, list[dict[str, Any]]] = {video: [] for video in owners}
    for _, _, index in shards:
        for row in index:
            rows[row["video"]].append(row)
    with h5py.File(owners[next(iter(owners))], "r") as handle:
        fps = float(handle[f"videos/{next(iter(owners))}"].attrs["fps"])  # the first video's, as extraction does
    attributes = {name: shards[0][0][name] for name in SHARED_ATTRIBUTES}
    attributes.update(fps=fps, shard=canonical_json(None))
    with output_errors(out.parent):
        out.parent.mkdir(parents=True, exist_ok=True)
    with extraction_lock(lock_path(out)):
        sources = _sources(owners, rows)
        try:
            with output_errors(out):
                write_cache(out, attributes, list(owners), sources)
        finally:
            sources.close()
    return out

