"""The location-centric protocol as pure functions: boxes and crossing labels -> trapezoid occupancy -> windows.

A frame is *occupied* when some behaviour-labelled pedestrian whose `cross` label is 1 at that
frame has the bottom-centre point of its box (its foot point) inside the trapezoid the ego car
covers. Pedestrians without behaviour labels (bystanders, groups) never occupy it. A window
observes T frames of a video and is labelled 1 when any of the next K frames is occupied.

Coordinates are normalised image coordinates: x = pixels / width, y = pixels / height, y down
(0 the top row, 1 the bottom). The default trapezoid (`DEFAULT_TRAPEZOID`) has its bottom edge on
the image's bottom row from x = 0.2 to 0.8 and its top edge at y = 0.62 from x = 0.42 to 0.58:
on JAAD's 1920 x 1080 dash camera this is the lane ahead up to about the vanishing height (crossing
pedestrians' foot points lie at y 0.65 .. 0.99, 5th .. 95th percentile, median 0.78).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

DEFAULT_TRAPEZOID: tuple[float, ...] = (0.2, 1.0, 0.8, 1.0, 0.58, 0.62, 0.42, 0.62)
"""x1, y1, ..., x4, y4 of the corners in order (bottom-left, bottom-right, top-right, top-left)."""
UNKNOWN = -1


def trapezoid_polygon(corners: Sequence[float] | np.ndarray) -> np.ndarray:
    """Validate 8 numbers (or 4 x 2) as a convex quadrilateral; returns (4, 2) float64 corners.

    The corners go round the polygon in either direction; the area must be positive and every
    coordinate finite (corners may lie outside [0, 1]). ValueError otherwise.
    """
    values = np.asarray(corners, dtype=np.float64)
    if values.size != 8:
        raise ValueError(f"a trapezoid is 4 corners, 8 numbers x1,y1,...,x4,y4; got {values.size} numbers")
    polygon = values.reshape(4, 2)
    if not np.all(np.isfinite(polygon)):
        raise ValueError("trapezoid corners must be finite numbers")
    edges = np.roll(polygon, -1, axis=0) - polygon  # (4, 2)
    turns = edges[:, 0] * np.roll(edges, -1, axis=0)[:, 1] - edges[:, 1] * np.roll(edges, -1, axis=0)[:, 0]  # (4,)
    first, second = polygon[2] - polygon[0], polygon[3] - polygon[1]  # the diagonals
    area = 0.5 * abs(float(first[0] * second[1] - first[1] * second[0]))
    if area <= 1e-9 or not (np.all(turns >= 0) or np.all(turns <= 0)):
        raise ValueError("trapezoid corners must go round a convex quadrilateral of positive area")
    return polygon


def parse_trapezoid(text: str) -> tuple[float, ...]:
    """`"x1,y1,x2,y2,x3,y3,x4,y4"` (the CLI's `--trapezoid`) -> 8 floats, validated; ValueError otherwise."""
    try:
        values = tuple(float(part) for part in text.split(","))
    except ValueError:
        raise ValueError(f"--trapezoid takes 8 comma-separated numbers x1,y1,...,x4,y4, not {text!r}") from None
    trapezoid_polygon(values)
    return values


def foot_points(boxes: np.ndarray, width: float, height: float) -> np.ndarray:
    """Bottom-centre points (L, 2) of pixel boxes (L, 4) x1, y1, x2, y2, normalised by the image size."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    return np.stack([(boxes[:, 0] + boxes[:, 2]) / (2.0 * width), boxes[:, 3] / height], axis=-1)


def points_in_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """(P,) bool: each point (P, 2) inside the convex polygon (4, 2) or on its boundary."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    polygon = trapezoid_polygon(polygon)
    start = polygon[None]  # (1, 4, 2)
    edge = (np.roll(polygon, -1, axis=0) - polygon)[None]  # (1, 4, 2)
    rel = points[:, None] - start  # (P, 4, 2)
    cross = edge[..., 0] * rel[..., 1] - edge[..., 1] * rel[..., 0]  # (P, 4)
    tolerance = 1e-12
    return np.all(cross >= -tolerance, axis=1) | np.all(cross <= tolerance, axis=1)


def nearest_offsets(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """(P, 2) vector from each point to the nearest point of the polygon (zero inside)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    polygon = trapezoid_polygon(polygon)
    start = polygon[None]  # (1, 4, 2)
    edge = (np.roll(polygon, -1, axis=0) - polygon)[None]  # (1, 4, 2)
    along = np.sum((points[:, None] - start) * edge, axis=-1) / np.sum(edge * edge, axis=-1)  # (P, 4)
    nearest = start + np.clip(along, 0.0, 1.0)[..., None] * edge  # (P, 4, 2)
    offsets = nearest - points[:, None]  # (P, 4, 2)
    best = np.argmin(np.sum(offsets * offsets, axis=-1), axis=1)  # (P,)
    out = offsets[np.arange(len(points)), best]  # (P, 2)
    out[points_in_polygon(points, polygon)] = 0.0
    return out


def polygon_distance(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """(P,) Euclidean distance (normalised units) from each point to the polygon; 0 inside."""
    return np.linalg.norm(nearest_offsets(points, polygon), axis=-1)


@dataclass(frozen=True)
class LabelledTrack:
    """What occupancy needs of one behaviour-labelled pedestrian: its boxes and crossing labels."""

    frames: np.ndarray  # (L,) int video frames
    boxes: np.ndarray  # (L, 4) pixels
    cross: np.ndarray  # (L,) int8: 1 crossing, 0 not, -1 unknown


def frame_occupancy(
    n_frames: int, tracks: Iterable[LabelledTrack], width: float, height: float, trapezoid: Sequence[float]
) -> np.ndarray:
    """(n_frames,) int8 per video frame: 1 when a crossing pedestrian's foot point is inside the
    trapezoid; -1 (unknown) when not, but a pedestrian of unknown label is inside; 0 otherwise."""
    polygon = trapezoid_polygon(trapezoid)
    occupied = np.zeros(n_frames, dtype=bool)
    unknown = np.zeros(n_frames, dtype=bool)
    for track in tracks:
        frames = np.asarray(track.frames, dtype=np.int64)
        cross = np.asarray(track.cross, dtype=np.int64)
        if frames.shape != cross.shape or len(frames) != len(np.asarray(track.boxes).reshape(-1, 4)):
            raise ValueError(f"frames {frames.shape}, boxes and cross {cross.shape} of a track differ in length")
        if len(frames) and (frames.min() < 0 or frames.max() >= n_frames):
            raise ValueError(f"track frames {frames.min()}..{frames.max()} are outside the video's {n_frames}")
        inside = points_in_polygon(foot_points(track.boxes, width, height), polygon)  # (L,)
        occupied[frames[inside & (cross == 1)]] = True
        unknown[frames[inside & (cross < 0)]] = True
    out = np.zeros(n_frames, dtype=np.int8)
    out[unknown] = UNKNOWN
    out[occupied] = 1
    return out


def future_any(future: np.ndarray) -> int:
    """Window label of (K,) per-frame occupancy: 1 if any frame is 1, else -1 if any is unknown, else 0."""
    future = np.asarray(future)
    if np.any(future == 1):
        return 1
    return UNKNOWN if np.any(future < 0) else 0


def cumulative_targets(future: np.ndarray) -> np.ndarray:
    """(..., K) int8: entry k is 1 if any of frames 1..k+1 is occupied, -1 if none is but one is unknown, else 0."""
    future = np.asarray(future)
    positive = np.maximum.accumulate(future == 1, axis=-1)
    unknown = np.maximum.accumulate(future < 0, axis=-1)
    return np.where(positive, 1, np.where(unknown, UNKNOWN, 0)).astype(np.int8)


@dataclass(frozen=True)
class LocationWindow:
    """One sample: observe video frames [start, start+obs), then the next `horizon` frames."""

    video: str
    start: int
    obs: int
    horizon: int
    label: int  # 1: some frame of the horizon is occupied, else 0
    onset: bool  # the last observed frame is not occupied (by occupancy: 0 or unknown)

    @property
    def stop(self) -> int:
        """One past the last observed frame."""
        return self.start + self.obs

    @property
    def key(self) -> tuple[str, str, int]:
        """(video, "", start): what names a window across sample sets (a location window has no track)."""
        return (self.video, "", self.start)


def location_windows(
    video: str, occupancy: np.ndarray, obs_frames: int = 30, horizon_frames: int = 30, stride_frames: int = 10
) -> list[LocationWindow]:
    """Sliding windows over one video's frames; a window whose label is unknown is dropped."""
    if obs_frames < 1 or horizon_frames < 1 or stride_frames < 1:
        raise ValueError("obs, horizon and stride must be positive")
    occupancy = np.asarray(occupancy)
    windows = []
    for start in range(0, len(occupancy) - obs_frames - horizon_frames + 1, stride_frames):
        stop = start + obs_frames
        label = future_any(occupancy[stop : stop + horizon_frames])
        if label == UNKNOWN:
            continue
        windows.append(LocationWindow(video=video, start=start, obs=obs_frames, horizon=horizon_frames,
                                      label=label, onset=bool(occupancy[stop - 1] != 1)))
    return windows


def window_future(occupancy: np.ndarray, window: LocationWindow) -> np.ndarray:
    """(K,) int8 per-future-frame occupancy of a window (-1 unknown)."""
    return np.asarray(occupancy[window.stop : window.stop + window.horizon], dtype=np.int8)
