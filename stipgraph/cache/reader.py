"""A feature cache `X.h5` + `X.parquet` -> checked per-track arrays and protocol targets for stage two."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import h5py
import numpy as np

from stipgraph.cache.check import (
    cache_file_problem,
    index_file_problem,
    index_problems,
    read_checked,
    read_digests,
    root_problems,
    track_set_problems,
    video_array_problems,
    video_problems,
)
from stipgraph.cache.schema import HDF5_ERRORS, TRACK_ARRAYS, index_path, video_record
from stipgraph.errors import InputError, reason
from stipgraph.protocols import TrackTargets

VERIFY_MODES = ("lazy", "full")
"""`lazy`: open checks the attributes, the index and every video's checksum (metadata only) and
each array is checked when it is read; `full`: open also reads and checks every array."""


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
    orientation: np.ndarray | None = None  # (L, 4) int8 1/0/-1 unknown; None when the cache holds no groups
    appearance: np.ndarray | None = None  # (L, 20) int8 1/0/-1 unknown; None when the cache holds no groups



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
        problem = cache_file_problem(self.path)
        if problem is not None:
            raise problem
        if not h5py.is_hdf5(self.path):
            raise InputError("not an HDF5 file", self.path)
        problem = index_file_problem(self.index_file)
        if problem is not None:
            raise problem
        try:
            self._h5 = h5py.File(self.path, "r")
        except OSError as error:
            raise InputError(f"unreadable HDF5 file ({reason(error)})", self.path) from None
        try:
            self.attrs, self.index = self._check(verify)
        except HDF5_ERRORS as error:
            self._h5.close()
            raise InputError(f"damaged cache ({reason(error)}); re-extract it", self.path) from None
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
    def appearance_groups(self) -> tuple[str, ...]:
        """The optional per-box input groups this cache holds (`orientation`, `appearance`), or none."""
        return tuple(self.attrs["appearance_groups"])

    @property
    def fps(self) -> float:
        return float(self.attrs["fps"])

    @property
    def max_objects(self) -> int | None:
        """N, the most objects per frame the cache was extracted with (None if it does not say)."""
        value = (self.attrs.get("config_json") or {}).get("max_objects")
        return None if value is None else int(value)

    def identity(self) -> dict[str, Any]:
        """What a trained run must share with a cache: dataset, mode, encoder, config hash, feature dims."""
        return {
            "dataset": str(self.attrs.get("dataset")),
            "mode": str(self.attrs.get("mode")),
            "encoder": str(self.attrs.get("encoder")),
            "config_hash": str(self.attrs.get("config_hash")),
            "pedestrian_dim": int(self.pedestrian_dim),
            "context_dim": int(self.context_dim),
            "object_dim": int(self.object_dim),
        }

    def rows(self, split: str | Iterable[str] | None = None, kinds: Iterable[str] | None = None,
             videos: Iterable[str] | None = None) -> list[dict[str, Any]]:
        """Index rows, in index order, of one split or several (None: all), of the given track kinds
        (None: all) and of the given videos (None: all)."""
        splits = None if split is None else {split} if isinstance(split, str) else set(split)
        kinds = None if kinds is None else set(kinds)
        videos = None if videos is None else set(videos)
        return [
            row
            for row in self.index
            if (splits is None or row["split"] in splits) and (kinds is None or row["kind"] in kinds)
            and (videos is None or row["video"] in videos)
        ]

    def track_targets(self, split: str | Iterable[str] | None = None, kinds: Iterable[str] | None = None,
                      videos: Iterable[str] | None = None) -> list[TrackTargets]:
        """Protocol targets of the selected tracks (see `rows`), in index order."""
        targets = []
        for row in self.rows(split, kinds, videos):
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
            raise InputError(f"unreadable group ({reason(error)}); re-extract the cache", self.path, record) from None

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
        names = (*TRACK_ARRAYS, *self.appearance_groups)
        arrays = {name: read_checked(group, name, digests, self.path, record) for name in names}
        labels = {
            name.removeprefix("labels/"): read_checked(group, name, digests, self.path, record)
            for name in sorted(digests)
            if name.startswith("labels/")
        }
        return TrackArrays(labels=labels, **arrays)

    def track_nbytes(self, video: str, track: str) -> int:
        """Bytes of one track's arrays as stored (from HDF5 metadata; nothing is read or checked)."""
        group = self._track_group(video, track)
        names = [*TRACK_ARRAYS, *self.appearance_groups] + [name for name in read_digests(group, self.path, video_record(video, track))
                                      if name.startswith("labels/")]
        try:
            return int(sum(group[name].size * group[name].dtype.itemsize for name in names if name in group))
        except HDF5_ERRORS as error:
            raise InputError(f"unreadable array metadata ({reason(error)}); re-extract the cache", self.path,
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
            raise InputError(f"unreadable video size ({reason(error)})", self.path, video_record(video)) from None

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
