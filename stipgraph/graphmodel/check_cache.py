"""A feature cache `X.h5` + `X.parquet` -> a `CheckReport`: every checksum, the index against the arrays, the layout."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import h5py

from stipgraph.errors import InputError
from stipgraph.extract.cache_writer import index_path
from stipgraph.graphmodel.cache_reader import (
    HDF5_ERRORS,
    index_problems,
    root_problems,
    track_set_problems,
    video_array_problems,
    video_problems,
)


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

    if not path.is_file():
        add([InputError("feature cache does not exist", path)])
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
        index, problems = index_problems(attrs, index_path(path), path)
        add(problems)
        try:
            groups = handle.get("videos")
            present = sorted(groups) if isinstance(groups, h5py.Group) else []
        except HDF5_ERRORS as error:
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
            add(track_set_problems(lengths, index, index_path(path), attrs.get("n_tracks")))
            order = [row["video"] for row in index]
            if order != sorted(order):
                add([InputError("index rows are not in sorted video order", index_path(path))])
    return report
