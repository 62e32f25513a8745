"""A feature cache `X.h5` + `X.parquet` -> checked per-track arrays and protocol targets for stage two."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import h5py
import numpy as np
import pyarrow.parquet as pq

from stipgraph.errors import InputError
from stipgraph.extract.cache_writer import SCHEMA, SCHEMA_VERSION, TRACK_ARRAYS, index_path
from stipgraph.graphmodel.windows import TrackTargets

JSON_ATTRIBUTES = (
    "preprocessing",
    "spatial_fields",
    "pedestrian_fields",
    "context_fields",
    "object_fields",
    "object_classes",
    "config_json",
)
"""Root attributes stored as JSON text; `FeatureCache.attrs` holds them decoded."""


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


class FeatureCache:
    """An open, verified cache; use `open_cache(path)` as a context manager."""

    def __init__(self, path: str | Path):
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
            raise InputError(f"unreadable HDF5 file ({error})", self.path) from None
        try:
            self.attrs = self._check_attributes()
            self.index = self._read_index()
            self._check_tracks()
        except BaseException:
            self._h5.close()
            raise

    def _check_attributes(self) -> dict[str, Any]:
        attrs = {name: _decode(value) for name, value in self._h5.attrs.items()}
        if attrs.get("schema") != SCHEMA:
            message = f"not a stipgraph feature cache (schema {attrs.get('schema')!r}, expected {SCHEMA!r})"
            raise InputError(message, self.path)
        if attrs.get("schema_version") != SCHEMA_VERSION:
            raise InputError(
                f"cache schema version {attrs.get('schema_version')!r}, this stipgraph reads {SCHEMA_VERSION}; "
                "re-extract it with `stipgraph features`",
                self.path,
            )
        if attrs.get("complete") is not True:
            raise InputError("incomplete cache (its extraction did not finish); rerun `stipgraph features`", self.path)
        for name in JSON_ATTRIBUTES:
            try:
                attrs[name] = json.loads(attrs[name])
            except (KeyError, TypeError, ValueError):
                raise InputError(f"root attribute {name!r} is missing or not JSON", self.path) from None
        return attrs

    def _read_index(self) -> list[dict[str, Any]]:
        digest = hashlib.sha256(self.index_file.read_bytes()).hexdigest()
        if digest != self.attrs.get("index_sha256"):
            raise InputError(f"this index does not belong to {self.path.name} (checksum differs)", self.index_file)
        try:
            return pq.read_table(self.index_file).to_pylist()
        except Exception as error:  # pyarrow raises several error types for a damaged file
            raise InputError(f"unreadable Parquet index ({error})", self.index_file) from None

    def _check_tracks(self) -> None:
        """The index rows and the HDF5 tracks must name the same tracks with the same lengths."""
        videos = self._h5.get("videos")
        if videos is None:
            raise InputError("no /videos group", self.path)
        lengths = {}
        for video_id, group in videos.items():
            if _decode(group.attrs.get("complete")) is not True:
                raise InputError("video group is incomplete", self.path, f"videos/{video_id}")
            for track_id, track in group["tracks"].items():
                lengths[(video_id, track_id)] = track["frames"].shape[0]
        indexed = {(row["video"], row["track"]): row["n_frames"] for row in self.index}
        if len(indexed) != len(self.index) or indexed != lengths:
            missing = sorted(set(lengths) - set(indexed))[:3]
            extra = sorted(set(indexed) - set(lengths))[:3]
            raise InputError(
                f"index rows do not match the cache's tracks (not indexed: {missing}, not in the cache: {extra})",
                self.index_file,
            )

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
                labels = self._track_group(row["video"], row["track"])["labels"]
                cross = labels["cross"][()] if "cross" in labels else None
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

    def _track_group(self, video: str, track: str) -> h5py.Group:
        group = self._h5.get(f"videos/{video}/tracks/{track}")
        if group is None:
            raise InputError(f"no track {track!r} in video {video!r}", self.path)
        return group

    def _video_group(self, video: str) -> h5py.Group:
        group = self._h5.get(f"videos/{video}")
        if group is None:
            raise InputError(f"no video {video!r}", self.path)
        return group

    def load_track(self, video: str, track: str) -> TrackArrays:
        """All arrays of one track, read whole."""
        group = self._track_group(video, track)
        arrays = {name: group[name][()] for name in TRACK_ARRAYS}
        labels = {name: values[()] for name, values in group["labels"].items()}
        return TrackArrays(labels=labels, **arrays)

    def load_context(self, video: str) -> np.ndarray:
        """Context node features of every frame of one video, (n_frames, Dc) float32."""
        return self._video_group(video)["context"][()]

    def video_size(self, video: str) -> tuple[int, int]:
        """(width, height) in pixels."""
        attrs = self._video_group(video).attrs
        return int(attrs["width"]), int(attrs["height"])

    def videos(self) -> list[str]:
        """Video ids in the cache, sorted."""
        return sorted(self._h5["videos"])

    def close(self) -> None:
        self._h5.close()

    def __enter__(self) -> FeatureCache:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def open_cache(path: str | Path) -> FeatureCache:
    """Open and verify a feature cache; refuses (InputError naming the file) anything else."""
    return FeatureCache(path)
