"""The two evaluation protocols as pure functions: per-track targets -> observation windows, and the
auxiliary behaviour targets of a track's frames."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

PROTOCOLS = ("paper", "benchmark")
SUBSETS = ("beh", "all")
AUX_NAMES = ("action", "look", "nod", "hand_gesture", "reaction")
"""Auxiliary behaviour targets, binarised: walking, looking, nodding, any gesture, any reaction."""


@dataclass(frozen=True)
class TrackTargets:
    """What a protocol needs to know of one track; built from records or from the cache."""

    video: str
    track: str
    kind: str  # beh | ped | people
    n_frames: int  # L, the track's length in boxes
    cross: np.ndarray | None  # (L,) int8 per-frame crossing (-1 unknown); None if not labelled
    crossing: int = -1  # track attribute `crossing` (1 crosses, 0 not, -1 irrelevant/absent)
    crossing_point_index: int = -1  # index into the track of attribute `crossing_point`, or -1


@dataclass(frozen=True)
class Window:
    """One sample: observe track indices [start, start+obs), predict the next `horizon` frames."""

    video: str
    track: str
    start: int
    obs: int
    horizon: int
    label: int  # crossing at the last predicted frame (paper) or the track label (benchmark)
    onset: bool  # not crossing at the last observed frame
    time_to_event: int = -1  # frames from the last observed frame to the event (benchmark)

    @property
    def stop(self) -> int:
        """One past the last observed index."""
        return self.start + self.obs

    @property
    def key(self) -> tuple[str, str, int]:
        """(video, track, start): what names a window across sample sets."""
        return (self.video, self.track, self.start)


def paper_windows(
    tracks: Iterable[TrackTargets], obs_frames: int = 30, horizon_frames: int = 30, stride_frames: int = 10
) -> list[Window]:
    """Sliding windows over behaviour tracks: observe T frames, then K future per-frame targets.

    Only windows whose T + K frames all carry a known crossing label are kept.
    """
    if obs_frames < 1 or horizon_frames < 1 or stride_frames < 1:
        raise ValueError("obs, horizon and stride must be positive")
    windows = []
    span = obs_frames + horizon_frames
    for track in tracks:
        if track.kind != "beh" or track.cross is None:
            continue
        cross = np.asarray(track.cross)
        for start in range(0, track.n_frames - span + 1, stride_frames):
            segment = cross[start : start + span]
            if np.any(segment < 0):
                continue
            windows.append(
                Window(
                    video=track.video,
                    track=track.track,
                    start=start,
                    obs=obs_frames,
                    horizon=horizon_frames,
                    label=int(segment[-1]),
                    onset=bool(segment[obs_frames - 1] == 0),
                )
            )
    return windows


def benchmark_windows(
    tracks: Iterable[TrackTargets],
    subset: str = "beh",
    obs_frames: int = 16,
    time_to_event: tuple[int, int] = (30, 60),
    step_frames: int = 3,
    min_track_frames: int = 76,
) -> list[Window]:
    """Kotseruba et al. (WACV 2021): 16 observed frames ending 30..60 frames before the event.

    Each track is cut at its crossing point (kept inclusive); a track without one keeps all
    but its last two frames. Cut tracks shorter than `min_track_frames` are dropped. The
    label is attribute `crossing` > 0 for behaviour tracks and 0 for bystanders; `beh`
    keeps behaviour tracks only, `all` adds bystanders; groups are never used.
    """
    if subset not in SUBSETS:
        raise ValueError(f"subset must be one of {SUBSETS}, not {subset!r}")
    earliest, latest = time_to_event
    windows = []
    for track in tracks:
        if track.kind == "people" or (subset == "beh" and track.kind != "beh"):
            continue
        if track.kind == "beh" and track.crossing_point_index >= 0:
            length = track.crossing_point_index + 1
        else:
            length = track.n_frames - 2
        if length < min_track_frames:
            continue
        label = int(track.kind == "beh" and track.crossing > 0)
        first = length - obs_frames - latest
        last = length - obs_frames - earliest
        for start in range(max(first, 0), last + 1, step_frames):
            onset = True
            if track.cross is not None and track.cross[start + obs_frames - 1] > 0:
                onset = False
            windows.append(
                Window(
                    video=track.video,
                    track=track.track,
                    start=start,
                    obs=obs_frames,
                    horizon=1,
                    label=label,
                    onset=onset,
                    time_to_event=length - (start + obs_frames),
                )
            )
    return windows


def make_windows(
    tracks: Sequence[TrackTargets],
    protocol: str,
    obs_frames: int,
    horizon_frames: int,
    subset: str = "beh",
    stride_frames: int = 10,
    benchmark_step_frames: int = 3,
) -> list[Window]:
    """Dispatch on the protocol name; the benchmark ignores `horizon_frames` (one label)."""
    if protocol == "paper":
        return paper_windows(tracks, obs_frames, horizon_frames, stride_frames)
    if protocol == "benchmark":
        return benchmark_windows(tracks, subset, obs_frames, step_frames=benchmark_step_frames)
    raise ValueError(f"protocol must be one of {PROTOCOLS}, not {protocol!r}")


def targets_from_track(video: str, track) -> TrackTargets:
    """Build `TrackTargets` from a reader `Track` record."""
    attributes = track.attributes or {}
    crossing_point = int(attributes.get("crossing_point", -1))
    index = -1
    if crossing_point >= 0:
        hits = np.flatnonzero(np.asarray(track.frames) == crossing_point)
        index = int(hits[0]) if len(hits) else -1
    cross = track.behaviour.get("cross") if track.kind == "beh" else None
    return TrackTargets(
        video=video,
        track=track.track_id,
        kind=track.kind,
        n_frames=track.n_frames,
        cross=cross,
        crossing=int(attributes.get("crossing", -1)),
        crossing_point_index=index,
    )


def binarise_behaviour(labels: dict[str, np.ndarray], length: int) -> np.ndarray:
    """Auxiliary targets (L, n_aux) int8 in AUX_NAMES order: 1, 0, or -1 unknown.

    action: walking; look: looking; nod: nodding; hand_gesture, reaction: anything but
    undefined. A name missing from `labels` is unknown on every frame.
    """
    out = np.full((length, len(AUX_NAMES)), -1, dtype=np.int8)
    for column, name in enumerate(AUX_NAMES):
        values = labels.get(name)
        if values is None:
            continue
        values = np.asarray(values, dtype=np.int64)
        known = values >= 0
        positive = values == 1 if name in ("action", "look", "nod") else values > 0
        out[known, column] = positive[known]
    return out
